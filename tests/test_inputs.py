"""Models called on several inputs, keyword inputs and integer inputs (token ids, masks): traced, pruned and
proved like a one-image model (lit.inputs)."""
import pytest
import torch
from torch import nn

import lit
from lit.inputs import ModelInputs, as_inputs

from helpers import run_lit


class TwoImages(nn.Module):
    """forward(x1, x2), as Torch-Pruning's test_multiple_inputs_and_outputs builds it."""

    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Conv2d(3, 8, 3, padding=1), nn.Conv2d(3, 8, 3, padding=1)
        self.head = nn.Conv2d(16, 4, 1)

    def forward(self, x1, x2):
        return self.head(torch.cat([torch.relu(self.a(x1)), torch.relu(self.b(x2))], 1))


class Tokens(nn.Module):
    """Token ids through an Embedding, an optional 0/1 mask by keyword."""

    def __init__(self, vocab=50):
        super().__init__()
        self.embed, self.up, self.out = nn.Embedding(vocab, 16), nn.Linear(16, 32), nn.Linear(32, 5)

    def forward(self, ids, mask=None):
        hidden = torch.relu(self.up(self.embed(ids)))
        if mask is not None:
            hidden = hidden * mask.unsqueeze(-1)
        return self.out(hidden)


def planted_tokens():
    torch.manual_seed(0)
    model = Tokens().eval()
    with torch.no_grad():
        model.out.weight[:, :10] = 0  # 10 of up's 32 units are read by nobody
    return model


def test_two_positional_inputs_prune_exactly_what_is_planted():
    torch.manual_seed(0)
    model = TwoImages().eval()
    with torch.no_grad():
        model.head.weight[:, :3] = 0  # three of a's filters
    inputs = (torch.randn(1, 3, 8, 8), torch.randn(1, 3, 8, 8))
    result = lit.prune(model, inputs, threshold=1e-6)
    assert result.model.a.out_channels == 5 and result.model.b.out_channels == 8
    assert result.self_check_error < 1e-5
    with torch.no_grad():
        assert torch.allclose(result.model(*inputs), model(*inputs), atol=1e-5)


@pytest.mark.parametrize("given", ["tensor", "dict"])
def test_integer_token_ids_and_a_keyword_mask(given):
    model = planted_tokens()
    ids = torch.randint(0, 50, (2, 7))
    example = ids if given == "tensor" else {"ids": ids, "mask": torch.ones(2, 7)}
    result = lit.prune(model, example, threshold=1e-6)
    assert result.model.up.out_features == 22 and result.params_before - result.params_after == 10 * 17 + 10 * 5
    new_ids = torch.randint(0, 50, (3, 4))
    with torch.no_grad():
        assert torch.allclose(result.model(new_ids), model(new_ids), atol=1e-5)
    assert model.up.out_features == 32  # the caller's model as it was


def test_the_second_input_keeps_dtypes_and_the_examples_value_ranges():
    example = as_inputs({"ids": torch.tensor([[3, 49, 7]]), "mask": torch.tensor([[0, 1, 1]]),
                         "flags": torch.tensor([True, False]), "x": torch.randn(2, 3).double()})
    again = example.redrawn(seed=5)
    for name, value in again.kwargs.items():
        assert value.dtype == example.kwargs[name].dtype and value.shape == example.kwargs[name].shape
    assert int(again.kwargs["ids"].min()) >= 3 and int(again.kwargs["ids"].max()) <= 49
    assert set(again.kwargs["mask"].unique().tolist()) <= {0, 1}
    assert not torch.equal(again.kwargs["x"], example.kwargs["x"])
    assert example.describe() == "ids=(1, 3) int64, mask=(1, 3) int64, flags=(2,) bool, x=(2, 3) float64"


def test_examples_that_are_not_inputs_are_refused_in_one_line():
    model = planted_tokens()
    with pytest.raises(lit.LitError, match="keyword input 'tokens'"):
        lit.prune(model, {"tokens": torch.zeros(1, 3, dtype=torch.long)})
    with pytest.raises(lit.LitError, match="must be a tensor, a tuple"):
        as_inputs(3)
    assert as_inputs(ModelInputs((torch.zeros(1),))).single


MODEL_CODE = """
import torch
from torch import nn

class Tokens(nn.Module):
    def __init__(self):
        super().__init__()
        self.embed, self.up, self.out = nn.Embedding(50, 16), nn.Linear(16, 32), nn.Linear(32, 5)

    def forward(self, ids, mask):
        return self.out(torch.relu(self.up(self.embed(ids))) * mask.unsqueeze(-1))

def build():
    return Tokens()

def batch():
    return {"ids": torch.randint(0, 50, (2, 7)), "mask": torch.ones(2, 7)}
"""


def test_the_cli_takes_the_example_from_the_users_code(tmp_path):
    (tmp_path / "tokens.py").write_text(MODEL_CODE)
    torch.manual_seed(0)
    state = planted_tokens().state_dict()
    torch.save(state, tmp_path / "w.pt")
    done = run_lit("prune", "w.pt", "--arch", "tokens:build", "--example", "tokens.py:batch", "--thresh", "1e-6",
                   "-o", "slim.pt", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "wrote" in done.stdout and (tmp_path / "slim.pt").exists()
    refused = run_lit("prune", "w.pt", "--arch", "tokens:build", "--example", "tokens:nothing", cwd=tmp_path)
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1
    assert "--example: tokens:nothing() failed" in refused.stderr
