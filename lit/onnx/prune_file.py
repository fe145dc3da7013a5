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

from lit.apply.pruning import PruneResult, counted, plan_for
from lit.apply.self_check import SELF_CHECK_TOLERANCE, masked_original
from lit.apply.surgery import apply
from lit.errors import LitBug, LitError, first_line
from lit.graph.channel_graph import trace_for_channels
from lit.graph.tracing import example_output, require_shape
from lit.inputs import ModelInputs
from lit.modes import evaluating
from lit.onnx.access import OnnxGraph
from lit.onnx.file_inputs import FileInput, feeds, file_inputs
from lit.onnx.importer import ImportedOnnx, import_onnx, with_outputs
from lit.onnx.normal_form import normalize
from lit.onnx.ops import ChannelPieces, onnx_rules
from lit.onnx.runtime import run_values
from lit.onnx.tool_rewrites import float32_twin, low_precision
from lit.onnx.write_back import write_back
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


def onnx_input_shapes(proto, given=None) -> list[tuple[int, ...]]:
    """The shapes to plan at, one per file input: ``given`` (one shape for a file of one input, else a list of one
    per input, in the file's order), or the file's own, a dynamic batch taken as 1."""
    inputs = file_inputs(proto)
    if not inputs:
        raise LitError("this ONNX file takes no input (every graph input is an initializer): nothing to prune at")
    if given is not None:
        shapes = [tuple(given)] if all(isinstance(d, int) for d in given) else [tuple(s) for s in given]
        if len(shapes) != len(inputs):
            raise LitError(f"the file takes {len(inputs)} inputs ({', '.join(i.name for i in inputs)}); "
                           f"--input-shape gives {len(shapes)} (give it once per input, in that order)")
        for each, shape in zip(inputs, shapes):
            if len(shape) != len(each.dims):
                raise LitError(f"input {each.name!r} has {len(each.dims)} dims; --input-shape gives {len(shape)}")
        return [require_shape(shape, f"ONNX input {each.name!r}") for each, shape in zip(inputs, shapes)]
    return [_declared_shape(each) for each in inputs]


def _declared_shape(given: FileInput) -> tuple[int, ...]:
    shape = [d if isinstance(d, int) else None for d in given.dims]
    if shape and shape[0] is None:
        shape[0] = 1
    if None in shape:
        named = ["?" if s is None else str(s) for s in shape]
        raise LitError(f"input {given.name!r} has dynamic dims ({'x'.join(named)}); pass --input-shape, "
                       f"e.g. --input-shape {','.join('64' if s is None else str(s) for s in shape)}")
    return require_shape(tuple(shape), f"ONNX input {given.name!r}")


def weight_count(proto) -> int:
    return OnnxGraph(proto).float_weights()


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

    shapes: list[tuple[int, ...]]  # the input shapes planned at, one per file input
    inputs: list[list[np.ndarray]]  # the two proof runs (lit.onnx.file_inputs.feeds), in the file's dtypes
    given_outputs: list[list[np.ndarray]]  # the file's own outputs on them, in ONNX Runtime
    work: object  # the normal form (lit.onnx.normal_form)
    precision: str | None  # "float16" or "bfloat16" for a low-precision file, else None
    planned: object  # what LIT plans on: the normal form, in float32
    imported: ImportedOnnx  # the planned graph in torch.fx
    example: ModelInputs  # the first proof run, in the planned graph's dtypes


def runnable_form(proto):
    """What ONNX Runtime runs for the proofs: the file itself, or for a bfloat16 file (ONNX Runtime has no bfloat16
    CPU kernels) its float32 twin, which computes the same function without the rounding (widening is exact, and a
    prune slices tensors: the pruned file is the same function of the twin's in bfloat16)."""
    return float32_twin(proto) if low_precision(proto) == "bfloat16" else proto


def open_onnx(proto, input_shape: tuple[int, ...] | None) -> OpenedOnnx:
    """Run the file as given (one that ONNX Runtime cannot run is refused in one line: after this, a failure is
    LIT's), bring it to the normal form, widen a float16 file to its float32 twin, and import it."""
    shapes = onnx_input_shapes(proto, input_shape)
    runnable = runnable_form(proto)
    inputs = feeds(runnable, shapes)
    try:
        given_outputs = run_values(runnable, inputs, [o.name for o in proto.graph.output])
    except Exception as exc:  # onnxruntime raises its own untyped errors (Fail, InvalidArgument, ...)
        raise LitError(f"ONNX Runtime cannot run this file at input shape {shape_words(shapes)} "
                       f"({first_line(exc)})") from exc
    work = normalize(proto, shapes)  # constants folded, computed flattens as Flatten (lit.onnx.rewrites)
    precision = low_precision(work)
    planned = float32_twin(work) if precision else work  # what LIT plans on: the file's graph in float32
    example = ModelInputs(tuple(torch.from_numpy(x.astype(np.float32) if x.dtype == np.float16 else x)
                                for x in inputs[0]))
    return OpenedOnnx(shapes, inputs, given_outputs, work, precision, planned, import_onnx(planned, shapes), example)


def shape_words(shapes: list[tuple[int, ...]]) -> str:
    """``[1, 3, 64, 64]`` for one input, ``[1, 8] and [1, 8]`` for several."""
    return " and ".join(str(list(s)) for s in shapes)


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
    reference = run_values(planned, [[x.numpy() for x in example.values()]], values) if precision else original[:1]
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
