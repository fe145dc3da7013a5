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

    @property
    def speedup(self) -> float:
        return self.model_ms / self.narrowest_ms

    def sentence(self) -> str:
        return (f"Narrowing ceiling: with every prunable channel removed (widths rounded up to {self.round_to}, "
                f"{self.macs_share:.1%} of the MACs) it runs {self.narrowest_ms:.2f} ms against {self.model_ms:.2f} ms, "
                f"{self.speedup:.1f}x ({self.timing}): about as fast as narrowing its widths can make it on this "
                "machine; past that, only removing operators helps")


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
    """The model and its narrowest networks (``CEILING_ROUNDINGS``) deployed and timed in alternating blocks in ONNX Runtime:
    narrowing the widths cannot make the model much faster than the fastest of them, which keeps every
    operator; past it, only removing operators can. None when no narrowest network can be exported."""
    from lit.apply.surgery import apply
    from lit.cost.timing import Timing, file_latencies
    from lit.errors import LitBug, LitError
    from lit.onnx.runtime import HOT
    from lit.plan.macs import count_macs, plan_macs

    threads = timing_threads(threads)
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
    timing = Timing(HOT, threads, int(example.shape[0]), repeats).describe()
    return NarrowingCeiling(times["model"] * 1e3, times[best] * 1e3, best, share, timing)
