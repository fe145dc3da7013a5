"""A latency budget (issue 40): the prune whose deployed model runs within ``target_ms`` on this machine.

MACs do not predict latency (depthwise layers cost more per MAC, widths ONNX Runtime cannot block run
slowly), so the search measures: every candidate is exported deployed (BatchNorm merged, folding on; by the
TorchScript-based exporter, 5x faster to write than torch.export's and timed alike after ORT's
optimizations) and timed in ONNX Runtime in the budget's regime (``lit.cost.timing``). It bisects over the
share of MACs the plan leaves (plans are cheap, a measurement is not; a plan already measured is not
measured again), predicting each candidate's time before measuring it from the ones measured so far (linear in
MACs between the two nearest), and reports the chosen plan's
prediction against its measurement. At the chosen threshold the roundings 1, 8 and 16 are timed and the
fastest that meets the budget is kept: the rounding is chosen by measured speed, not fixed.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from torch import nn

from lit.apply.surgery import apply
from lit.cost.timing import Timing, export_for_timing, file_latencies
from lit.errors import LitError
from lit.modes import evaluating
from lit.onnx.runtime import REGIMES
from lit.plan.budget import Budget
from lit.plan.macs import count_macs, plan_macs
from lit.plan.planner import Planner
from lit.plan.prune_plan import PrunePlan

ROUNDINGS = (1, 8, 16)


@dataclass
class LatencyPoint:
    share: float  # of the MACs the plan was asked to leave
    round_to: int
    macs: int
    ms: float  # measured
    predicted_ms: float | None = None  # before it was measured


@dataclass
class LatencySearch:
    """What the search measured and chose."""

    budget: Budget
    original_ms: float
    plan: PrunePlan
    chosen: LatencyPoint
    timing: str
    points: list[LatencyPoint] = field(default_factory=list)

    def lines(self) -> list[str]:
        c = self.chosen
        prediction = (f"predicted {c.predicted_ms:.2f} ms, measured {c.ms:.2f} ms "
                      f"({100 * (c.predicted_ms - c.ms) / c.ms:+.0f}%)" if c.predicted_ms else f"measured {c.ms:.2f} ms")
        return [f"latency budget {self.budget.ms:.2f} ms: the original runs {self.original_ms:.2f} ms; chose "
                f"{c.macs / max(1, self.points[0].macs if self.points else 1):.0%} of the MACs at round-to "
                f"{c.round_to}: {prediction} after {len(self.points)} measurements ({self.timing})"]


def _predict(points: list[LatencyPoint], macs: int) -> float | None:
    """Linear in MACs through the two measured points of different MAC counts nearest ``macs`` (None before
    there are two): latency is not linear in MACs over the whole range, but it is near a measured point."""
    near: list[LatencyPoint] = []
    for point in sorted(points, key=lambda p: abs(p.macs - macs)):
        if all(point.macs != other.macs for other in near):
            near.append(point)
        if len(near) == 2:
            break
    if len(near) < 2:
        return None
    (m0, t0), (m1, t1) = (near[0].macs, near[0].ms), (near[1].macs, near[1].ms)
    return max(0.0, t0 + (t1 - t0) * (macs - m0) / (m1 - m0))


def _key(the_plan: PrunePlan) -> tuple:
    return tuple((name, tuple(kept)) for name, kept in sorted(the_plan.keep_out.items()))


def plan_for_latency(planner: Planner, model: nn.Module, example, budget: Budget, round_to: int | None = None,
                     repeats: int = 30, steps: int = 7) -> LatencySearch:
    """The plan leaving the most MACs whose deployed model runs within ``budget.ms`` (module doc). ``round_to``:
    that rounding only; None: 1, 8 and 16 are timed at the end and the fastest kept."""
    regime, threads = REGIMES[budget.regime], budget.threads
    gm = planner.gm
    full_macs = count_macs(gm)
    with evaluating(model), tempfile.TemporaryDirectory() as tmp:
        measured: dict[tuple, LatencyPoint] = {}

        def measure(plans: dict[str, PrunePlan | None]) -> dict[str, float]:
            paths = {}
            for name, the_plan in plans.items():
                paths[name] = Path(tmp) / f"{name}.onnx"
                candidate = model if the_plan is None else apply(model, the_plan).eval()
                export_for_timing(candidate, example, paths[name])
            return {name: ms * 1e3 for name, ms in file_latencies(paths, example, repeats, threads, regime).items()}

        original_ms = measure({"original": None})["original"]
        points: list[LatencyPoint] = [LatencyPoint(1.0, round_to or 8, full_macs, original_ms)]
        rounding = round_to or 8
        if original_ms <= budget.ms:
            the_plan = planner.plan(0.0, rounding)
            return LatencySearch(budget, original_ms, the_plan, points[0], _timing(regime, threads, example, repeats),
                                 points)
        low, high, best = 0.0, 1.0, None
        for _ in range(steps):
            share = (low + high) / 2
            try:
                candidate = planner.for_budget(Budget.macs(max(share, 1e-6)), rounding)
            except LitError:  # even threshold 1 leaves more: the smallest plan there is
                low = share
                continue
            key = _key(candidate)
            if key in measured:  # the same plan at another share: measured (and predicted) already
                point = measured[key]
            else:
                macs = plan_macs(gm, candidate)
                point = measured[key] = LatencyPoint(share, rounding, macs, 0.0, _predict(points, macs))
                point.ms = measure({"candidate": candidate})["candidate"]
                points.append(point)
            if point.ms <= budget.ms:
                low, best = share, (candidate, point)
            else:
                high = share
        if best is None:
            smallest = min(points, key=lambda p: p.ms)
            raise LitError(f"no prune reaches {budget.ms:.2f} ms: the fastest measured runs {smallest.ms:.2f} ms "
                           f"({smallest.macs / full_macs:.0%} of the MACs; the original {original_ms:.2f} ms, "
                           f"{_timing(regime, threads, example, repeats)}); `lit inspect --time` shows the ceiling")
        the_plan, chosen = best
        if round_to is None:  # the rounding by measured speed, at the chosen threshold
            others = {f"r{r}": planner.plan(the_plan.threshold, r) for r in ROUNDINGS if r != chosen.round_to}
            others = {name: p for name, p in others.items() if _key(p) not in measured}
            for name, ms in (measure(others) if others else {}).items():
                alternative = others[name]
                macs = plan_macs(gm, alternative)
                point = LatencyPoint(chosen.share, int(name[1:]), macs, ms, _predict(points, macs))
                points.append(point)
                if ms < chosen.ms:
                    the_plan, chosen = alternative, point
    return LatencySearch(budget, original_ms, the_plan, chosen, _timing(regime, threads, example, repeats), points)


def _timing(regime, threads: int, example, repeats: int) -> str:
    return Timing(regime, threads, int(example.shape[0]), repeats).describe()

