"""What each layer costs: MACs and activation memory per sample (from the traced shapes), parameters,
and measured ONNX Runtime time (from ORT's profiler), each also as a share of the whole model.

Time is measured on the model exported as ``lit export`` writes it, in ONNX Runtime on the CPU with
graph optimizations up to "extended": BatchNorm and activations are fused into the convolutions
as in deployment, but the NCHWc layout pass, which renames the nodes it rewrites, is off so that
every convolution's time can be traced back to its module (through its weight's name).
"""
from __future__ import annotations

import json
import math
import os
import platform
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import fx, nn

from lit.graph.tracing import layer_owner, source_module, trace
from lit.modes import evaluating
from lit.onnx.io import export_deployed
from lit.plan.macs import count_params, node_macs, own_params
from lit.plan.prune_plan import PrunePlan

_LAYER_OPS = {"Conv", "ConvTranspose", "Gemm", "MatMul"}


@dataclass
class LayerCost:
    name: str
    macs: int  # multiply-accumulates per sample, over every call of the layer
    params: int  # weight + bias
    activation_bytes: int  # the layer's output at the example input (every call)
    time_ms: float | None = None  # ONNX Runtime, per run at the example input; None: not measured or no node


@dataclass
class TimeProfile:
    """ONNX Runtime's profile of one model: per layer, and where the rest of the time goes."""

    per_layer: dict[str, float]  # module name -> ms per run (its convolution or matmul node)
    total_ms: float  # wall time per run at the "extended" level, measured around session.run
    kernels_ms: float  # every node's kernel time per run
    deployed_ms: float  # wall time per run at ORT's full optimization, unprofiled (what deployment gets)
    threads: int
    runs: int
    machine: str  # what it was measured on, for the page to say
    unmapped: list[str] = field(default_factory=list)  # layer nodes whose module could not be named


def layer_costs(model: nn.Module, example: torch.Tensor, gm: fx.GraphModule | None = None) -> list[LayerCost]:
    """Per conv/linear module of ``model``, in the order the network runs them (``gm``: a trace of
    ``model`` on ``example`` already at hand)."""
    if gm is None:
        with evaluating(model):
            gm = trace(model, example)
    costs: dict[str, LayerCost] = {}
    for node in gm.graph.nodes:
        owner = layer_owner(gm, node)
        if owner is None:
            continue
        if owner not in costs:
            module = source_module(gm, owner)
            costs[owner] = LayerCost(owner, 0, own_params(module), 0)
        costs[owner].macs += node_macs(gm, node)
        costs[owner].activation_bytes += _output_bytes(node)
    return list(costs.values())


def _output_bytes(node: fx.Node) -> int:
    meta = node.meta.get("tensor_meta")
    if meta is None or not hasattr(meta, "shape"):
        return 0
    return math.prod(meta.shape) * torch.empty((), dtype=meta.dtype).element_size()


def planned_costs(costs: list[LayerCost], the_plan: PrunePlan) -> list[LayerCost]:
    """What each layer would cost after ``the_plan`` (exact for MACs and parameters; activations scale
    with the kept output channels), without building the pruned model."""
    after = []
    for cost in costs:
        share = the_plan.kept_cost_share(cost.name)
        kept_out = the_plan.kept_shares(cost.name)[1] if cost.name in the_plan.layers else 1.0
        after.append(LayerCost(cost.name, round(cost.macs * share), round(cost.params * share),
                               round(cost.activation_bytes * kept_out)))
    return after


def cost_rows(costs: list[LayerCost], model_params: int, run_ms: float | None = None) -> list[dict]:
    """Table rows with each figure's share of the model (MACs and activations: of the layers listed, which
    hold every conv/linear MAC; parameters: of the whole model; time: of a whole run, ``run_ms``)."""
    macs = sum(c.macs for c in costs) or 1
    activations = sum(c.activation_bytes for c in costs) or 1
    timed = [c.time_ms for c in costs if c.time_ms is not None]
    total_time = run_ms or sum(timed) or 1.0
    rows = []
    for c in costs:
        row = {"layer": c.name, "MACs": c.macs, "MACs %": round(100 * c.macs / macs, 2),
               "params": c.params, "params %": round(100 * c.params / max(1, model_params), 2),
               "activation KB": round(c.activation_bytes / 1024, 1),
               "activation %": round(100 * c.activation_bytes / activations, 2)}
        if timed:
            row["ORT ms"] = None if c.time_ms is None else round(c.time_ms, 4)
            row["ORT %"] = None if c.time_ms is None else round(100 * c.time_ms / total_time, 2)
        rows.append(row)
    return rows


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

    from lit.onnx.runtime import set_timing_threads

    levels = {"extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
              "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
    options = ort.SessionOptions()
    options.graph_optimization_level = levels[optimize]
    set_timing_threads(options, threads)
    options.enable_profiling, options.profile_file_prefix = True, str(Path(path).with_suffix("")) + "_profile"
    options.log_severity_level = 3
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


def wall_ms(path: Path, feed: dict, threads: int, runs: int, warmup: int = 5) -> float:
    """Median wall time of a run at ORT's full optimization (the NCHWc layout pass included), profiler off
    (the median: on a shared machine a mean is the few runs another process interrupted)."""
    from lit.cost.timing import paired
    from lit.onnx.runtime import ort_session

    session = ort_session(path, optimize=True, threads=threads)
    for _ in range(warmup):
        session.run(None, feed)
    return paired({"run": lambda: session.run(None, feed)}, runs)["run"] * 1e3


def _timing_threads(threads: int | None) -> int:
    """The threads a timing runs on: those asked for, else this machine's cores up to 4."""
    return threads or min(4, os.cpu_count() or 1)


def measure_time(model: nn.Module, example: torch.Tensor, threads: int | None = None, runs: int = 30,
                 warmup: int = 5) -> TimeProfile:
    """Export ``model`` as ``lit export`` does (BatchNorm merged, folding on: what is deployed), run it
    ``runs`` times in ONNX Runtime with its profiler on, and attribute each convolution's or matmul's
    kernel time to its module; then time the whole run at ORT's full optimization too."""
    import onnx
    import onnxruntime as ort

    threads = _timing_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        export_deployed(model, example, path)
        owners = _weight_owners(onnx.load(str(path)))
        feed = {"input": example.detach().cpu().numpy()}
        wall, nodes = profile_onnx(path, feed, threads, runs, warmup)
        deployed = wall_ms(path, feed, threads, runs, warmup)
    per_layer: dict[str, float] = {}
    unmapped = set()
    for node in nodes:
        if node.node in owners:
            per_layer[owners[node.node]] = per_layer.get(owners[node.node], 0.0) + node.ms
        elif node.op in _LAYER_OPS | {"FusedConv", "FusedGemm", "FusedMatMul"}:
            unmapped.add(node.node)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, onnxruntime {ort.__version__}"
    return TimeProfile(per_layer, wall, sum(n.ms for n in nodes), deployed, threads, runs, machine, sorted(unmapped))


def model_costs(model: nn.Module, example: torch.Tensor) -> tuple[list[LayerCost], int]:
    """``layer_costs`` and the model's parameter count, with the model left as it was."""
    with evaluating(model):
        return layer_costs(model, example), count_params(model)


CEILING_ROUNDINGS = (1, 8, 16)  # LIT's own and ORT's CPU blocking (NCHWc 8 on AVX2, 16 on AVX-512)


@dataclass(frozen=True)
class NarrowingCeiling:
    """How fast the narrowest network a prune of this model can leave runs, timed paired with the model."""

    model_ms: float
    narrowest_ms: float
    round_to: int  # the rounding whose narrowest network ran fastest
    macs_share: float  # its MACs, a share of the model's

    @property
    def speedup(self) -> float:
        return self.model_ms / self.narrowest_ms

    def sentence(self) -> str:
        return (f"Narrowing ceiling: with every prunable channel removed (widths rounded up to {self.round_to}, "
                f"{self.macs_share:.1%} of the MACs) it runs {self.narrowest_ms:.2f} ms against {self.model_ms:.2f} ms, "
                f"{self.speedup:.1f}x (paired): about as fast as narrowing its widths can make it on this machine; "
                "past that, only removing operators helps")


def _narrowest_plans(model: nn.Module, example: torch.Tensor,
                     roundings: tuple[int, ...]) -> tuple[fx.GraphModule, dict[int, PrunePlan]]:
    """One trace of ``model`` and, per rounding, the plan that removes every prunable channel class."""
    from lit.graph.channel_graph import trace_for_channels
    from lit.plan.planner import Planner

    planner = Planner(trace_for_channels(model, example))
    every_class = set(planner.graph.prunable_classes())
    return planner.gm, {r: planner.plan_removing(every_class, {}, r) for r in roundings}


def narrowest(model: nn.Module, example: torch.Tensor, round_to: int = 1) -> nn.Module:
    """A copy of ``model`` with every prunable channel class removed, widths rounded up to ``round_to``: the
    narrowest network a prune can leave (same operators, meaningless weights: for timing only)."""
    from lit.apply.surgery import apply

    with evaluating(model):
        _, plans = _narrowest_plans(model, example, (round_to,))
        return apply(model, plans[round_to]).eval()


def narrowing_ceiling(model: nn.Module, example: torch.Tensor, threads: int | None = None,
                      repeats: int = 100) -> NarrowingCeiling | None:
    """The model and its narrowest networks (``CEILING_ROUNDINGS``) deployed and timed paired in ONNX Runtime:
    narrowing the widths cannot make the model much faster than the fastest of them, which keeps every
    operator; past it, only removing operators can. None when no narrowest network can be exported."""
    from lit.apply.surgery import apply
    from lit.cost.timing import file_latencies
    from lit.errors import LitBug, LitError
    from lit.plan.macs import count_macs, plan_macs

    threads = _timing_threads(threads)
    with evaluating(model), tempfile.TemporaryDirectory() as tmp:
        gm, plans = _narrowest_plans(model, example, CEILING_ROUNDINGS)
        paths = {"model": Path(tmp) / "model.onnx"}
        export_deployed(model, example, paths["model"])
        for round_to, the_plan in plans.items():
            path = Path(tmp) / f"{round_to}.onnx"
            try:  # a network a few channels wide, its weights meaningless, can fail the merge's own check
                export_deployed(apply(model, the_plan).eval(), example, path)
            except (LitError, LitBug):
                continue
            paths[round_to] = path
        if len(paths) == 1:
            return None
        times = file_latencies(paths, example, repeats, threads)
    best = min((r for r in paths if r != "model"), key=times.get)
    share = plan_macs(gm, plans[best]) / max(1, count_macs(gm))
    return NarrowingCeiling(times["model"] * 1e3, times[best] * 1e3, best, share)
