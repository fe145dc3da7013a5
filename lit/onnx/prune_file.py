"""Pruning an ONNX file (docs/design.md, "ONNX"): plan on the imported torch graph, write
the smaller tensors back into the original graph, prove the result in ONNX Runtime.

The written file is the input graph in LIT's normal form (``lit.onnx.rewrites``: the exporter's
constant scaffolding folded) with the same inputs and outputs (names, dtypes, dynamic dims); only
the tensors of the layers the plan slices are smaller (and a grouped Conv's ``group``, a Split's
sizes, a Slice's bounds). The proof runs the pruned file and the *masked original* (the input
file with every removed channel's reader columns zeroed) in ONNX Runtime with every optimization
off, on the example and on a second seeded input (batch 2 where the batch is dynamic); nothing is
written when they differ.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from lit.apply.pruning import PruneResult, counted, plan_for
from lit.apply.self_check import SELF_CHECK_TOLERANCE, masked_original
from lit.apply.surgery import apply
from lit.errors import LitBug, LitError, first_line
from lit.graph.channel_graph import trace_for_channels
from lit.graph.tracing import example_output, require_shape
from lit.modes import evaluating
from lit.onnx.access import OnnxGraph
from lit.onnx.importer import ImportedOnnx, Source, import_onnx, with_outputs
from lit.onnx.normal_form import normalize
from lit.onnx.ops import ChannelPieces, onnx_rules
from lit.onnx.rewrites import remove_unused
from lit.onnx.runtime import run_values
from lit.onnx.tool_rewrites import float32_twin, low_precision, share_equal_copies
from lit.plan.budget import Budget, budget_of
from lit.plan.planner import Planner

IMPORT_TOLERANCE = 1e-4  # the imported torch graph against ONNX Runtime, of the largest output
# the proof's tolerance (pruned file vs masked original, of the largest value) by the file's float type: removing
# zero channels changes the order of a sum, which float16 rounds to ~1e-3
PROOF_TOLERANCE = {None: SELF_CHECK_TOLERANCE, "float16": 1e-2, "bfloat16": 1e-2}


@dataclass
class OnnxPruneResult:
    proto: object  # the pruned onnx.ModelProto
    # the plan and counts, from the imported graph; its max_output_change (pruned file vs input file) and
    # self_check_error (pruned file vs masked original) are ONNX Runtime's, at the proof values
    result: PruneResult
    weights_before: int  # float entries of every initializer and Constant
    weights_after: int
    layer_names: dict[str, str] = field(default_factory=dict)  # plan layer -> the file's name for its node


def onnx_input_shape(proto, given: tuple[int, ...] | None) -> tuple[int, ...]:
    """The shape to plan at: ``given``, or the file's own with a dynamic batch taken as 1."""
    graph_input = OnnxGraph(proto).input()
    dims = graph_input.type.tensor_type.shape.dim
    if given is not None:
        if len(given) != len(dims):
            raise LitError(f"input {graph_input.name!r} has {len(dims)} dims; --input-shape gives {len(given)}")
        return require_shape(tuple(given), f"ONNX input {graph_input.name!r}")
    shape = [d.dim_value if d.HasField("dim_value") and d.dim_value > 0 else None for d in dims]
    if shape and shape[0] is None:
        shape[0] = 1
    if None in shape:
        named = ["?" if s is None else str(s) for s in shape]
        raise LitError(f"input {graph_input.name!r} has dynamic dims ({'x'.join(named)}); pass --input-shape, "
                       f"e.g. --input-shape {','.join('64' if s is None else str(s) for s in shape)}")
    return require_shape(tuple(shape), f"ONNX input {graph_input.name!r}")


def weight_count(proto) -> int:
    return OnnxGraph(proto).float_weights()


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


def _shapes_now(imported: ImportedOnnx, model, example: torch.Tensor) -> dict[str, tuple[int, ...]]:
    """The shape in ``model`` (the pruned graph has fewer channels) of each value a flattening Reshape or a
    sized Resize reads."""
    from torch import fx

    wanted = {imported.values[value]: value for value in [*imported.flattens.values(), *imported.resized.values(),
                                                          *imported.reshapes.values()]}
    sizes: dict[str, tuple[int, ...]] = {}

    class Recorder(fx.Interpreter):
        def run_node(self, node):
            result = super().run_node(node)
            if node.name in wanted:
                sizes[wanted[node.name]] = tuple(result.shape)
            return result

    if wanted:
        with torch.no_grad():
            Recorder(model).run(example)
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
    and 0 (copy the input's) stay, as they follow by themselves. Unchanged sizes leave the node as it was."""
    written = view.constants[node.input[1]]
    sizes = np.array([v if v in (-1, 0) else size for v, size in zip(written.tolist(), pruned)], dtype=written.dtype)
    if not np.array_equal(sizes, written):
        node.input[1] = _fresh_constant(proto, node, "shape", sizes, written)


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


def write_back(proto, imported: ImportedOnnx, model, example: torch.Tensor) -> object:
    """A copy of ``proto`` with every imported layer's tensors taken from ``model`` (same layer names), each
    flattening Reshape's sample size and each sized Resize's channel count computed anew."""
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
        if getattr(module, "bias", None) is not None and "bias" not in source.tensors:
            gained.append((source.node, module))  # a constant input channel folded into a layer without a bias
        if hasattr(module, "groups"):
            for attr in out.graph.node[source.node].attribute:
                if attr.name == "group":
                    attr.i = int(module.groups)
    shapes = _shapes_now(imported, model, example)
    for shape_name, value in imported.flattens.items():
        first, second = (int(v) for v in view.constants[shape_name])
        per_sample = int(np.prod(shapes[value][1:]))
        set_constant(out, shape_name, np.array([first, -1 if second == -1 else per_sample], dtype=np.int64))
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


def proof_values(proto, layer_tensors: set[str]) -> list[str]:
    """The values the proofs compare: for each graph output, the value it is computed from by a chain of
    ops with one variable input and no layer tensor (a Sigmoid, a Softmax, a Reshape...). Those ops are
    the same function in both files, so equal values there prove equal outputs, and they are compared
    where float32 can resolve them: a saturated Sigmoid's output (1e-6 on a random input) cannot be
    compared relative to its own largest value, its input can."""
    graph = OnnxGraph(proto)
    producer, constants = graph.producer, set(graph.constants)
    found: list[str] = []
    for out in proto.graph.output:
        value = out.name
        while value in producer:
            node = producer[value]
            variable = [i for i in node.input if i and i not in constants]
            if len(variable) != 1 or len([o for o in node.output if o]) != 1 or layer_tensors & set(node.input):
                break
            value = variable[0]
        if value not in found:
            found.append(value)
    return found


def _arrays(output, count: int) -> list[np.ndarray]:
    """The imported graph's output (one tensor, or a tuple of ``count``) as arrays."""
    results = [output] if count == 1 else list(output)
    return [np.asarray(r.detach()) for r in results]


def worst_change(references: list[list[np.ndarray]], candidates: list[list[np.ndarray]]) -> float:
    """The largest difference of any compared value, relative to that value's largest magnitude, or to the
    dtype's smallest normal number where the whole value is below it (a float16 value of subnormals only, such
    as a random-init detector's raw maps, resolves 6e-8 steps: one step is no difference)."""
    worst = 0.0
    for ref_outputs, got_outputs in zip(references, candidates):
        for ref, got in zip(ref_outputs, got_outputs):
            if ref.shape != got.shape:
                return float("inf")
            if not np.issubdtype(ref.dtype, np.floating):
                worst = max(worst, 0.0 if np.array_equal(ref, got) else float("inf"))
                continue
            scale = max(float(np.abs(ref).max()) or 1.0, float(np.finfo(ref.dtype).tiny))
            worst = max(worst, float(np.abs(ref.astype(np.float64) - got).max()) / scale)
    return worst


def proof_inputs(proto, shape: tuple[int, ...]) -> list[np.ndarray]:
    from onnx import helper

    graph_input = OnnxGraph(proto).input()
    dtype = helper.tensor_dtype_to_np_dtype(graph_input.type.tensor_type.elem_type)
    first = graph_input.type.tensor_type.shape.dim[0] if graph_input.type.tensor_type.shape.dim else None
    second = (2, *shape[1:]) if first is not None and not first.HasField("dim_value") else shape
    generator = np.random.default_rng(0)
    return [generator.standard_normal(s).astype(dtype) for s in (shape, second)]


def _layer_tensors(proto, imported: ImportedOnnx) -> set[str]:
    """Every value the written file may change: the layers' tensors, the pieces' bounds."""
    found = {value for source in imported.sources.values() for value, _ in source.tensors.values()}
    for name, source in imported.sources.items():
        if isinstance(imported.module.get_submodule(name), ChannelPieces):
            found.update(n for n in proto.graph.node[source.node].input[1:] if n)
    return found


@dataclass
class OpenedOnnx:
    """An ONNX model opened for LIT to read its graph: what the prune and the cost count both start from."""

    shape: tuple[int, ...]  # the input shape planned at
    inputs: list[np.ndarray]  # the proof inputs (lit.onnx.prune_file.proof_inputs), in the file's dtype
    given_outputs: list[list[np.ndarray]]  # the file's own outputs on them, in ONNX Runtime
    work: object  # the normal form (lit.onnx.normal_form)
    precision: str | None  # "float16" or "bfloat16" for a low-precision file, else None
    planned: object  # what LIT plans on: the normal form, in float32
    imported: ImportedOnnx  # the planned graph in torch.fx
    example: torch.Tensor  # the first proof input, in the planned graph's dtype


def runnable_form(proto):
    """What ONNX Runtime runs for the proofs: the file itself, or for a bfloat16 file (ONNX Runtime has no bfloat16
    CPU kernels) its float32 twin, which computes the same function without the rounding (widening is exact, and a
    prune slices tensors: the pruned file is the same function of the twin's in bfloat16)."""
    return float32_twin(proto) if low_precision(proto) == "bfloat16" else proto


def open_onnx(proto, input_shape: tuple[int, ...] | None) -> OpenedOnnx:
    """Run the file as given (one that ONNX Runtime cannot run is refused in one line: after this, a failure is
    LIT's), bring it to the normal form, widen a float16 file to its float32 twin, and import it."""
    shape = onnx_input_shape(proto, input_shape)
    runnable = runnable_form(proto)
    inputs = proof_inputs(runnable, shape)
    try:
        given_outputs = run_values(runnable, inputs, [o.name for o in proto.graph.output])
    except Exception as exc:  # onnxruntime raises its own untyped errors (Fail, InvalidArgument, ...)
        raise LitError(f"ONNX Runtime cannot run this file at input shape {list(shape)} ({first_line(exc)})") from exc
    work = normalize(proto, shape)  # constants folded, computed flattens as Flatten (lit.onnx.rewrites)
    precision = low_precision(work)
    planned = float32_twin(work) if precision else work  # what LIT plans on: the file's graph in float32
    example = torch.from_numpy(inputs[0].astype(np.float32) if inputs[0].dtype == np.float16 else inputs[0])
    return OpenedOnnx(shape, inputs, given_outputs, work, precision, planned, import_onnx(planned, shape), example)


def prune_onnx(proto, input_shape: tuple[int, ...] | None, threshold: float, round_to: int = 1,
               target_macs: float | None = None, target_params: float | None = None,
               criterion: str = "a4", budget: Budget | None = None) -> OnnxPruneResult:
    """Prune an ONNX model; the result is proved in ONNX Runtime (LitBug, nothing returned, otherwise)."""
    if budget is not None and budget.measure == "latency":  # every door to an ONNX file's prune comes here
        raise LitError("a latency budget (--target-ms) prunes torch models for now (the model is timed as "
                       "`lit export` writes it): prune the model this file was exported from, or use --target-macs")
    opened = open_onnx(proto, input_shape)
    inputs, given_outputs, work = opened.inputs, opened.given_outputs, opened.work
    precision, planned, example = opened.precision, opened.planned, opened.example
    outputs = [o.name for o in proto.graph.output]
    values = proof_values(planned, _layer_tensors(planned, opened.imported))
    imported = with_outputs(opened.imported, values)  # its outputs: what the proofs compare
    original = run_values(runnable_form(proto), inputs, values)
    reference = run_values(planned, [example.numpy()], values) if precision else original[:1]
    # planned and sliced as lit.prune does; the proof is the one below, in ONNX Runtime on the files themselves
    # (a torch self-check of the imported graph first would prove the same plan again, at a third of the cost)
    with evaluating(imported.module):
        rules = onnx_rules()
        try:
            gm = trace_for_channels(imported.module, example, rules)
        except LitError as exc:  # the imported graph runs ops of every kind: any failure means the import is wrong
            raise LitError(f"LIT's ONNX import cannot run this file ({exc})") from exc
        mine = _arrays(example_output(gm), len(values))  # the trace's own run on the example: no second run
        if worst_change(reference, [mine]) > IMPORT_TOLERANCE:
            raise LitError(f"LIT's ONNX import does not reproduce this file (off by {worst_change(reference, [mine]):.1e} "
                           "of the largest value); not pruned")
        planner = Planner(gm, criterion, rules=rules)
        the_plan = plan_for(planner, threshold, round_to, budget_of(budget, target_macs, target_params))
        sliced = apply(imported.module, the_plan).eval()
    if not the_plan.removes_anything:  # the file as given, byte for byte: nothing to write back or prove
        result = counted(planner, imported.module, sliced, the_plan, 0.0, 0.0, "ONNX Runtime (file unchanged)")
        return OnnxPruneResult(proto, result, weight_count(proto), weight_count(proto), layer_names(work, imported))
    pruned = write_back(work, imported, sliced, example)
    masked = write_back(work, imported, masked_original(imported.module, the_plan), example)
    try:
        wanted = list(dict.fromkeys([*values, *outputs]))  # a compared value may be a graph output itself
        runs = [dict(zip(wanted, run)) for run in run_values(runnable_form(pruned), inputs, wanted)]
    except Exception as exc:  # onnxruntime's untyped errors: a pruned file it cannot run is LIT's bug
        raise LitBug(f"ONNX Runtime cannot run the pruned file ({first_line(exc)}); nothing written") from exc
    got, pruned_outputs = [[run[v] for v in values] for run in runs], [[run[o] for o in outputs] for run in runs]
    error = worst_change(run_values(runnable_form(masked), inputs, values), got)
    tolerance = PROOF_TOLERANCE[precision]
    if not error <= tolerance:
        raise LitBug(f"self-check failed: the pruned ONNX file differs from the masked original by {error:.2e} of "
                     f"the largest value in ONNX Runtime (allowed {tolerance:.0e} in {precision or 'float32'}); "
                     "nothing written")
    change = worst_change(original, got)
    if [a.shape for a in given_outputs[1]] != [a.shape for a in pruned_outputs[1]]:
        raise LitBug("the pruned ONNX file's outputs changed shape; nothing written")
    twin = " on the file's float32 twin (no bfloat16 CPU kernels)" if precision == "bfloat16" else ""
    where = f"ONNX Runtime, {precision}{twin} (to {tolerance:.0e})" if precision else "ONNX Runtime"
    result = counted(planner, imported.module, sliced, the_plan, change, error, where)
    return OnnxPruneResult(pruned, result, weight_count(proto), weight_count(pruned), layer_names(work, imported))


def layer_names(proto, imported: ImportedOnnx) -> dict[str, str]:
    """Each imported layer's name as ``lit inspect`` names the node it came from (lit.onnx.access.layer_name)."""
    graph = OnnxGraph(proto)
    return {name: graph.layer_name(proto.graph.node[source.node], source.node) for name, source in imported.sources.items()}
