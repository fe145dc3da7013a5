"""Small models of the layer kinds beyond convolution bodies (issue 39), shared by tests/test_layer_kinds.py and
bench/layer_kinds_bench.py: each written the way the libraries write it, unplanted (the caller plants)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class LeNet(nn.Module):
    """A flatten between the convolutions and the Linears: a channel is 4x4 columns of f1."""

    def __init__(self):
        super().__init__()
        self.c1, self.c2 = nn.Conv2d(1, 6, 5), nn.Conv2d(6, 16, 5)
        self.f1, self.f2 = nn.Linear(16 * 4 * 4, 120), nn.Linear(120, 10)

    def forward(self, x):
        x = torch.max_pool2d(torch.relu(self.c1(x)), 2)
        x = torch.max_pool2d(torch.relu(self.c2(x)), 2)
        return self.f2(torch.relu(self.f1(torch.flatten(x, 1))))


class HeadsAttention(nn.Module):
    """Attention written the way Hugging Face writes it: view(B, N, -1, head_dim), matmuls or SDPA."""

    def __init__(self, width=32, head_dim=8, fused=False):
        super().__init__()
        self.q, self.k, self.v, self.o = (nn.Linear(width, width) for _ in range(4))
        self.head_dim, self.fused = head_dim, fused

    def forward(self, x):
        batch, tokens, _ = x.shape
        q, k, v = (p(x).view(batch, tokens, -1, self.head_dim).transpose(1, 2) for p in (self.q, self.k, self.v))
        if self.fused:
            y = F.scaled_dot_product_attention(q, k, v)
        else:
            y = torch.softmax(q @ k.transpose(-2, -1) * self.head_dim ** -0.5, dim=-1) @ v
        return self.o(y.transpose(1, 2).reshape(batch, tokens, -1))


class MultiheadAttentionNet(nn.Module):
    def __init__(self, batch_first=True):
        super().__init__()
        self.attn, self.out = nn.MultiheadAttention(32, 4, batch_first=batch_first), nn.Linear(32, 4)

    def forward(self, x):
        return self.out(self.attn(x, x, x, need_weights=False)[0])


class Recurrent(nn.Module):
    """An LSTM or GRU (8 features, 16 units) and a Linear reading its output sequence."""

    def __init__(self, cls=nn.LSTM, bidirectional=False, num_layers=1):
        super().__init__()
        self.rnn = cls(8, 16, batch_first=True, bidirectional=bidirectional, num_layers=num_layers)
        self.out = nn.Linear(32 if bidirectional else 16, 4)

    def forward(self, x):
        return self.out(self.rnn(x)[0])


def plant_recurrent(model: Recurrent) -> Recurrent:
    """Units 0-5 of each direction unread by the next layer, units 0-3 also by their own recurrence and (stacked)
    by every layer above: 0-3 can go, 4 and 5 are still read. The 16-unit ``Recurrent`` above, in place."""
    directions = 2 if model.rnn.bidirectional else 1
    with torch.no_grad():
        for d in range(directions):
            model.out.weight[:, d * 16:d * 16 + 6] = 0
        for name, weight in model.rnn.named_parameters():
            if name.startswith("weight_hh"):
                weight[:, :4] = 0
            if name.startswith("weight_ih") and "_l0" not in name:
                for d in range(directions):
                    weight[:, d * 16:d * 16 + 4] = 0
    return model


def transformers_module():
    """transformers, imported as the tests and benches can (it imports torchvision when installed); None if absent."""
    from model_zoo import import_vision

    import_vision("torchvision")
    try:
        import transformers
    except ImportError:
        return None
    transformers.utils.logging.set_verbosity_error()
    return transformers


def tiny_transformer(arch: str):
    """A Hugging Face model from a small random config and its example: "bert" (BertModel, ids and a mask),
    "vit" (ViTForImageClassification, pixels) or "gpt2" (GPT2Model, ids; HF Conv1D layers)."""
    transformers = transformers_module()
    if arch == "bert":
        model = transformers.BertModel(transformers.BertConfig(
            vocab_size=100, hidden_size=32, num_hidden_layers=2, num_attention_heads=4, intermediate_size=64,
            max_position_embeddings=32))
        example = {"input_ids": torch.randint(0, 100, (1, 8)), "attention_mask": torch.ones(1, 8, dtype=torch.long)}
    elif arch == "vit":
        model = transformers.ViTForImageClassification(transformers.ViTConfig(
            image_size=32, patch_size=8, hidden_size=32, num_hidden_layers=2, num_attention_heads=4,
            intermediate_size=64, num_labels=3))
        example = {"pixel_values": torch.randn(1, 3, 32, 32)}
    elif arch == "gpt2":
        model = transformers.GPT2Model(transformers.GPT2Config(
            vocab_size=100, n_embd=32, n_layer=2, n_head=4, n_positions=32, n_inner=64, use_cache=False))
        example = {"input_ids": torch.randint(0, 100, (1, 8))}
    else:
        raise ValueError(f"unknown arch {arch!r}")
    return model.eval(), example


def plant_dead_mlp_units(model, dead: int) -> int:
    """Zero the first ``dead`` input columns of every MLP's second Linear (the hidden units nobody reads);
    returns how many units that makes."""
    count = 0
    with torch.no_grad():
        for name, module in model.named_modules():
            if isinstance(module, nn.Linear) and (name.endswith("mlp.fc2") or
                                                   (name.endswith("output.dense") and "attention" not in name)):
                module.weight[:, :dead] = 0
                count += dead
            elif name.endswith("mlp.c_proj"):  # GPT-2's Conv1D stores its weight (in, out)
                module.weight[:dead] = 0
                count += dead
    return count


def plant_dead_heads(model) -> None:
    """Heads 0 and 1 (of 4, head size 8) of every attention write nothing: their output projection's rows or
    columns are zero (HF's Linear stores (out, in), GPT-2's Conv1D (in, out))."""
    with torch.no_grad():
        for name, module in model.named_modules():
            if name.endswith(("attention.output.dense", "attention.o_proj")):
                module.weight[:, :16] = 0
            elif name.endswith("attn.c_proj"):
                module.weight[:16] = 0
