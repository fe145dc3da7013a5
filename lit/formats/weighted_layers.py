"""What LIT analyses: the weighted layers of a model, whatever file it came from."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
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


_ONNX_LAYOUTS = {"Conv": "conv", "ConvTranspose": "transposed"}


def layers_of_onnx(model) -> list[Layer]:
    """The conv/linear layers of an ONNX file (constant subgraphs folded first, so a weight shared or cast
    on its way to the node is still read), named by module path where the file records one."""
    from lit.onnx.access import OnnxGraph, attributes, is_float
    from lit.onnx.rewrites import fold_constants

    graph = OnnxGraph(fold_constants(model))
    constants = graph.constants
    layers = []
    for index, node in enumerate(graph.graph.node):
        weight_name = node.input[1] if len(node.input) > 1 else None
        if weight_name not in constants or node.op_type not in (*_ONNX_LAYOUTS, "Gemm", "MatMul"):
            continue
        name, array = graph.layer_name(node, index), constants[weight_name]
        if not is_float(array.dtype):
            continue
        array = array.astype(np.float32) if array.dtype.name == "bfloat16" else array
        bias = constants.get(node.input[2]) if len(node.input) > 2 and node.input[2] in constants else None
        if node.op_type in _ONNX_LAYOUTS and array.ndim >= 3:
            layout, groups, weight = _ONNX_LAYOUTS[node.op_type], int(attributes(node).get("group", 1)), array
        elif node.op_type == "Gemm" and array.ndim == 2:
            layout, groups = "linear", 1
            weight = array if attributes(node).get("transB", 0) else array.T
        elif node.op_type == "MatMul" and array.ndim == 2:
            layout, groups, weight, bias = "linear", 1, array.T, None
        else:
            continue
        params = array.size + (bias.size if bias is not None else 0)
        tensor = torch.from_numpy(np.array(weight, dtype=np.float32))
        layers.append(Layer(name, node.op_type, tensor, layout, groups, int(params)))
    return layers
