"""The pruned ONNX file (docs/design.md, "ONNX"): a copy of the (normalized) source with every imported layer's
tensors taken from the sliced torch layers, in the layout and element type the file stores them, and every
number of the file that names a channel count given anew: a grouped Conv's ``group``, a Split's sizes or a
Slice's bounds, a flattening or head-splitting Reshape's sizes, a sized Resize's channel count, a GroupNorm's
group count and its shapes, an LSTM's or GRU's gates and ``hidden_size``; a bias where a folded constant
channel needs one. New constants get new names (the old ones may be shared with other nodes).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from lit.errors import LitBug
from lit.inputs import ModelInputs
from lit.onnx.access import OnnxGraph
from lit.onnx.importer import ImportedOnnx, Source
from lit.onnx.ops import ChannelPieces
from lit.onnx.rewrites import remove_unused
from lit.onnx.tool_rewrites import share_equal_copies


def set_constant(proto, name: str, array: np.ndarray) -> None:
    """Replace constant ``name``'s value, kept in the element type the file stores it in (float16 stays
    float16 when the values come from a float32 plan)."""
    from onnx import helper, numpy_helper

    for k, init in enumerate(proto.graph.initializer):
        if init.name == name:
            array = array.astype(helper.tensor_dtype_to_np_dtype(init.data_type), copy=False)
            proto.graph.initializer[k].CopyFrom(numpy_helper.from_array(array, name))
            return
    for node in proto.graph.node:
        if node.op_type == "Constant" and node.output and node.output[0] == name:
            stored = next((a.t.data_type for a in node.attribute if a.name == "value"), None)
            if stored is not None:
                array = array.astype(helper.tensor_dtype_to_np_dtype(stored), copy=False)
            del node.attribute[:]
            node.attribute.add().CopyFrom(helper.make_attribute("value", numpy_helper.from_array(array)))
            return
    raise LitBug(f"ONNX tensor {name} vanished while writing the pruned file")


def _onnx_layout(module, role: str, original: tuple[int, ...]) -> np.ndarray:
    """A torch layer's tensor in the layout of the ONNX tensor it came from."""
    tensor = getattr(module, role.removesuffix(".T")).detach().cpu().numpy()
    if role.endswith(".T"):
        return np.ascontiguousarray(tensor.T)
    if tensor.ndim == len(original):
        return np.ascontiguousarray(tensor)
    shape = list(original)  # per-channel values: the one axis of the old width takes the new width
    old = max(original)
    shape[shape.index(old)] = tensor.shape[0] if tensor.ndim else 1
    return np.ascontiguousarray(tensor.reshape(shape))


def _shapes_now(imported: ImportedOnnx, model, example: ModelInputs) -> dict[str, tuple[int, ...]]:
    """The shape in ``model`` (the pruned graph has fewer channels) of each Reshape's output and of each value a
    sized Resize reads."""
    from torch import fx

    wanted = {imported.values[value]: value for value in [*imported.resized.values(), *imported.reshapes.values()]}
    sizes: dict[str, tuple[int, ...]] = {}

    class Recorder(fx.Interpreter):
        def run_node(self, node):
            result = super().run_node(node)
            if node.name in wanted:
                sizes[wanted[node.name]] = tuple(result.shape)
            return result

    if wanted:
        with torch.no_grad():
            Recorder(model).run(*example.values())
    return sizes


def _set_attribute(node, name: str, value) -> None:
    from onnx import helper

    for k, attr in enumerate(node.attribute):
        if attr.name == name:
            del node.attribute[k]
            break
    if value is not None:
        node.attribute.append(helper.make_attribute(name, value))


def _fresh_constant(proto, node, role: str, values, like: np.ndarray | None) -> str:
    """A new initializer for one input of ``node`` (the old one may be shared with other nodes), in the element
    type of the constant ``like`` it replaces (int64 where there is none)."""
    from onnx import numpy_helper

    name = f"{node.output[0]}.lit_{role}"
    dtype = like.dtype if like is not None else np.int64
    proto.graph.initializer.append(numpy_helper.from_array(np.asarray(values, dtype=dtype), name))
    return name


def _write_recurrent(node, module: nn.LSTM | nn.GRU, proto, view: OnnxGraph) -> None:
    """An ONNX LSTM / GRU after hidden units went: W, R and B from the torch layer in ONNX's gate order (new
    initializers), ``hidden_size`` the kept count, and a zero initial state left to the op's own default."""
    from lit.onnx.import_layers import TORCH_GATES, gate_order

    order = TORCH_GATES[node.op_type]
    onnx_order = [order.index(k) for k in range(len(order))]  # ONNX's blocks, each read from torch's
    hidden = module.hidden_size
    suffixes = ["", "_reverse"][:2 if module.bidirectional else 1]

    def stacked(name: str) -> np.ndarray:
        return np.stack([gate_order(getattr(module, f"{name}_l0{s}").detach().numpy(), hidden, onnx_order)
                         for s in suffixes])

    like = view.constants[node.input[1]]
    node.input[1] = _fresh_constant(proto, node, "W", stacked("weight_ih"), like)
    node.input[2] = _fresh_constant(proto, node, "R", stacked("weight_hh"), like)
    if len(node.input) > 3 and node.input[3]:
        node.input[3] = _fresh_constant(proto, node, "B", np.concatenate([stacked("bias_ih"), stacked("bias_hh")], 1),
                                        like)
    for k in range(5, len(node.input)):  # the initial states were zero (the import checked): the default
        node.input[k] = ""
    _set_attribute(node, "hidden_size", hidden)


def _write_group_norm(proto, source: Source, module: nn.GroupNorm, view: OnnxGraph) -> None:
    """The exporters' GroupNorm after whole groups went: the reshape to (N, G, -1) and the norm's G-long scale and
    B take the kept group count, a literal shape back to the input's its kept channel count."""
    reshape, norm, back = (proto.graph.node[k] for k in (source.node, *source.taken_in))
    target = view.constants[reshape.input[1]].copy()
    target[1] = module.num_groups
    reshape.input[1] = _fresh_constant(proto, reshape, "shape", target, target)
    for k, (role, fill) in enumerate((("scale", 1), ("B", 0)), start=1):
        like = view.constants[norm.input[k]]
        norm.input[k] = _fresh_constant(proto, norm, role, np.full(module.num_groups, fill), like)
    if back.input[1] in view.constants:
        shape = view.constants[back.input[1]].copy()
        shape[1] = module.num_channels
        back.input[1] = _fresh_constant(proto, back, "shape", shape, shape)


def _write_reshape(proto, node, pruned: tuple[int, ...], view: OnnxGraph) -> None:
    """A Reshape's constant sizes after the prune: each literal takes the pruned graph's size there; -1 (the rest)
    and 0 (copy the input's) stay, as they follow by themselves. Sizes given as Concat(a computed batch,
    constants): each constant piece so. Unchanged sizes leave the nodes as they were."""
    def anew(written: np.ndarray, sizes: tuple[int, ...]) -> np.ndarray:
        return np.array([v if v in (-1, 0) else s for v, s in zip(written.reshape(-1).tolist(), sizes)],
                        dtype=written.dtype).reshape(written.shape)

    if node.input[1] in view.constants:
        written = view.constants[node.input[1]]
        sizes = anew(written, pruned)
        if not np.array_equal(sizes, written):
            node.input[1] = _fresh_constant(proto, node, "shape", sizes, written)
        return
    concat = next(n for n in proto.graph.node if node.input[1] in n.output)  # lit.onnx.importer: batch first
    at = 1
    for k, piece in enumerate(concat.input[1:], start=1):
        written = view.constants[piece]
        sizes = anew(written, pruned[at:at + written.size])
        if not np.array_equal(sizes, written):
            concat.input[k] = _fresh_constant(proto, concat, f"shape{k}", sizes, written)
        at += written.size


def _write_pieces(proto, node, module: ChannelPieces, source: OnnxGraph) -> None:
    """A Split's sizes or a Slice's bounds, from the module's pieces after the prune (new initializers:
    the old ones may be shared with other nodes; each keeps the integer type of the one it replaces)."""
    opset = source.opset

    def fresh(role: str, values: list[int], like: str | None) -> str:
        return _fresh_constant(proto, node, role, values, source.constants[like] if like else None)

    if node.op_type == "Split":
        sizes = [stop - start for start, stop in module.pieces]
        if opset < 13:
            _set_attribute(node, "split", sizes)
            return
        _set_attribute(node, "num_outputs", None)
        like = node.input[1] if len(node.input) > 1 and node.input[1] else None
        while len(node.input) < 2:
            node.input.append("")
        node.input[1] = fresh("split", sizes, like)
        return
    (start, stop), = module.pieces
    if opset < 10:
        _set_attribute(node, "starts", [start])
        _set_attribute(node, "ends", [stop])
        return
    node.input[1] = fresh("starts", [start], node.input[1])
    node.input[2] = fresh("ends", [stop], node.input[2])


def write_back(proto, imported: ImportedOnnx, model, example: ModelInputs) -> object:
    """A copy of ``proto`` with every imported layer's tensors taken from ``model`` (same layer names), each
    Reshape's literal sizes (a flatten's sample size, a head split's heads) and each sized Resize's channel count
    computed anew."""
    import onnx

    view = OnnxGraph(proto)
    out = onnx.ModelProto()
    out.CopyFrom(proto)
    gained = []
    for name, source in imported.sources.items():
        module = model.get_submodule(name)
        if isinstance(module, ChannelPieces):
            _write_pieces(out, out.graph.node[source.node], module, view)
        if isinstance(module, nn.GroupNorm):
            _write_group_norm(out, source, module, view)
        for role, (value, shape) in source.tensors.items():
            set_constant(out, value, _onnx_layout(module, role, shape))
        if isinstance(module, (nn.LSTM, nn.GRU)):
            _write_recurrent(out.graph.node[source.node], module, out, view)
        elif isinstance(getattr(module, "bias", None), torch.Tensor) and "bias" not in source.tensors:
            gained.append((source.node, module))  # a constant input channel folded into a layer without a bias
        if hasattr(module, "groups"):
            for attr in out.graph.node[source.node].attribute:
                if attr.name == "group":
                    attr.i = int(module.groups)
    shapes = _shapes_now(imported, model, example)
    for index, value in imported.reshapes.items():
        if value in shapes:  # a reshape after every proved value is not run: its input did not change
            _write_reshape(out, out.graph.node[index], shapes[value], view)
    for sizes_name, value in imported.resized.items():
        sizes = view.constants[sizes_name].astype(np.int64).copy()
        sizes[1] = shapes[value][1]
        set_constant(out, sizes_name, sizes)
    stored = {t.name: t.data_type for t in out.graph.initializer}  # each constant's element type, Constants too
    stored.update({n.output[0]: a.t.data_type for n in out.graph.node if n.op_type == "Constant" and n.output
                   for a in n.attribute if a.name == "value"})
    taken = {v for n in out.graph.node for v in (*n.input, *n.output)} | set(stored)  # names in use, once
    for index, module in sorted(gained, key=lambda item: -item[0]):  # last first: the indices before stay valid
        _give_bias(out, index, module.bias.detach().cpu().numpy(), stored, taken)
    del out.graph.value_info[:]  # intermediate shapes changed; ORT infers them again
    return share_equal_copies(remove_unused(out))


def _give_bias(proto, index: int, bias: np.ndarray, stored: dict[str, int], taken: set[str]) -> None:
    """Node ``index`` (a Conv, Gemm or MatMul that had no bias) adds ``bias`` over its output channels: a Conv's
    B or a Gemm's C input (divided by its beta), an Add after a MatMul; in the element type ``stored`` gives its
    weight (float32 where the weight is computed), under names not in ``taken`` (which gains them)."""
    from onnx import TensorProto, helper, numpy_helper

    node = proto.graph.node[index]
    dtype = helper.tensor_dtype_to_np_dtype(stored.get(node.input[1], TensorProto.FLOAT))
    if node.op_type == "Gemm":
        beta = next((a.f for a in node.attribute if a.name == "beta"), 1.0)
        bias = bias / beta
    name = next(f"{node.input[1]}.lit_bias{k or ''}" for k in range(len(taken) + 1)
                if f"{node.input[1]}.lit_bias{k or ''}" not in taken)
    taken.add(name)
    proto.graph.initializer.append(numpy_helper.from_array(bias.astype(dtype), name))
    if node.op_type in ("Conv", "Gemm"):
        del node.input[2:]
        node.input.append(name)
        return
    product = f"{node.output[0]}.lit_unbiased"
    taken.add(product)
    add = helper.make_node("Add", [product, name], [node.output[0]], name=f"{node.name or node.output[0]}.lit_bias")
    node.output[0] = product
    proto.graph.node.insert(index + 1, add)
