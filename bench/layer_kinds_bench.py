"""Beyond convolution bodies (issue 39): the patterns Torch-Pruning's own test suite and its pruner table
exercise, rebuilt here from their description (Torch-Pruning is not imported). Each case plants units that
are provably unread (their readers' weights zero: filters, hidden units, heads, groups) in one place,
prunes with ``lit.prune(model, example, threshold=1e-6, round_to=1)``, and reports:

- exact: the pruned model against the original on a fresh input drawn like the example (< 1e-4);
- removed: how many of the planted units the written model lacks (its width there, before and after);
- why kept: where fewer went, the reason LIT gives for the unit's class.

    python bench/layer_kinds_bench.py [--only NAME ...]      (transformers and timm: the dev extras)
    python bench/layer_kinds_bench.py --onnx [--forms] [--only NAME ...]

``--onnx``: each case of one float input exported by both torch exporters (TorchScript-based opset 17,
torch.export-based opset 18) and pruned as the file (``lit.prune(path)``): the share of parameters the torch
prune removes beside the share of the file's layer parameters the ONNX prune removes (LIT's import counts
them as torch does; every pruned file exact by the ONNX Runtime proof), or "refused" with its reason, or an
internal error. ``--forms``: the same for the file after onnx-simplifier, onnxslim, ORT BASIC and EXTENDED and
onnxconverter-common's float16 (the tools of bench/onnx_forms_bench.py).
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import lit  # noqa: E402
from lit.inputs import as_inputs  # noqa: E402

from layer_kind_models import (  # noqa: E402
    HeadsAttention,
    LeNet,
    MultiheadAttentionNet,
    Recurrent,
    tiny_transformer,
    transformers_module,
)


@dataclass
class Case:
    build: Callable[[], tuple[nn.Module, object]]  # the model (planted) and its example
    width: Callable[[nn.Module], int]  # the width where units were planted
    planted: int


def _seeded(fn):
    def built():
        torch.manual_seed(0)
        return fn()
    return built


# -- convolution and linear bodies -------------------------------------------------------------------
class ConvChain(nn.Module):
    def __init__(self, groups=1, transposed=False):
        super().__init__()
        conv = nn.ConvTranspose2d if transposed else nn.Conv2d
        self.a, self.b = conv(8, 16, 3, padding=1), conv(16, 16, 3, padding=1, groups=groups)
        self.c = nn.Conv2d(16, 4, 1)

    def forward(self, x):
        return self.c(torch.relu(self.b(torch.relu(self.a(x)))))


def _conv_chain(groups=1, transposed=False):
    model = ConvChain(groups, transposed).eval()
    with torch.no_grad():
        model.c.weight[:, [0, 4, 8, 12] if groups == 4 else slice(0, 4)] = 0  # four of b's filters (one per group)
    return model, torch.randn(1, 8, 8, 8)


class Concat(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b, self.c = nn.Conv2d(3, 8, 1), nn.Conv2d(3, 8, 1), nn.Conv2d(16, 4, 1)

    def forward(self, x):
        return self.c(torch.cat([self.a(x), self.b(x)], 1))


def _concat():
    model = Concat().eval()
    with torch.no_grad():
        model.c.weight[:, 8:11] = 0  # three of b's
    return model, torch.randn(1, 3, 8, 8)


class SplitNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b, self.c = nn.Conv2d(3, 16, 1), nn.Conv2d(8, 4, 1), nn.Conv2d(8, 4, 1)

    def forward(self, x):
        left, right = torch.chunk(self.a(x), 2, dim=1)
        return self.b(left) + self.c(right)


def _split():
    model = SplitNet().eval()
    with torch.no_grad():
        model.b.weight[:, :2] = 0
        model.c.weight[:, :2] = 0  # the same two positions of both halves: chunk needs equal halves
    return model, torch.randn(1, 3, 8, 8)


class Residual(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b, self.c = nn.Conv2d(3, 8, 1), nn.Conv2d(8, 8, 3, padding=1), nn.Conv2d(8, 4, 1)
        self.bn = nn.BatchNorm2d(8)

    def forward(self, x):
        y = self.a(x)
        return self.c(torch.relu(y + self.bn(self.b(y))))


def _residual():
    model = Residual().eval()
    with torch.no_grad():
        model.c.weight[:, :3] = 0
        model.b.weight[:, :3] = 0  # read by nobody downstream or inside the block
    return model, torch.randn(1, 3, 8, 8)


def _lenet():
    model = LeNet().eval()
    with torch.no_grad():
        model.f1.weight[:, :48] = 0  # c2's channels 0-2 (4x4 columns each)
    return model, torch.randn(1, 1, 28, 28)


def _per_channel(norm):
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.norm, self.b = nn.Conv2d(3, 16, 3, padding=1), norm, nn.Conv2d(16, 4, 1)

        def forward(self, x):
            return self.b(self.norm(self.a(x)))

    def built():
        model = Net().eval()
        with torch.no_grad():
            model.b.weight[:, :4] = 0  # group 0 of GroupNorm(4, 16)
        return model, torch.randn(2, 3, 8, 8)
    return built


class PixelShuffle(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Conv2d(3, 16, 1), nn.Conv2d(4, 2, 1)

    def forward(self, x):
        return self.b(F.pixel_shuffle(self.a(x), 2))


def _pixel_shuffle():
    model = PixelShuffle().eval()
    with torch.no_grad():
        model.b.weight[:, :1] = 0  # output channel 0: a's filters 0-3
    return model, torch.randn(1, 3, 8, 8)


# -- inputs -----------------------------------------------------------------------------------------
class TwoInputs(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b, self.c = nn.Conv2d(3, 8, 1), nn.Conv2d(3, 8, 1), nn.Conv2d(16, 4, 1)

    def forward(self, x1, x2):
        return self.c(torch.cat([torch.relu(self.a(x1)), torch.relu(self.b(x2))], 1)), self.a(x1).mean()


def _two_inputs():
    model = TwoInputs().eval()
    with torch.no_grad():
        model.c.weight[:, 8:12] = 0  # four of b's
    return model, (torch.randn(1, 3, 8, 8), torch.randn(1, 3, 8, 8))


class Tokens(nn.Module):
    def __init__(self):
        super().__init__()
        self.embed, self.up, self.out = nn.Embedding(50, 16), nn.Linear(16, 32), nn.Linear(32, 5)

    def forward(self, ids, mask):
        return self.out(torch.relu(self.up(self.embed(ids))) * mask.unsqueeze(-1))


def _tokens():
    model = Tokens().eval()
    with torch.no_grad():
        model.out.weight[:, :8] = 0
    return model, {"ids": torch.randint(0, 50, (2, 7)), "mask": torch.ones(2, 7)}


# -- attention and recurrent units -------------------------------------------------------------------
def _heads(fused):
    def built():
        model = HeadsAttention(fused=fused).eval()
        with torch.no_grad():
            model.o.weight[:, 8:24] = 0  # heads 1 and 2 of 4
        return model, torch.randn(2, 5, 32)
    return built


def _mha():
    model = MultiheadAttentionNet().eval()
    with torch.no_grad():
        model.attn.out_proj.weight[:, 8:16] = 0  # head 1 of 4
    return model, torch.randn(2, 5, 32)


def _recurrent(cls, bidirectional=False, num_layers=1):
    def built():
        model = Recurrent(cls, bidirectional, num_layers).eval()
        with torch.no_grad():
            model.out.weight[:, :4] = 0
            if bidirectional:
                model.out.weight[:, 16:20] = 0  # the same units of the backward direction
            for name, p in model.rnn.named_parameters():
                if name.startswith("weight_hh"):
                    p[:, :4] = 0  # units 0-3 read by nobody, their own recurrence included
                if name.startswith("weight_ih") and not name.startswith("weight_ih_l0"):
                    p[:, :4] = 0  # nor by the layers above (stacked)
        return model, torch.randn(2, 6, 8)
    return built


def _transformers_case(arch):
    def built():
        if transformers_module() is None:
            raise ImportError("transformers is not installed")
        model, example = tiny_transformer("gpt2" if arch == "gpt2-mlp" else arch)
        with torch.no_grad():
            for name, module in model.named_modules():
                if name.endswith(("attention.output.dense", "attention.o_proj")):
                    module.weight[:, :8] = 0  # head 0 of 4 in every layer
                if name.endswith("attn.c_proj") and arch == "gpt2":
                    module.weight[:8, :] = 0  # GPT-2's Conv1D stores (in, out)
                if name.endswith("mlp.c_proj") and arch == "gpt2-mlp":
                    module.weight[:16, :] = 0  # 16 MLP units of 64
        return model, example
    return built


def _head_width(model) -> int:
    """Attention width summed over the layers (q rows), for the transformer cases."""
    return sum(m.weight.shape[0] for n, m in model.named_modules()
               if isinstance(m, nn.Linear) and n.endswith(("self.query", "attention.q_proj")))


def _timm_vit():
    from model_zoo import import_vision

    timm = import_vision("timm")
    model = timm.create_model("vit_small_patch16_224", pretrained=False, img_size=32, patch_size=8, depth=2,
                              embed_dim=64, num_heads=4, num_classes=3).eval()
    with torch.no_grad():
        for block in model.blocks:
            block.attn.proj.weight[:, :16] = 0  # head 0
            block.mlp.fc2.weight[:, :32] = 0  # 32 MLP units
    return model, torch.randn(1, 3, 32, 32)


def _timm_width(model) -> int:
    return sum(b.attn.proj.in_features + b.mlp.fc1.out_features for b in model.blocks)


CASES: dict[str, Case] = {
    "conv chain": Case(_seeded(_conv_chain), lambda m: m.b.out_channels, 4),
    "grouped conv (groups=4)": Case(_seeded(lambda: _conv_chain(groups=4)), lambda m: m.b.out_channels, 4),
    "depthwise conv": Case(_seeded(lambda: _conv_chain(groups=16)), lambda m: m.b.out_channels, 4),
    "transposed conv": Case(_seeded(lambda: _conv_chain(transposed=True)), lambda m: m.b.out_channels, 4),
    "concat": Case(_seeded(_concat), lambda m: m.b.out_channels, 3),
    "chunk": Case(_seeded(_split), lambda m: m.a.out_channels, 4),
    "residual": Case(_seeded(_residual), lambda m: m.b.out_channels, 3),
    "LeNet flatten -> Linear": Case(_seeded(_lenet), lambda m: m.c2.out_channels, 3),
    "BatchNorm": Case(_seeded(_per_channel(nn.BatchNorm2d(16))), lambda m: m.a.out_channels, 4),
    "InstanceNorm (affine)": Case(_seeded(_per_channel(nn.InstanceNorm2d(16, affine=True))), lambda m: m.a.out_channels, 4),
    "GroupNorm (a whole group)": Case(_seeded(_per_channel(nn.GroupNorm(4, 16))), lambda m: m.a.out_channels, 4),
    "PReLU per channel": Case(_seeded(_per_channel(nn.PReLU(16))), lambda m: m.a.out_channels, 4),
    "pixel_shuffle": Case(_seeded(_pixel_shuffle), lambda m: m.a.out_channels, 4),
    "two inputs, two outputs": Case(_seeded(_two_inputs), lambda m: m.b.out_channels, 4),
    "Embedding, int ids + mask": Case(_seeded(_tokens), lambda m: m.up.out_features, 8),
    "attention heads (matmul)": Case(_seeded(_heads(False)), lambda m: m.v.out_features, 16),
    "attention heads (SDPA)": Case(_seeded(_heads(True)), lambda m: m.v.out_features, 16),
    "nn.MultiheadAttention": Case(_seeded(_mha), lambda m: m.attn.out_proj.in_features, 8),
    "LSTM hidden units": Case(_seeded(_recurrent(nn.LSTM)), lambda m: m.rnn.hidden_size, 4),
    "GRU hidden units": Case(_seeded(_recurrent(nn.GRU)), lambda m: m.rnn.hidden_size, 4),
    "bidirectional LSTM": Case(_seeded(_recurrent(nn.LSTM, bidirectional=True)), lambda m: 2 * m.rnn.hidden_size, 8),
    "stacked LSTM (3 layers)": Case(_seeded(_recurrent(nn.LSTM, num_layers=3)), lambda m: m.rnn.hidden_size, 4),
    "timm ViT heads + MLP": Case(_seeded(_timm_vit), _timm_width, 2 * (16 + 32)),
    "HF BERT heads": Case(_seeded(_transformers_case("bert")), _head_width, 16),
    "HF ViT heads": Case(_seeded(_transformers_case("vit")), _head_width, 16),
    "HF GPT-2 heads": Case(_seeded(_transformers_case("gpt2")),
                           lambda m: sum(b.attn.c_attn.weight.shape[1] for b in m.h) // 3, 16),
    "HF GPT-2 MLP (Conv1D)": Case(_seeded(_transformers_case("gpt2-mlp")),
                                  lambda m: sum(b.mlp.c_fc.weight.shape[1] for b in m.h), 32),
}


def run(name: str, case: Case) -> str:
    try:
        model, example = case.build()
    except ImportError as exc:
        return f"| {name} | skipped ({exc}) | | | | |"
    inputs = as_inputs(example)
    start = time.perf_counter()
    try:
        result = lit.prune(model, example, threshold=1e-6, round_to=1)
    except lit.LitError as exc:
        return f"| {name} | refused | | | | {str(exc)[:120]} |"
    except Exception as exc:  # an internal error is what this bench exists to find
        return f"| {name} | **internal error** | | | | {type(exc).__name__}: {str(exc)[:100]} |"
    seconds = time.perf_counter() - start
    fresh = inputs.redrawn(seed=7)
    with torch.no_grad():
        before, after = fresh.run(model), fresh.run(result.model)
    first = lambda out: out if isinstance(out, torch.Tensor) else out[0]
    error = float((first(before) - first(after)).abs().max() / first(before).abs().max().clamp_min(1e-12))
    removed = case.width(model) - case.width(result.model)
    why = ""
    if removed < case.planted:
        frozen = lit.explain(model, example).graph.frozen_classes().values()
        counts = Counter(why.split(": ", 1)[-1] for why in frozen if not why.startswith(("model ", "constant")))
        why = "; ".join(reason for reason, _ in counts.most_common(2))[:160]
    return (f"| {name} | {'exact' if error < 1e-4 else '**wrong**'} ({error:.0e}) | {removed} of {case.planted} | "
            f"{100 * (result.params_before - result.params_after) / result.params_before:.1f}% | {seconds:.2f} | {why} |")


TOOL_FORMS = ("onnxsim", "onnxslim", "ort-basic", "ort-extended", "float16")  # bench/onnx_forms_bench.FORMS


def onnx_rows(name: str, case: Case, forms: bool = False) -> list[str]:
    """One row per exporter: the torch prune's share against the file's; with ``forms``, also the file after each
    tool users run on it (onnx_forms_bench's onnx-simplifier, onnxslim, ORT BASIC/EXTENDED, float16)."""
    import contextlib
    import io
    import tempfile

    from onnx_forms_bench import FORMS

    try:
        model, example = case.build()
    except ImportError as exc:
        return [f"| {name} | skipped ({exc}) | | | |"]
    if not isinstance(example, torch.Tensor) or not example.is_floating_point():
        return []  # the ONNX door takes one float input (an image, a sequence of features)
    torch_result = lit.prune(model, example, threshold=1e-6, round_to=1)
    from_torch = 1 - torch_result.params_after / torch_result.params_before
    rows = []
    for exporter, dynamo, opset in (("torchscript", False, 17), ("dynamo", True, 18)):
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "model.onnx"
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                torch.onnx.export(model, (example,), str(path), dynamo=dynamo, opset_version=opset)
            cells = [_pruned_share(path)]
            for form in TOOL_FORMS if forms else ():
                made = Path(folder) / f"{form}.onnx"
                try:
                    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                        FORMS[form](path, made)
                except Exception as exc:  # the tool's own failure, not LIT's
                    cells.append(f"tool failed ({type(exc).__name__})")
                    continue
                cells.append(_pruned_share(made))
        rows.append(f"| {name} | {exporter} | {from_torch:.1%} | " + " | ".join(cells) + " |")
    return rows


def _pruned_share(path: Path) -> str:
    """The share of the file's layer parameters the ONNX prune removes (exact by its proof), or why not."""
    try:
        result = lit.prune(str(path), threshold=1e-6, round_to=1)
    except lit.LitError as exc:
        return f"refused ({str(exc)[:60]})"
    except Exception as exc:  # an internal error is what this bench exists to find
        return f"**internal error** ({type(exc).__name__}: {str(exc)[:60]})"
    if not result.params_before:
        return "no layers read (exact)"
    return f"{1 - result.params_after / result.params_before:.1%}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--onnx", action="store_true", help="prune each case's ONNX files (both exporters)")
    parser.add_argument("--forms", action="store_true", help="with --onnx: also each file after the tools")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    if args.onnx:
        columns = ["torch prune removes", "the file (layers, exact)", *(TOOL_FORMS if args.forms else ())]
        print("| case | exporter | " + " | ".join(columns) + " |")
        print("|---|---|" + "---|" * len(columns))
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        for name, case in CASES.items():
            if not args.only or name in args.only:
                for line in onnx_rows(name, case, args.forms):
                    print(line, flush=True)
        return
    print("| case | outcome | planted units removed | params removed | prune s | why kept |")
    print("|---|---|---|---|---|---|")
    for name, case in CASES.items():
        if args.only and name not in args.only:
            continue
        print(run(name, case), flush=True)


if __name__ == "__main__":
    main()
