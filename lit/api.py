"""The few conveniences the public API adds on top of the modules (``import lit`` lists them all)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from lit.apply.batchnorm_merge import MergeResult
from lit.cost.inspection import Inspection, LayerReport, require_layers
from lit.cost.inspection import analyze as analyze_layers
from lit.errors import LitError
from lit.formats.loaded import LoadedModel, require_module
from lit.formats.registry import load
from lit.formats.weighted_layers import layers_of_module
from lit.onnx.io import OutputComparison, parity_check
from lit.significance import DEFAULT_THRESHOLD

EXAMPLE_MODEL = Path(__file__).resolve().parent / "data" / "example_shg.pt"  # the bundled trained SHG


def _door(model, example, trust_pickle: bool, command: str):
    """The model as LIT acts on it, whichever door it came through, and its example: an ``nn.Module`` (the example
    given, else a random one of the shape its file records), an ``onnx.ModelProto`` (the example, if given, only
    sets the input shape), or a ``LoadedModel`` without an architecture (example None); from a module, a
    ModelProto, a ``LoadedModel`` or a path of any format (``lit.formats.registry``). The one place
    ``lit.prune``, ``lit.inspect`` and ``lit.merge`` resolve it."""
    from lit.graph.tracing import example_input

    if isinstance(model, (str, Path)):
        model = load(model, trust_pickle)
    if isinstance(model, LoadedModel):
        if model.onnx_model is not None:
            return model.onnx_model, example
        if not model.prunable:
            return model, None
        if example is None and model.input_shape is not None:
            example = example_input(model.input_shape, str(model.path))
        model = model.module
    if _is_onnx(model):
        return model, example
    if not isinstance(model, nn.Module):
        raise LitError(f"lit.{command}: expected an nn.Module, an onnx.ModelProto or a model file's path, "
                       f"not {type(model).__name__}")
    return model, example


def _is_onnx(model) -> bool:
    return type(model).__name__ == "ModelProto" and type(model).__module__.startswith("onnx")


def _input_shape(example) -> tuple[int, ...] | None:
    from lit.inputs import as_inputs

    return tuple(as_inputs(example).first.shape) if example is not None else None


def analyze(model: nn.Module | LoadedModel | str | Path, threshold: float = DEFAULT_THRESHOLD,
            trust_pickle: bool = False) -> list[LayerReport]:
    """A.4 channel and filter significance of every conv/linear layer of a module, an ONNX ModelProto or a
    model file (its weights alone: no example needed)."""
    from lit.formats.weighted_layers import layers_of_onnx

    if isinstance(model, (str, Path)):
        model = load(model, trust_pickle)
    if isinstance(model, LoadedModel):
        layers = model.layers()
    elif _is_onnx(model):
        layers = layers_of_onnx(model)
    else:
        layers = layers_of_module(model)
    return analyze_layers(require_layers(layers, type(model).__name__), threshold)


def inspect(model, example=None, threshold: float = DEFAULT_THRESHOLD, round_to: int = 1,
            trust_pickle: bool = False) -> Inspection:
    """``lit inspect`` as data, whichever door: A.4 significance per layer beside what ``lit.prune`` at the same
    threshold and round-to keeps (``Inspection.removable``, the prune's own plan). Without an example (a torch
    module, or a file that records no input shape) or an architecture there is no plan: ``not_planned`` says
    why, and the significance is still there."""
    from lit.cost.removable import removable_in_module, removable_in_onnx
    from lit.plan.planner import check_round_to

    check_round_to(round_to)
    subject, example = _door(model, example, trust_pickle, "inspect")
    reports = analyze(subject, threshold)
    if _is_onnx(subject):
        removable, plan = removable_in_onnx(subject, _input_shape(example), threshold, round_to)
    elif isinstance(subject, LoadedModel):
        return Inspection(reports, threshold, round_to, not_planned=f"a {subject.kind} file has no architecture")
    elif example is None:
        return Inspection(reports, threshold, round_to, not_planned="no example input to trace the module with")
    else:
        removable, plan = removable_in_module(subject, example, threshold, round_to)
    return Inspection(reports, threshold, round_to, removable, plan)


def merge(model, example=None, trust_pickle: bool = False) -> MergeResult:
    """Fold BatchNorm into the layer before it, whichever door: a torch module (its ``example`` input; a file's
    recorded shape by default) gives a merged copy of the module, an ONNX ModelProto (or file) a merged
    ModelProto proved in ONNX Runtime. Always a ``MergeResult``; the caller's model is left as it was."""
    from lit.apply.batchnorm_merge import merge_batchnorm
    from lit.onnx.merge_file import merge_onnx

    subject, example = _door(model, example, trust_pickle, "merge")
    if _is_onnx(subject):
        return merge_onnx(subject, _input_shape(example))
    if isinstance(subject, LoadedModel):
        require_module(subject, "merge")
    if example is None:
        raise LitError("lit.merge(module, example): a torch module needs an example input")
    return merge_batchnorm(subject, example)


def check_onnx(model: nn.Module, onnx_path: str | Path, inputs: np.ndarray | torch.Tensor | None = None,
               input_shape: tuple[int, ...] | None = None, samples: int = 8, seed: int = 0,
               rtol: float = 1e-4, atol_scale: float = 1e-4) -> list[OutputComparison]:
    """``lit check``: run ``model`` and the ONNX file (ONNX Runtime, optimizations off) on ``inputs`` (or
    ``samples`` seeded random inputs of ``input_shape``) and compare every output."""
    if inputs is None:
        if input_shape is None:
            import onnxruntime  # noqa: F401  (the file's declared input shape)

            from lit.onnx.runtime import ort_session

            declared = ort_session(onnx_path).get_inputs()[0].shape
            input_shape = tuple(d if isinstance(d, int) else 1 for d in declared)
        inputs = np.random.default_rng(seed).standard_normal((samples, *input_shape[1:])).astype(np.float32)
    if isinstance(inputs, torch.Tensor):
        inputs = inputs.detach().cpu().numpy()
    return parity_check(model, onnx_path, np.ascontiguousarray(inputs, dtype=np.float32), rtol, atol_scale)


def prune(model, example=None, threshold: float = DEFAULT_THRESHOLD, round_to: int | None = None,
          target_macs: float | None = None, target_params: float | None = None, criterion="a4", rules=None,
          budget=None, trust_pickle: bool = False):
    """Plan, apply and prove, whichever door the model comes through (issue 36): an ``nn.Module`` (with its
    ``example`` input), an ``onnx.ModelProto``, or a path of any format LIT reads (``lit.formats.registry``:
    the example then defaults to the shape the file records). Always a ``PruneResult``; its ``model`` is of
    the kind given (a pruned ``ModelProto`` for an ONNX model, proved in ONNX Runtime). See
    ``lit.apply.pruning.prune`` for the rest; the caller's model is left as it was.

    ``budget=lit.Budget.latency_ms(T)`` plans to a deployed latency on this machine, by measuring
    (``lit.cost.latency_budget``; ``result.latency`` has what was measured); ``round_to`` is then chosen by
    measured speed unless given. Otherwise ``round_to`` defaults to 1."""
    from dataclasses import replace

    from lit.apply import pruning

    subject, example = _door(model, example, trust_pickle, "prune")
    latency = budget is not None and budget.measure == "latency"
    if _is_onnx(subject):
        from lit.onnx.prune_file import prune_onnx

        done = prune_onnx(subject, _input_shape(example), threshold, round_to or 1, target_macs, target_params,
                          criterion, budget)
        return replace(done.result, model=done.proto)
    if isinstance(subject, LoadedModel):
        require_module(subject, "prune")
    if example is None:
        raise LitError("lit.prune(module, example): a torch module needs an example input")
    model = subject
    if latency:
        return _prune_to_latency(model, example, budget, round_to, criterion, rules)
    return pruning.prune(model, example, threshold, 1 if round_to is None else round_to, target_macs, target_params,
                         criterion, rules, budget)


def _prune_to_latency(model: nn.Module, example, budget, round_to: int | None, criterion, rules):
    """A latency budget: the search measures candidates (lit.cost.latency_budget), the chosen plan is proved."""
    from dataclasses import replace

    from lit.apply.pruning import prove
    from lit.cost.latency_budget import plan_for_latency
    from lit.graph.channel_graph import trace_for_channels
    from lit.inputs import as_inputs
    from lit.modes import evaluating
    from lit.plan.planner import Planner

    example = as_inputs(example)
    if not example.single:
        raise LitError(f"a latency budget times the model as an ONNX file of one input; this example has several "
                       f"({example.describe()})")
    with evaluating(model):
        planner = Planner(trace_for_channels(model, example, rules), criterion, rules=rules)
    search = plan_for_latency(planner, model, example.first, budget, round_to)
    return replace(prove(planner, model, example, search.plan), latency=search)
