"""ONNX: weights for inspection, export without hidden BatchNorm folding, and the parity check.

``onnx`` is imported where it is used: it costs a second at start-up, and most commands never touch it."""
from __future__ import annotations

import contextlib
import io
import logging
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lit.apply.outputs import leaves, named_leaves
from lit.errors import CheckFailed, LitError, first_line
from lit.formats.atomic import atomic_write
from lit.modes import evaluating
from lit.onnx.access import attributes
from lit.onnx.rewrites import bypass
from lit.onnx.runtime import ort_session

# --- export ------------------------------------------------------------------------------

def output_names(model, example: torch.Tensor) -> list[str]:
    """One ONNX output per tensor leaf of the model's output: ``output``, ``output_0``..., dict keys."""
    with torch.no_grad():
        names = [name for name, _ in named_leaves(model(example))]
    if not names:
        raise LitError("the model's output holds no tensor; nothing to export")
    return names


def drop_identity_batchnorms(proto) -> int:
    """Remove BatchNormalization nodes that compute their input exactly (mean 0, var 1, scale 1, bias 0,
    epsilon 0: what merging leaves of a BN applied inside its module's own forward). Returns how many."""
    from onnx import numpy_helper

    constants = {init.name: numpy_helper.to_array(init) for init in proto.graph.initializer}
    for node in proto.graph.node:  # the exporter shares equal initializers through Identity nodes
        if node.op_type == "Identity" and node.input[0] in constants:
            constants[node.output[0]] = constants[node.input[0]]
    graph_outputs = {o.name for o in proto.graph.output}
    renames: dict[str, str] = {}
    dropped = []
    for node in proto.graph.node:
        if node.op_type != "BatchNormalization" or len(node.output) != 1 or node.output[0] in graph_outputs:
            continue
        values = [constants.get(name) for name in node.input[1:5]]
        if any(v is None for v in values) or attributes(node).get("epsilon", 1e-5) != 0.0:
            continue
        scale, bias, mean, var = values
        if (scale == 1).all() and (bias == 0).all() and (mean == 0).all() and (var == 1).all():
            renames[node.output[0]] = node.input[0]
            dropped.append(node)
    bypass(proto, dropped, renames)
    return len(dropped)


EXPORTERS = ("dynamo", "torchscript")


class Exported(list):
    """The output names (a list, as ``export`` always returned), which exporter wrote the file, and why
    the torch.export-based one was not used (None when it was)."""

    def __init__(self, names: list[str], exporter: str, fallback_reason: str | None = None, branches: int = 0,
                 scales: int = 0):
        super().__init__(names)
        self.exporter, self.fallback_reason = exporter, fallback_reason
        self.constant_branches = branches  # ops that read a branch's constant instead (lit.onnx.constant_branches)
        self.scales_folded = scales  # per-channel scales folded into the layer before them (lit.onnx.fusion)

    @property
    def rewrites_note(self) -> str:
        """"; 2 constant branches dropped; 18 channel scales folded" for what the folded export did, else nothing."""
        parts = [f"{self.constant_branches} constant branch{'es' if self.constant_branches != 1 else ''} dropped"
                 if self.constant_branches else "",
                 f"{self.scales_folded} channel scale{'s' if self.scales_folded != 1 else ''} folded"
                 if self.scales_folded else ""]
        return "".join(f"; {p}" for p in parts if p)


def export(model, example: torch.Tensor, path, opset: int | None = None, exporter: str = "dynamo",
           fold: bool = False, tidy: bool = False, exact_rewrites: bool = True) -> Exported:
    """Export to ONNX in eval mode (the model's own mode is restored afterwards), dynamic batch dimension.

    ``exporter="dynamo"``: torch's torch.export-based exporter, falling back to the TorchScript-based one
    where it refuses the model (``result.fallback_reason`` says why). ``fold=False`` (the default) turns
    every exporter-side folding off, so the file holds exactly the model it was given, BatchNorm
    included: a test of LIT's merge must not pass because the exporter folded BatchNorm itself. ``lit
    export`` folds (onnxscript's optimizer) only after LIT's own merge, for a clean deployed graph.
    ``tidy``: with ``fold=False``, the exporter's constant scaffolding (a BatchNorm's bias computed by
    ``Expand(CastLike(0, x), Shape(w))``) is computed into constants, every BatchNormalization kept: a plain
    standard file (``lit export --no-merge``), not one slowed by ops ONNX Runtime cannot fuse.
    ``exact_rewrites`` (with ``fold``): LIT's depth and fusion rewrites too (a branch left constant dropped, a
    per-channel scale folded into its layer); off only to measure what they give (bench/fusion_bench.py)."""
    if exporter not in EXPORTERS:
        raise LitError(f"unknown exporter {exporter!r} (known: {', '.join(EXPORTERS)})")
    with evaluating(model):
        return _export(model, example, Path(path), opset, exporter, fold and exact_rewrites, fold, tidy)


def export_deployed(model, example: torch.Tensor, path, opset: int | None = None, exporter: str = "dynamo",
                    exact_rewrites: bool = True):
    """What ``lit export`` writes, as a model is deployed: BatchNorm merged by LIT (``lit.merge``), then
    exported with the exporter's folding on and LIT's exact rewrites (``export``). Returns (the merge's result,
    the export's)."""
    from lit.apply.batchnorm_merge import merge_batchnorm

    merged = merge_batchnorm(model, example)
    return merged, export(merged.model, example, path, opset, exporter, fold=True, exact_rewrites=exact_rewrites)


@contextlib.contextmanager
def _quiet_torch():
    """The exporters' warnings, prints and torch's own error logs (a refused torch.export logs its trace)."""
    logger = logging.getLogger("torch")
    level = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), \
                contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _torch_export(model, example, tmp: Path, outputs: list[str], opset, dynamo: bool, fold: bool) -> None:
    with _quiet_torch():
        if dynamo:
            shapes = ({0: torch.export.Dim("batch")},)
            # torch.export specializes dims of size 1: a batch-1 example would fix the batch or fail
            sample = example if example.shape[0] > 1 else torch.cat([example, example])
            torch.onnx.export(model, (sample,), str(tmp), dynamo=True, optimize=fold, external_data=False,
                              input_names=["input"],
                              output_names=outputs, dynamic_shapes=shapes, opset_version=opset, verbose=False)
        else:
            axes = {name: {0: "batch"} for name in ["input", *outputs]}
            torch.onnx.export(model, (example,), str(tmp), dynamo=False, do_constant_folding=fold,
                              input_names=["input"], output_names=outputs, dynamic_axes=axes, opset_version=opset)


def _export(model, example: torch.Tensor, path: Path, opset: int | None, exporter: str, rewrites: bool, fold: bool,
            tidy: bool) -> Exported:
    outputs = output_names(model, example)
    used = {"exporter": exporter, "reason": None, "branches": 0, "scales": 0}

    def write(tmp: Path) -> None:
        import onnx

        if exporter == "dynamo":
            try:
                _torch_export(model, example, tmp, outputs, opset, True, fold)
                onnx.checker.check_model(str(tmp))
                first = onnx.load(str(tmp), load_external_data=False).graph.input[0].type.tensor_type.shape.dim[0]
                if not first.dim_param:  # its fallback strategies can specialize the batch silently
                    raise LitError("it fixed the batch dimension to the example's")
            except Exception as exc:  # the torch.export-based exporter refuses some models: say so, go on
                cause = exc
                while cause.__cause__ is not None:  # the exporter wraps torch.export's own error
                    cause = cause.__cause__
                used.update(exporter="torchscript", reason=re.sub(r"\x1b\[[0-9;]*m", "", first_line(cause, 160)))
        if used["exporter"] == "torchscript":
            _torch_export(model, example, tmp, outputs, opset, False, fold)
        proto = onnx.load(str(tmp))
        changed = drop_identity_batchnorms(proto)
        if rewrites:  # the deployed graph: a branch a prune left constant (a silent stub's) is computed no more
            from lit.onnx.constant_branches import drop_constant_branches
            from lit.onnx.fusion import fold_channel_scales

            proto, used["branches"] = drop_constant_branches(proto)
            proto, used["scales"] = fold_channel_scales(proto)  # exact fusion: a layer scale into its layer
            changed = changed or bool(used["branches"] or used["scales"])
        if tidy and not fold:
            from lit.onnx.rewrites import fold_constants, remove_unused

            proto, changed = remove_unused(fold_constants(proto)), True
        if changed:
            onnx.save(proto, str(tmp))
        onnx.checker.check_model(str(tmp))

    try:
        atomic_write(path, write)
    except LitError:
        raise
    except Exception as exc:  # the exporters raise errors of every type (torch, onnxscript, onnx)
        raise LitError(f"ONNX export failed ({first_line(exc)})") from exc
    return Exported(outputs, used["exporter"], used["reason"], used["branches"], used["scales"])


# --- the parity check --------------------------------------------------------------------

@dataclass
class OutputComparison:
    name: str
    shape: tuple[int, ...]
    max_abs_error: float
    max_rel_error: float  # max |a - b| / max |reference|
    tolerance: float  # allowed |a - b| where the reference is 0
    passed: bool


def _fits(array: np.ndarray, declared) -> bool:
    dims = list(declared.shape) if declared.shape is not None else None
    if dims is None:
        return True
    return len(dims) == array.ndim and all(not isinstance(d, int) or d == s for d, s in zip(dims, array.shape))


def compare(reference: list[np.ndarray], candidate: list[np.ndarray], names: list[str],
            rtol: float, atol_scale: float) -> list[OutputComparison]:
    rows = []
    for name, ref, got in zip(names, reference, candidate):
        ref64, got64 = ref.astype(np.float64), got.astype(np.float64)
        if ref64.shape != got64.shape:
            rows.append(OutputComparison(name, tuple(got64.shape), float("inf"), float("inf"), 0.0, False))
            continue
        scale = float(np.abs(ref64).max()) if ref64.size else 0.0
        error = np.abs(ref64 - got64)
        atol = atol_scale * scale
        finite = np.isfinite(ref64).all() and np.isfinite(got64).all()
        passed = bool(finite and (error <= atol + rtol * np.abs(ref64)).all())
        max_abs = float(error.max()) if error.size else 0.0
        rows.append(OutputComparison(name, tuple(ref64.shape), max_abs, max_abs / scale if scale else max_abs, atol, passed))
    return rows


def parity_check(model, onnx_path, inputs: np.ndarray, rtol: float, atol_scale: float) -> list[OutputComparison]:
    """Run the reference (a PyTorch model, or an ``onnx.ModelProto`` in ONNX Runtime) and the ONNX file on the
    same inputs and compare every output."""
    try:
        session = ort_session(onnx_path)
    except Exception as exc:  # onnxruntime raises its own untyped errors
        raise LitError(f"{onnx_path}: ONNX Runtime cannot load it ({first_line(exc)})") from exc
    declared = session.get_inputs()
    if len(declared) != 1:
        raise LitError(f"{onnx_path} has {len(declared)} inputs; lit check compares single-input models")
    if not _fits(inputs, declared[0]):
        raise LitError(f"{onnx_path}: input {declared[0].name!r} expects shape {declared[0].shape}, "
                       f"got inputs of shape {list(inputs.shape)}")
    try:
        candidate = session.run(None, {declared[0].name: inputs})
    except Exception as exc:  # onnxruntime raises its own untyped errors
        raise LitError(f"ONNX Runtime failed on inputs of shape {list(inputs.shape)} "
                       f"({first_line(exc)})") from exc
    if isinstance(model, torch.nn.Module):
        try:
            with torch.no_grad(), evaluating(model):
                out = model(torch.from_numpy(inputs))
        except Exception as exc:  # the user's forward() may raise anything
            raise LitError(f"the PyTorch model failed on inputs of shape {list(inputs.shape)} "
                           f"({first_line(exc)})") from exc
        reference = [t.numpy() for t in leaves(out)]
    else:  # an onnx.ModelProto: the reference file, in ONNX Runtime too
        try:
            session = ort_session(model.SerializeToString())
            reference = session.run(None, {session.get_inputs()[0].name: inputs})
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise LitError(f"ONNX Runtime failed on the reference file ({first_line(exc)})") from exc
    names = [o.name for o in session.get_outputs()]
    if len(reference) != len(candidate):
        raise CheckFailed(f"the PyTorch model has {len(reference)} outputs, the ONNX file {len(candidate)}")
    return compare(reference, candidate, names, rtol, atol_scale)
