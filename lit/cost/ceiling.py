"""The narrowing ceiling: how fast the model runs with every prunable channel class removed (widths rounded
to LIT's and ONNX Runtime's blocks), timed against the model in alternating blocks (lit.cost.timing), hot:
what pruning widths can reach here."""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import fx, nn

from lit.cost.ort_profile import timing_threads
from lit.modes import evaluating
from lit.onnx.io import export_deployed
from lit.plan.prune_plan import PrunePlan

CEILING_ROUNDINGS = (1, 8, 16)  # LIT's own and ORT's CPU blocking (NCHWc 8 on AVX2, 16 on AVX-512)


@dataclass(frozen=True)
class NarrowingCeiling:
    """How fast the narrowest network a prune of this model can leave runs, timed against the model in blocks."""

    model_ms: float
    narrowest_ms: float
    round_to: int  # the rounding whose narrowest network ran fastest
    macs_share: float  # its MACs, a share of the model's
    timing: str = ""  # how both were timed (lit.cost.timing.Timing.describe)
    depth_ms: float | None = None  # the narrowest with its emptied branches dropped (``narrowing_ceiling(depth=)``)

    @property
    def speedup(self) -> float:
        return self.model_ms / self.narrowest_ms

    def sentence(self) -> str:
        return (f"Narrowing ceiling: with every prunable channel removed (widths rounded up to {self.round_to}, "
                f"{self.macs_share:.1%} of the MACs) it runs {self.narrowest_ms:.2f} ms against {self.model_ms:.2f} ms, "
                f"{self.speedup:.1f}x ({self.timing}): about as fast as narrowing its widths can make it on this "
                "machine; past that, only removing operators helps")


def _narrowest_plans(model: nn.Module, example: torch.Tensor, roundings: tuple[int, ...],
                     depth: bool = False) -> tuple[fx.GraphModule, dict[int, PrunePlan], PrunePlan | None]:
    """One trace of ``model``; per rounding, the plan that removes every prunable channel class, each emptied group's
    stub read as it is (narrowing only: every operator stays); with ``depth``, that plan at rounding 1 with the stubs
    silent (``PrunePlan.silent``: what depth adds, `lit export` dropping the branches they leave constant)."""
    from lit.graph.channel_graph import trace_for_channels
    from lit.plan.planner import Planner

    planner = Planner(trace_for_channels(model, example))
    every_class = set(planner.graph.prunable_classes())
    plans = {r: planner.plan_removing(every_class, {}, r, stubs=False) for r in roundings}
    return planner.gm, plans, planner.plan_removing(every_class, {}, 1) if depth else None


def narrowest(model: nn.Module, example: torch.Tensor, round_to: int = 1) -> nn.Module:
    """A copy of ``model`` with every prunable channel class removed, widths rounded up to ``round_to``: the
    narrowest network a prune can leave (same operators, meaningless weights: for timing only)."""
    from lit.apply.surgery import apply

    with evaluating(model):
        _, plans, _ = _narrowest_plans(model, example, (round_to,))
        return apply(model, plans[round_to]).eval()


def narrowing_ceiling(model: nn.Module, example: torch.Tensor, threads: int | None = None,
                      repeats: int = 100, depth: bool = False) -> NarrowingCeiling | None:
    """The model and its narrowest networks (``CEILING_ROUNDINGS``) deployed and timed in alternating blocks in ONNX Runtime:
    narrowing the widths cannot make the model much faster than the fastest of them, which keeps every
    operator; past it, only removing operators can. None when no narrowest network can be exported. ``depth``:
    also time the narrowest with the stubs silent, as `lit export` writes it (every branch left constant dropped)."""
    from lit.apply.surgery import apply
    from lit.cost.timing import Timing, file_latencies
    from lit.errors import LitBug, LitError
    from lit.onnx.runtime import HOT
    from lit.plan.macs import count_macs, plan_macs

    threads = timing_threads(threads)
    with evaluating(model), tempfile.TemporaryDirectory() as tmp:
        gm, plans, deepest = _narrowest_plans(model, example, CEILING_ROUNDINGS, depth)
        paths = {"model": Path(tmp) / "model.onnx"}
        export_deployed(model, example, paths["model"])
        for round_to, the_plan in [*plans.items(), *([("depth", deepest)] if deepest else [])]:
            path = Path(tmp) / f"{round_to}.onnx"
            try:  # a network a few channels wide, its weights meaningless, can fail the merge's own check
                export_deployed(apply(model, the_plan).eval(), example, path)
            except (LitError, LitBug):
                continue
            paths[round_to] = path
        if len(paths) == 1:
            return None
        times = file_latencies(paths, example, repeats, threads)
    widths = [r for r in paths if r not in ("model", "depth")]
    if not widths:
        return None
    best = min(widths, key=times.get)
    share = plan_macs(gm, plans[best]) / max(1, count_macs(gm))
    timing = Timing(HOT, threads, int(example.shape[0]), repeats).describe()
    depth_ms = times["depth"] * 1e3 if "depth" in times else None
    return NarrowingCeiling(times["model"] * 1e3, times[best] * 1e3, best, share, timing, depth_ms)
