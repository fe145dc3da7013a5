"""ONNX: reading weights for inspection (export and the parity check join here later)."""
from __future__ import annotations

import numpy as np
import torch

from lit.layers import Layer

_LAYOUTS = {"Conv": "conv", "ConvTranspose": "transposed"}


def _constants(model) -> dict[str, tuple[str, np.ndarray]]:
    """Tensor name -> (layer name, array) for initializers and Constant nodes."""
    from onnx import numpy_helper

    found = {init.name: (init.name, numpy_helper.to_array(init)) for init in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant" and node.output:
            for attr in node.attribute:
                if attr.name == "value":
                    found[node.output[0]] = (node.name or node.output[0], numpy_helper.to_array(attr.t))
    return found


def _attribute(node, name: str, default):
    from onnx import helper

    for attr in node.attribute:
        if attr.name == name:
            return helper.get_attribute_value(attr)
    return default


def layers_of_onnx(model) -> list[Layer]:
    constants = _constants(model)
    layers = []
    for node in model.graph.node:
        weight_name = node.input[1] if len(node.input) > 1 else None
        if weight_name not in constants:
            continue
        name, array = constants[weight_name]
        if not np.issubdtype(array.dtype, np.floating):
            continue
        bias = constants.get(node.input[2])[1] if len(node.input) > 2 and node.input[2] in constants else None
        if node.op_type in _LAYOUTS and array.ndim >= 3:
            layout, groups, weight = _LAYOUTS[node.op_type], int(_attribute(node, "group", 1)), array
        elif node.op_type == "Gemm" and array.ndim == 2:
            layout, groups = "linear", 1
            weight = array if _attribute(node, "transB", 0) else array.T
        elif node.op_type == "MatMul" and array.ndim == 2:
            layout, groups, weight, bias = "linear", 1, array.T, None
        else:
            continue
        params = array.size + (bias.size if bias is not None else 0)
        tensor = torch.from_numpy(np.array(weight, dtype=np.float32))
        layers.append(Layer(name, node.op_type, tensor, layout, groups, int(params)))
    return layers
