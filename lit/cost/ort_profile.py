"""What each layer costs, measured: ONNX Runtime time per layer from ORT's profiler.

Time is measured on the model exported as ``lit export`` writes it, in ONNX Runtime on the CPU with
graph optimizations up to "extended": BatchNorm and activations are fused into the convolutions
as in deployment, but the NCHWc layout pass, which renames the nodes it rewrites, is off so that
every convolution's time can be traced back to its module (through its weight's name).
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from lit.cost.counting import LayerCost
from lit.errors import LitError, first_line

_LAYER_OPS = {"Conv", "ConvTranspose", "Gemm", "MatMul"}


@dataclass
class TimeProfile:
    """ONNX Runtime's profile of one model: per layer, and where the rest of the time goes."""

    per_layer: dict[str, float]  # module name -> ms per run (its convolution or matmul node)
    total_ms: float  # wall time per run at the "extended" level, measured around session.run
    kernels_ms: float  # every node's kernel time per run
    deployed_ms: float  # wall time per run at ORT's full optimization, unprofiled, hot (what deployment gets)
    threads: int
    runs: int
    machine: str  # what it was measured on, for the page to say
    unmapped: list[str] = field(default_factory=list)  # layer nodes whose module could not be named
    deployed_nospin_ms: float | None = None  # the same with the thread pool sleeping between runs
    timing: str = ""  # how deployed_ms was measured (lit.cost.timing.Timing.describe)

    def deployed_line(self) -> str:
        """The deployed time in both regimes and how it was measured, in one line."""
        nospin = f", {self.deployed_nospin_ms:.2f} ms nospin" if self.deployed_nospin_ms is not None else ""
        return f"{self.deployed_ms:.2f} ms hot{nospin} ({self.timing})"


def with_times(costs: list[LayerCost], profile: TimeProfile) -> list[LayerCost]:
    return [LayerCost(c.name, c.macs, c.params, c.activation_bytes, profile.per_layer.get(c.name)) for c in costs]


def _weight_owners(proto) -> dict[str, str]:
    """ONNX layer node name -> the module whose weight it reads ("a.b.weight" -> "a.b")."""
    owners = {}
    for node in proto.graph.node:
        if node.op_type in _LAYER_OPS and len(node.input) > 1 and node.input[1].endswith(".weight"):
            owners[node.name] = node.input[1][: -len(".weight")]
    return owners


@dataclass
class NodeTime:
    node: str  # the ONNX node's name (as ORT's profiler reports it)
    op: str  # the kernel ORT ran (Conv, FusedConv, ...)
    ms: float  # per run


def profile_onnx(path: Path, feed: dict, threads: int, runs: int, warmup: int = 5,
                 optimize: str = "extended") -> tuple[float, list[NodeTime]]:
    """ONNX Runtime with its profiler on: (wall ms per run, each node's kernel ms per run). ``optimize``:
    "extended" (fusions, node names kept) or "all" (plus the NCHWc layout pass: deployment)."""
    import onnxruntime as ort

    from lit.onnx.runtime import HOT, LOG_SEVERITY

    levels = {"extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
              "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
    options = ort.SessionOptions()
    options.graph_optimization_level = levels[optimize]
    HOT.apply(options, threads)
    options.enable_profiling, options.profile_file_prefix = True, str(Path(path).with_suffix("")) + "_profile"
    options.log_severity_level = LOG_SEVERITY
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    start = time.perf_counter()  # over the same runs the profile holds (warm-up included), so that the
    for _ in range(warmup + runs):  # layers' shares of a run add up to at most 100% even on a busy machine
        session.run(None, feed)
    wall = (time.perf_counter() - start) / (runs + warmup) * 1e3
    profile = Path(session.end_profiling())
    events = json.loads(profile.read_text())
    profile.unlink()
    nodes: dict[tuple[str, str], float] = {}
    for event in events:
        if event.get("cat") == "Node" and event.get("name", "").endswith("_kernel_time"):
            key = (event["name"][: -len("_kernel_time")], event.get("args", {}).get("op_name", ""))
            nodes[key] = nodes.get(key, 0.0) + event["dur"] / 1e3 / (runs + warmup)  # warm-up runs are in it
    return wall, [NodeTime(name, op, ms) for (name, op), ms in nodes.items()]


def wall_ms(path: Path, feed: dict, threads: int, runs: int, regime=None) -> float:
    """Median wall time of a run at ORT's full optimization (the NCHWc layout pass included), profiler off,
    in ``regime`` (default hot), in blocks of back-to-back runs (lit.cost.timing)."""
    from lit.cost.timing import blocked
    from lit.onnx.runtime import HOT, ort_session

    session = ort_session(path, optimize=True, threads=threads, regime=regime or HOT)
    return blocked({"run": lambda: session.run(None, feed)}, runs)["run"] * 1e3


def timing_threads(threads: int | None) -> int:
    """The threads a timing runs on: those asked for, else this machine's cores up to 4."""
    return threads or min(4, os.cpu_count() or 1)


def measure_time(model: nn.Module, example: torch.Tensor, threads: int | None = None, runs: int = 30,
                 warmup: int = 5) -> TimeProfile:
    """Export ``model`` deployed (BatchNorm merged, folding on; ``lit.cost.timing.export_for_timing``), run it
    ``runs`` times in ONNX Runtime with its profiler on, and attribute each convolution's or matmul's
    kernel time to its module; then time the whole run at ORT's full optimization too."""
    import onnx

    from lit.cost.timing import export_for_timing

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        export_for_timing(model, example, path)
        return _measured(path, {"input": example.detach().cpu().numpy()}, _weight_owners(onnx.load(str(path))),
                         threads, runs, warmup)


def measure_file_time(proto, input_shape: tuple[int, ...] | None = None, threads: int | None = None, runs: int = 30,
                      warmup: int = 5) -> TimeProfile:
    """``measure_time`` of an ONNX model as given (no export): each conv/matmul node's kernel time under the
    file's layer name for it (``lit inspect``'s), at ``input_shape`` (the file's own, a dynamic batch as 1)."""
    from lit.onnx.access import OnnxGraph
    from lit.onnx.file_inputs import feeds, file_inputs
    from lit.onnx.prune_file import onnx_input_shapes, shape_words

    graph = OnnxGraph(proto)
    shapes = onnx_input_shapes(proto, input_shape)
    owners = {node.name: graph.layer_name(node, k) for k, node in enumerate(proto.graph.node)
              if node.op_type in _LAYER_OPS and node.name}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        path.write_bytes(proto.SerializeToString())
        feed = dict(zip([i.name for i in file_inputs(proto)], feeds(proto, shapes)[0]))
        try:
            return _measured(path, feed, owners, threads, runs, warmup)
        except Exception as exc:  # onnxruntime's own errors (InvalidGraph, Fail...) are the file's, as given
            if not type(exc).__module__.startswith("onnxruntime"):
                raise
            raise LitError(f"ONNX Runtime cannot run this file at input shape {shape_words(shapes)}, so it cannot be timed "
                           f"here ({first_line(exc)})") from exc


def _measured(path: Path, feed: dict, owners: dict[str, str], threads: int | None, runs: int,
              warmup: int) -> TimeProfile:
    """The profile of one ONNX file: per-layer kernel times (``owners``: node name -> layer name), the whole run
    profiled, and deployed (every optimization on) in both regimes."""
    from lit.cost.timing import Timing, machine
    from lit.onnx.runtime import HOT, NOSPIN

    threads = timing_threads(threads)
    wall, nodes = profile_onnx(path, feed, threads, runs, warmup)
    deployed = wall_ms(path, feed, threads, runs, HOT)
    deployed_nospin = wall_ms(path, feed, threads, runs, NOSPIN)
    per_layer: dict[str, float] = {}
    unmapped = set()
    for node in nodes:
        if node.node in owners:
            per_layer[owners[node.node]] = per_layer.get(owners[node.node], 0.0) + node.ms
        elif node.op in _LAYER_OPS | {"FusedConv", "FusedGemm", "FusedMatMul"}:
            unmapped.add(node.node)
    batch = int(next(iter(feed.values())).shape[0])
    timing = Timing(HOT, threads, batch, runs).conditions()  # both regimes: named by deployed_line
    return TimeProfile(per_layer, wall, sum(n.ms for n in nodes), deployed, threads, runs, machine(), sorted(unmapped),
                       deployed_nospin, timing)
