"""Architectures LIT's authors did not write: torchvision and timm (random init, never downloads),
with dead channels planted in every reader of a channel, and what LIT makes of them.

Used by tests/test_model_zoo.py (a fast subset) and bench/zoo_bench.py (all of them). torchvision
and timm are test/bench extras, never LIT dependencies.
"""
from __future__ import annotations

import contextlib
import importlib
import math
import sys
import time
from dataclasses import dataclass

import torch
from torch import nn


@contextlib.contextmanager
def _no_fake_registrations():
    original = torch.library.register_fake
    torch.library.register_fake = lambda *args, **kwargs: (lambda fn: fn)
    try:
        yield
    finally:
        torch.library.register_fake = original


def import_vision(name: str):
    """torchvision (or timm) on a CPU torch whose wheel torchvision's compiled ops were not built for:
    the model code is pure Python, so the import is retried with the fake-kernel registration of
    those ops turned into a no-op. None when the package is not installed."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError:
        return None
    except RuntimeError:
        for module in [m for m in sys.modules if m.split(".")[0] in ("torchvision", "timm")]:
            del sys.modules[module]
        with _no_fake_registrations():
            return importlib.import_module(name)


def _tv(name: str, **kwargs):
    return lambda: getattr(import_vision("torchvision").models, name)(weights=None, **kwargs)


def _tv_seg(name: str, **kwargs):
    return lambda: getattr(import_vision("torchvision").models.segmentation, name)(
        weights=None, weights_backbone=None, **kwargs)


def _timm(name: str, **kwargs):
    return lambda: import_vision("timm").create_model(name, pretrained=False, **kwargs)


S, M = (1, 3, 64, 64), (1, 3, 96, 96)
ZOO: dict[str, tuple] = {
    # torchvision
    "tv/resnet18": (_tv("resnet18"), S), "tv/resnet50": (_tv("resnet50"), S),
    "tv/resnext50_32x4d": (_tv("resnext50_32x4d"), S), "tv/wide_resnet50_2": (_tv("wide_resnet50_2"), S),
    "tv/vgg11_bn": (_tv("vgg11_bn"), (1, 3, 224, 224)), "tv/alexnet": (_tv("alexnet"), (1, 3, 224, 224)),
    "tv/densenet121": (_tv("densenet121"), S), "tv/googlenet": (_tv("googlenet", aux_logits=False, init_weights=True), S),
    "tv/inception_v3": (_tv("inception_v3", aux_logits=False, init_weights=True), (1, 3, 96, 96)),
    "tv/mobilenet_v2": (_tv("mobilenet_v2"), S), "tv/mobilenet_v3_large": (_tv("mobilenet_v3_large"), S),
    "tv/efficientnet_b0": (_tv("efficientnet_b0"), S), "tv/efficientnet_v2_s": (_tv("efficientnet_v2_s"), S),
    "tv/regnet_x_400mf": (_tv("regnet_x_400mf"), S), "tv/regnet_y_400mf": (_tv("regnet_y_400mf"), S),
    "tv/shufflenet_v2_x1_0": (_tv("shufflenet_v2_x1_0"), S), "tv/squeezenet1_1": (_tv("squeezenet1_1"), S),
    "tv/mnasnet1_0": (_tv("mnasnet1_0"), S), "tv/convnext_tiny": (_tv("convnext_tiny"), S),
    "tv/swin_t": (_tv("swin_t"), S), "tv/vit_b_16": (_tv("vit_b_16", image_size=64), S),
    "tv/maxvit_t": (_tv("maxvit_t"), (1, 3, 224, 224)),
    "tv/fcn_resnet50": (_tv_seg("fcn_resnet50", num_classes=4, aux_loss=True), S),
    "tv/deeplabv3_mobilenet_v3_large": (_tv_seg("deeplabv3_mobilenet_v3_large", num_classes=4), S),
    "tv/lraspp_mobilenet_v3_large": (_tv_seg("lraspp_mobilenet_v3_large", num_classes=4), S),
    # timm
    "timm/resnet18": (_timm("resnet18"), S), "timm/resnet50d": (_timm("resnet50d"), S),
    "timm/efficientnet_b0": (_timm("efficientnet_b0"), S), "timm/mobilenetv3_large_100": (_timm("mobilenetv3_large_100"), S),
    "timm/convnext_atto": (_timm("convnext_atto"), S), "timm/regnetx_002": (_timm("regnetx_002"), S),
    "timm/ghostnet_100": (_timm("ghostnet_100"), S), "timm/res2net50_14w_8s": (_timm("res2net50_14w_8s"), S),
    "timm/dpn68": (_timm("dpn68"), S), "timm/skresnet18": (_timm("skresnet18"), S),
    "timm/cspresnet50": (_timm("cspresnet50"), S), "timm/cspdarknet53": (_timm("cspdarknet53"), S),
    "timm/densenet121": (_timm("densenet121"), S), "timm/vit_tiny_patch16_224": (_timm("vit_tiny_patch16_224", img_size=64), S),
    "timm/swin_tiny_patch4_window7_224": (_timm("swin_tiny_patch4_window7_224", img_size=64, window_size=2), S),
    "timm/vit_small_patch16_224": (_timm("vit_small_patch16_224", img_size=64), S),
    "timm/deit_tiny_patch16_224": (_timm("deit_tiny_patch16_224", img_size=64), S),
    "timm/maxvit_nano_rw_256": (_timm("maxvit_nano_rw_256", img_size=64), S),
    "timm/mobilevit_xxs": (_timm("mobilevit_xxs"), S), "timm/efficientvit_b0": (_timm("efficientvit_b0"), S),
    "timm/rexnet_100": (_timm("rexnet_100"), S), "timm/dla34": (_timm("dla34"), S),
    "timm/resnest14d": (_timm("resnest14d"), S), "timm/repvgg_a0": (_timm("repvgg_a0"), S),
    "timm/mixnet_s": (_timm("mixnet_s"), S), "timm/lcnet_050": (_timm("lcnet_050"), S),
    "timm/hrnet_w18_small": (_timm("hrnet_w18_small"), S), "timm/tf_efficientnet_lite0": (_timm("tf_efficientnet_lite0"), S),
}


def randomize_norms(model: nn.Module, seed: int = 0) -> nn.Module:
    """Trained-looking BatchNorm statistics, so slicing and folding move real numbers; parameters that
    start constant (zero ViT heads, layer scales of 1e-6) get random values, so the output depends on
    every block."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            if p.numel() > 1 and bool((p == p.flatten()[0]).all()):
                p.copy_(torch.randn(p.shape, generator=generator) * 0.05 + (1.0 if p.flatten()[0] != 0 else 0.0))
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.running_mean is not None:
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=generator) * 0.1)
                m.running_var.copy_(torch.rand(n, generator=generator) + 0.5)
                if m.affine:
                    m.weight.copy_(torch.rand(n, generator=generator) + 0.5)
                    m.bias.copy_(torch.randn(n, generator=generator) * 0.1)
    return model.eval()


def plant_dead_channels(model: nn.Module, example: torch.Tensor, fraction: float = 0.5, seed: int = 0) -> int:
    """Zero, in every dense reader, the input columns of a random ``fraction`` of each prunable channel
    class of LIT's channel graph: those channels become exactly unused. Returns how many classes died.
    (The graph only chooses *what* to plant; the zoo asserts exactness on the outputs.)"""
    from lit.graph.channel_graph import build_channel_graph, trace_for_channels

    graph = build_channel_graph(trace_for_channels(model, example))
    classes = graph.prunable_classes()
    generator = torch.Generator().manual_seed(seed)
    dead = {c for c, roll in zip(classes, torch.rand(len(classes), generator=generator).tolist()) if roll < fraction}
    for use in graph.layers.values():
        columns = [p for p, i in enumerate(use.inputs) if graph.find(i) in dead]
        if use.kind.reads_channels and columns:
            use.kind.zero_inputs(model.get_submodule(use.name), columns)
    return len(dead)


@dataclass
class ZooRow:
    name: str
    params_before: int
    params_after: int
    error: float  # max |pruned - planted| / max |planted|, every output leaf, a second input
    frozen: list[str]  # the most common reasons channels were kept
    prune_seconds: float = 0.0  # lit.prune alone: trace, plan, slice, self-check
    merged_folded: int = 0
    merged_kept: int = 0
    check_passed: bool | None = None
    exporter: str | None = None  # which exporter wrote the file (lit.onnx.io.export's choice)

    @property
    def removed(self) -> float:
        return 1 - self.params_after / self.params_before


def evaluate(name: str, with_export: bool = False, seed: int = 0) -> ZooRow:
    """Build, plant, prune at a threshold only exact zeros pass (round-to 1), compare; optionally
    merge, export and `lit check` the ONNX file."""
    from collections import Counter

    from lit.apply.outputs import max_relative_change
    from lit.apply.pruning import prune
    from lit.graph.channel_graph import build_channel_graph, trace_for_channels
    from lit.plan.macs import count_params

    builder, shape = ZOO[name]
    torch.manual_seed(seed)
    model = randomize_norms(builder().eval(), seed)
    example = torch.randn(*shape, generator=torch.Generator().manual_seed(seed))
    plant_dead_channels(model, example, seed=seed)
    start = time.perf_counter()
    result = prune(model, example, threshold=1e-6, round_to=1)
    seconds = time.perf_counter() - start
    other = torch.randn(2, *shape[1:], generator=torch.Generator().manual_seed(seed + 1))
    with torch.no_grad():
        error = max_relative_change(model(other), result.model(other))
    graph = build_channel_graph(trace_for_channels(model, example))
    reasons = Counter(why.split(": ", 1)[-1] for why in graph.frozen_classes().values())
    row = ZooRow(name, count_params(model), count_params(result.model), error,
                 [f"{why} ({n})" for why, n in reasons.most_common(3)], seconds)
    if with_export:
        row.merged_folded, row.merged_kept, row.check_passed, row.exporter = _merge_and_check(result.model, example)
    return row


def _merge_and_check(model: nn.Module, example: torch.Tensor) -> tuple[int, int, bool, str]:
    import tempfile
    from pathlib import Path

    import numpy as np

    from lit.apply.batchnorm_merge import merge_batchnorm
    from lit.onnx.io import export, parity_check

    merged = merge_batchnorm(model, example)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        exported = export(merged.model, example, path, fold=True)  # as `lit export` does
        inputs = np.random.default_rng(0).standard_normal((2, *example.shape[1:])).astype(np.float32)
        rows = parity_check(model, path, inputs, 1e-4, 1e-4)
    return len(merged.folded), len(merged.kept), all(r.passed for r in rows), exported.exporter


def available() -> bool:
    return import_vision("torchvision") is not None and import_vision("timm") is not None


def fraction_removing(rows: list[ZooRow], at_least: float = 0.2) -> float:
    return sum(r.removed >= at_least for r in rows) / max(1, len(rows))


def geometric_mean(values: list[float]) -> float:
    return math.exp(sum(math.log(v) for v in values) / len(values)) if values else float("nan")
