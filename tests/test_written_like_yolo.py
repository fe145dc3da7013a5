"""Models written the way Ultralytics writes them (issue 26), our own (tests/pattern_models.py): pruned as
given, through ``forward(x, *args, **kwargs)``, ``list(x.chunk(2, 1))``, shape-guarded caches and in-place
slice writes; channels dead at their producer removed under the default criterion; training-script
checkpoint dicts (float16, an EMA copy, an optimizer state) written back in their own layout."""
import copy

import pytest
import torch
from torch import fx, nn

import lit
from lit.graph.constants import zero_channels
from lit.graph.tracing import trace, untraced_submodules

from helpers import run_lit
from pattern_models import ConvBN, SplitBlock, WrittenLikeYolo, kill_at_producer, randomize_statistics

X = torch.randn(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))


def planted_model() -> WrittenLikeYolo:
    model = randomize_statistics(WrittenLikeYolo(16))
    kill_at_producer(model.stem, [0, 1, 2, 3, 4, 5])
    kill_at_producer(model.block.cv1, [0, 1, 2, 9])  # three dead in the first part, one in the second
    return model


def test_a_model_written_like_yolo_prunes_as_given_and_is_left_as_it_was():
    model = planted_model()
    before = copy.deepcopy(model.state_dict())
    result = lit.prune(model, X, threshold=1e-6)
    pruned = result.model
    assert result.max_output_change < 1e-5
    assert pruned.stem.conv.out_channels == 10  # the six dead at the producer are gone
    # chunk(2) needs equal parts: both keep 7 (the first part gives back one dead channel), and the part
    # width the block stores follows, so its split((self.c, self.c)) path computes the same
    assert pruned.block.cv1.conv.out_channels == 14 and pruned.block.c == 7
    assert pruned.block.m[0].conv.in_channels == 7
    t = torch.randn(2, 10, 16, 16)
    with torch.no_grad():
        torch.testing.assert_close(pruned.block.forward_split(t), pruned.block(t))
    # the value-dependent branch was kept whole, and said so
    assert any(g.frozen and "ValueBranch could not be traced" in g.frozen for g in result.plan.groups)
    # tracing and checking ran the head's cache code: the caller's model keeps its own state
    assert model.head.shape is None and model.head.grid.numel() == 0
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())


def test_the_shape_guard_is_answered_for_the_example_and_a_value_guard_is_not():
    model = planted_model()
    gm = trace(model, X)
    assert "branch" in untraced_submodules(gm) and "mean" not in str(gm.graph)
    assert any(n.target is torch.arange for n in gm.graph.nodes)  # the cache was built in the graph
    assert [n.name for n in gm.graph.nodes if n.op == "placeholder"] == ["x"]  # *args, **kwargs, flags: none


def test_an_unequal_split_along_channels_is_kept():
    class Unequal(nn.Module):
        def __init__(self):
            super().__init__()
            self.cv1, self.a, self.b = nn.Conv2d(3, 8, 1), nn.Conv2d(3, 4, 1), nn.Conv2d(5, 4, 1)

        def forward(self, x):
            p, q = self.cv1(x).split((3, 5), 1)
            return self.a(p) + self.b(q)

    model = Unequal().eval()
    with torch.no_grad():
        model.a.weight[:, 0] = 0
        model.b.weight[:, 1] = 0
    result = lit.prune(model, X, threshold=1e-6)
    assert result.model.cv1.out_channels == 8
    assert any(g.frozen and "split along channels" in g.frozen for g in result.plan.groups)


def reader_of(activation: nn.Module, bias: float, padding: int = 0) -> nn.Sequential:
    """ConvBN(3, 8) with channels 1 and 3 given BatchNorm weight 0 and ``bias``, read by a conv whose
    weights are all one (every channel equally significant by A.4)."""
    block = ConvBN(3, 8)
    block.act = activation
    model = randomize_statistics(nn.Sequential(block, nn.Conv2d(8, 4, 3, padding=padding)))
    with torch.no_grad():
        block.bn.weight[[1, 3]] = 0
        block.bn.bias[[1, 3]] = bias
        model[1].weight.fill_(1.0)
    return model


@pytest.mark.parametrize("activation, bias, padding, removed", [
    (nn.SiLU(), 0.0, 1, True),  # zero for every input: unused whatever the reader's weights
    (nn.ReLU(), 0.0, 1, True),
    (nn.SiLU(), 0.5, 0, True),  # a constant channel, not zero: folded into the reader's bias
    (nn.Sigmoid(), 0.0, 0, True),  # sigmoid(0) = 0.5: folded too
    (nn.SiLU(), 0.5, 1, False),  # the reader pads with zeros: the constant is not constant at its borders
])
def test_channels_dead_at_their_producer_go_under_the_default_criterion(activation, bias, padding, removed):
    model = reader_of(activation, bias, padding)
    result = lit.prune(model, X)
    assert (result.model[0].conv.out_channels == 6) is removed
    assert result.model[1].in_channels == result.model[0].conv.out_channels
    assert bool(result.plan.folds) is (removed and bool(activation(torch.tensor(bias)) != 0))
    if removed:
        assert result.max_output_change < 1e-6


def zeros_by_name(model: nn.Module) -> dict[str, list[int]]:
    gm = trace(model.eval(), X)
    return {n.name: [int(i) for i in mask.nonzero()[0]] for n, mask in zero_channels(gm).items()}


def test_zero_channels_follow_sums_concatenations_parts_and_flattens():
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.b = nn.Conv2d(3, 4, 1), nn.Conv2d(3, 4, 1)

        def forward(self, x):
            a, b = torch.relu(self.a(x)), self.b(x)
            both = torch.cat([a, a + b, a + a], 1)
            first, second = both.chunk(2, 1)
            return torch.nn.functional.max_pool2d(first, 2).flatten(1), second

    model = Net()
    with torch.no_grad():
        model.a.weight[2] = 0
        model.a.bias[2] = 0
    found = zeros_by_name(model)
    assert found["a"] == [2] and found["relu"] == [2]
    assert "add" not in found  # a + b: b's channel 2 is live
    assert found["cat"] == [2, 10]  # a's channel 2 and (a + a)'s
    assert found["getitem"] == [2] and found["getitem_1"] == [4]
    assert found["flatten"] == list(range(2 * 64, 3 * 64))  # channel 2 of (4, 8, 8) after pooling


def test_zero_weights_prove_nothing_in_a_conv_subclass_with_its_own_forward():
    class Shifted(nn.Conv2d):
        def forward(self, x):
            return super().forward(x) + 1.0

    model = nn.Sequential(Shifted(3, 4, 1), nn.ReLU())
    with torch.no_grad():
        model[0].weight[1] = 0
        model[0].bias[1] = 0
    assert zeros_by_name(model) == {}


def test_a_training_checkpoint_dict_keeps_its_layout_dtype_and_ema(tmp_path):
    model = randomize_statistics(WrittenLikeYolo(16))
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)
    model(X).sum().backward()
    optimizer.step()  # an optimizer state with the unpruned shapes
    kill_at_producer(model.stem, [0, 1, 2, 3, 4, 5])
    kill_at_producer(model.block.cv1, [0, 1, 2, 9])
    ema = copy.deepcopy(model)
    source = tmp_path / "last.pt"
    torch.save({"epoch": 3, "model": copy.deepcopy(model).half(), "ema": ema.half(),
                "optimizer": optimizer.state_dict(), "train_args": {"imgsz": 16}}, source)
    before = source.read_bytes()
    done = run_lit("prune", source, "--trust-pickle", "--input-shape", "1,3,16,16", "--thresh", "1e-6",
                   "--round-to", "1")
    assert done.returncode == 0, done.stderr
    assert "'ema'" in done.stdout and "'optimizer'" in done.stdout
    assert source.read_bytes() == before
    out = torch.load(tmp_path / "last.pruned.pt", weights_only=False)
    assert list(out) == ["epoch", "model", "ema", "optimizer", "train_args"]
    assert out["epoch"] == 3 and out["train_args"] == {"imgsz": 16} and out["optimizer"] is None
    for key in ("model", "ema"):
        assert type(out[key]) is WrittenLikeYolo and out[key].stem.conv.weight.dtype == torch.float16
        assert out[key].stem.conv.out_channels == 10 and out[key].block.c == 7


def test_the_tracer_keeps_fx_semantics_for_a_plain_module():
    model = nn.Sequential(SplitBlock(3, 4, 2)).eval()
    gm = trace(model, X)
    assert isinstance(gm, fx.GraphModule)
    with torch.no_grad():
        torch.testing.assert_close(gm(X), model(X))


def test_a_container_saved_without_its_other_copies_drops_them(tmp_path):
    """The viewer's download prunes one model: the file must not carry the unpruned EMA beside it (Ultralytics
    would load that one)."""
    model = planted_model()
    source = tmp_path / "last.pt"
    torch.save({"model": copy.deepcopy(model).half(), "ema": copy.deepcopy(model).half(), "epoch": 1}, source)
    loaded = lit.load(source, trust_pickle=True)
    assert loaded.dtype == torch.float16 and loaded.module.stem.conv.weight.dtype == torch.float32
    pruned = lit.prune(loaded.module, X, threshold=1e-6).model
    saved = loaded.saved_like(pruned, X.shape)
    assert saved["ema"] is None and saved["epoch"] == 1
    assert saved["model"].stem.conv.out_channels == 10 and saved["model"].stem.conv.weight.dtype == torch.float16
