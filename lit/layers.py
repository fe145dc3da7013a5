"""What LIT analyses: the weighted layers of a model, whatever file it came from."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lit.families import CONVS, TRANSPOSED_CONVS
from lit.significance import Layout


@dataclass
class Layer:
    name: str
    type: str
    weight: torch.Tensor  # native layout, see significance.filter_major
    layout: Layout
    groups: int = 1
    params: int = 0  # weight + bias

    @property
    def channels(self) -> int:
        if self.layout == "transposed":
            return int(self.weight.shape[0])
        return int(self.weight.shape[1]) * (self.groups if self.layout == "conv" else 1)

    @property
    def filters(self) -> int:
        if self.layout == "transposed":
            return int(self.weight.shape[1]) * self.groups
        return int(self.weight.shape[0])

    @property
    def kernel(self) -> list[int]:
        return [int(k) for k in self.weight.shape[2:]] if self.layout != "linear" else [1, 1]


def module_layout(module: nn.Module) -> Layout | None:
    """The weight layout of a module LIT analyses, or None for every other module."""
    if isinstance(module, CONVS):
        return "conv"
    if isinstance(module, TRANSPOSED_CONVS):
        return "transposed"
    if isinstance(module, nn.Linear):
        return "linear"
    return None


def layers_of_module(model: nn.Module) -> list[Layer]:
    layers = []
    for name, module in model.named_modules():
        layout = module_layout(module)
        if layout is None or not isinstance(getattr(module, "weight", None), torch.Tensor):
            continue
        bias = getattr(module, "bias", None)
        params = module.weight.numel() + (bias.numel() if isinstance(bias, torch.Tensor) else 0)
        layers.append(Layer(name, type(module).__name__, module.weight.detach(), layout, getattr(module, "groups", 1), params))
    return layers


def layers_of_scripted(model: torch.jit.ScriptModule) -> list[Layer]:
    """TorchScript keeps module names and original class names; traced modules may lose `groups`."""
    layers = []
    for name, module in model.named_modules():
        kind = getattr(module, "original_name", type(module).__name__)
        layout = _layout_by_class_name(kind)
        weight = getattr(module, "weight", None) if layout else None
        if not isinstance(weight, torch.Tensor):
            continue
        groups = int(getattr(module, "groups", 1))
        bias = getattr(module, "bias", None)
        params = weight.numel() + (bias.numel() if isinstance(bias, torch.Tensor) else 0)
        layers.append(Layer(name, kind, weight.detach(), layout, groups, params))
    return layers


def _layout_by_class_name(kind: str) -> Layout | None:
    for classes, layout in ((CONVS, "conv"), (TRANSPOSED_CONVS, "transposed"), ((nn.Linear,), "linear")):
        if kind in {c.__name__ for c in classes}:
            return layout
    return None


def layers_of_state_dict(state: dict[str, torch.Tensor]) -> list[Layer]:
    """Without an architecture, a `.weight` of 3-5 dims is taken as a Conv and of 2 dims as a Linear
    (groups=1: a state_dict does not record it)."""
    layers = []
    for key, tensor in state.items():
        if not key.endswith("weight") or not isinstance(tensor, torch.Tensor) or not tensor.is_floating_point():
            continue
        if tensor.dim() not in (2, 3, 4, 5):
            continue
        name = key[: -len(".weight")] if key.endswith(".weight") else key
        bias = state.get(name + ".bias")
        params = tensor.numel() + (bias.numel() if isinstance(bias, torch.Tensor) else 0)
        layout: Layout = "linear" if tensor.dim() == 2 else "conv"
        kind = "Linear" if layout == "linear" else f"Conv{tensor.dim() - 2}d"
        layers.append(Layer(name, kind, tensor, layout, 1, params))
    return layers
