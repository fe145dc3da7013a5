"""``ChannelSparsity``: sparsity training over LIT's channel classes (docs/design.md, "Sparsity training").

Call ``step()`` right after ``optimizer.step()``. By default the library owns the schedule: given a
budget (``target_macs`` or ``target_params``, a share of the original's) and the number of optimizer
steps the training will take, it removes whole channel classes on the schedule of
``lit.sparsity.schedule`` until the budget is met, by setting every weight that reads a class to
exactly zero (a class is a zero-invariant group: once its readers are zero, ``lit prune``
removes it with no output change), and keeps them there while the network recovers.

Which classes go: those whose removal costs the least loss per unit of cost saved, the loss cost
estimated to first order from the gradients the training computes anyway (the square of a class's
sum of gradient x weight, averaged between removals: Molchanov et al. 2019), the saving from the
class's share of every layer that holds it. How many go: a closed loop on the measured share a
prune would leave (``lit.sparsity.budget``), never an open-loop strength, so the learning rate,
the optimizer and its schedule play no part. A removed class fades out over the steps to the next
removal instead of vanishing at once.

``strength=`` keeps the fixed-strength proximal group lasso of earlier versions as an expert mode
(``lit.sparsity.proximal``); it needs the learning rate: ``step(lr)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lit.backtrace import Usage, backtrace
from lit.errors import LitError
from lit.graph import build_channel_graph, trace_for_channels
from lit.macs import count_macs, plan_macs
from lit.modes import evaluating
from lit.planner import Planner
from lit.significance import DEFAULT_THRESHOLD
from lit.sparsity.budget import ClassCosts
from lit.sparsity.classes import ClassParts
from lit.sparsity.proximal import shrink_factors
from lit.sparsity.schedule import Schedule


@dataclass
class SparsitySummary:
    classes: int  # prunable channel classes
    zero_classes: int  # classes whose every reader weight is exactly zero
    macs_before: int
    macs_if_pruned: int  # what `lit prune` at a threshold only exact zeros pass would leave
    strength: float | None = None  # the expert mode's strength; None under the schedule
    steps: int = 0  # optimizer steps seen
    target: float | None = None  # the budget, a share of the original's cost

    @property
    def zero_share(self) -> float:
        return self.zero_classes / self.classes if self.classes else 0.0

    def __str__(self) -> str:
        mode = f"strength {self.strength:.3g}" if self.strength is not None else f"target {self.target:.0%}"
        return (f"{self.zero_classes}/{self.classes} channel classes at zero ({100 * self.zero_share:.0f}%), "
                f"MACs if pruned {self.macs_if_pruned / max(1, self.macs_before):.0%} of {self.macs_before:,}, "
                f"{mode}, step {self.steps}")


def _check_share(name: str, value: float) -> float:
    if not isinstance(value, int | float) or not 0 < value <= 1:
        raise LitError(f"{name} must be a share of the original in (0, 1], got {value!r}")
    return float(value)


class ChannelSparsity:
    """Drives whole channel classes of ``model`` to exact zeros during training; see the module docstring.

    Args:
        model: the network (a DistributedDataParallel wrapper is unwrapped); its modules are shared, not copied.
        example: one input batch, for tracing (the model's training flags are restored after).
        target_macs: the share of the MACs per sample a prune may leave at the end, in (0, 1].
        total_steps: how many optimizer steps the training will take (``step()`` calls that follow one).
        target_params: instead of ``target_macs``, the share of the parameters.
        strength: the expert mode (fixed-strength group lasso, no target, no schedule).
        include_producers: the expert mode also shrinks what makes a class (filters, biases, BatchNorm).
        settle_threshold: at the end of the removals and after the last step, classes that ``lit prune
            --thresh`` this would still remove are zeroed too, so that such a prune changes nothing
            (None: not done).
    """

    def __init__(self, model: nn.Module, example: torch.Tensor, target_macs: float | None = None,
                 total_steps: int | None = None, *, target_params: float | None = None, strength: float | None = None,
                 include_producers: bool = False, settle_threshold: float | None = DEFAULT_THRESHOLD):
        self.model = model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model
        self.strength = self._check(target_macs, target_params, total_steps, strength)
        self.settle_threshold = settle_threshold
        self.measure = "params" if target_params is not None else "macs"
        self.target = target_params if target_params is not None else target_macs
        self.schedule = Schedule(int(total_steps)) if self.strength is None else None
        with evaluating(self.model):
            self.gm = trace_for_channels(self.model, example)  # shares the model's modules: sees every update
        self.graph = build_channel_graph(self.gm)
        self.roots = self.graph.prunable_classes()
        self.position = {root: k for k, root in enumerate(self.roots)}  # class root -> its index here
        self.include_producers = include_producers
        self.parts = ClassParts(self.gm, self.graph, self.position, include_producers)
        self._copies: dict[int, ClassParts] = {}  # other copies of the model (an EMA), by id
        count = len(self.roots)
        self.dead = torch.zeros(count, dtype=torch.bool)  # at zero, and kept there
        self.fading = torch.zeros(count, dtype=torch.long)  # steps left until a removed class reaches zero
        self.importance = torch.zeros(count, dtype=torch.float64)
        self._loss_squares, self._seen = torch.zeros(count, dtype=torch.float64), 0
        self.steps = 0
        if self.schedule is not None:
            self.costs = ClassCosts(self.gm, self.graph, self.roots, self.measure)
            floor = self.costs.share_left(set(self.roots))
            if floor > self.target:
                raise LitError(f"target_{self.measure} {self.target:g} cannot be reached: with every prunable "
                               f"channel class removed, {floor:.0%} of the {self.measure} are left (the rest is "
                               "frozen: inputs, outputs, ops LIT keeps whole; see lit.explain)")
        self._fingerprint = self._parameters_now()

    @staticmethod
    def _check(target_macs, target_params, total_steps, strength):
        if strength is not None:
            if target_macs is not None or target_params is not None:
                raise LitError("strength= is the fixed-strength expert mode: give it or a target, not both")
            if not isinstance(strength, int | float) or strength < 0:
                raise LitError(f"strength must be a number >= 0, got {strength!r}")
            return float(strength)
        if (target_macs is None) == (target_params is None):
            raise LitError("give one budget, target_macs= or target_params= (a share in (0, 1]), with total_steps=")
        _check_share("target_macs" if target_params is None else "target_params",
                     target_params if target_macs is None else target_macs)
        if isinstance(total_steps, bool) or not isinstance(total_steps, int) or total_steps < 1:
            raise LitError(f"total_steps must be the number of optimizer steps, an integer >= 1, got {total_steps!r}")
        return None

    def _parameters_now(self) -> list[torch.Tensor]:
        """A few entries of every trainable parameter: what an optimizer step changes."""
        return [p.detach().reshape(-1)[:8].clone() for p in self.model.parameters() if p.requires_grad]

    def _optimizer_stepped(self) -> bool:
        now = self._parameters_now()
        return any(not torch.equal(a, b) for a, b in zip(now, self._fingerprint))

    def step(self, lr: float | None = None) -> None:
        """Call right after ``optimizer.step()``. A call after which the parameters did not change (a
        gradient-accumulation micro-step, a step GradScaler skipped) is not a step. ``lr`` is needed by
        the expert mode only."""
        if not self.roots or not self._optimizer_stepped():
            return
        self.steps += 1
        if self.strength is not None:
            if lr is None:
                raise LitError("the strength= mode needs the optimizer's current learning rate: step(lr)")
            factors = shrink_factors(self.parts, self.strength, lr)
            self.dead |= factors == 0
            self.parts.scale(factors.masked_fill(self.dead, 0.0))
        else:
            self._scheduled_step()
        self._fingerprint = self._parameters_now()

    def _scheduled_step(self) -> None:
        schedule, steps = self.schedule, self.steps
        self._loss_squares += self.parts.gradient_dots().pow(2)
        self._seen += 1
        if schedule.removes_at(steps):
            fresh = self._loss_squares / self._seen
            self.importance = fresh if not self.importance.any() else 0.5 * (self.importance + fresh)
            self._loss_squares.zero_()
            self._seen = 0
            self._remove_to(schedule.share_at(steps, self.target))
        factors = torch.ones(len(self.roots), dtype=torch.float64)
        fading = self.fading > 0
        factors[fading] = (self.fading[fading] - 1).double() / self.fading[fading].double()
        self.fading[fading] -= 1
        self.dead |= fading & (self.fading == 0)
        factors[self.dead] = 0.0
        self.parts.scale(factors)
        if self.settle_threshold is not None and steps in (schedule.last, schedule.total_steps):
            self.settle(self.settle_threshold)

    def _removed_roots(self, chosen: torch.Tensor) -> set[int]:
        return {self.roots[k] for k in chosen.nonzero().flatten().tolist()}

    def _remove_to(self, share: float) -> None:
        """Start removing the cheapest classes until a prune would leave at most ``share`` of the cost."""
        committed = self.dead | (self.fading > 0)
        scores = {root: float(value) for root, value in zip(self.roots, self.importance)}
        if self.costs.share_left(self._removed_roots(committed), scores) <= share:
            return
        alive = (~committed).nonzero().flatten()
        per_cost = self.importance[alive] / self.costs.saving[alive].clamp_min(1e-12)
        order = alive[torch.argsort(per_cost, stable=True)]

        def left(k: int) -> float:
            chosen = committed.clone()
            chosen[order[:k]] = True
            return self.costs.share_left(self._removed_roots(chosen), scores)

        low, high = 0, len(order)  # left(high) <= share: the floor was checked at the start
        while high - low > 1:
            middle = (low + high) // 2
            low, high = (low, middle) if left(middle) <= share else (middle, high)
        self.fading[order[:high]] = self.schedule.every

    def settle(self, threshold: float = DEFAULT_THRESHOLD) -> int:
        """Set to zero (and keep there) every class that ``lit prune --thresh threshold`` would remove, so
        that prune changes nothing. Returns how many classes it zeroed."""
        removed, _ = backtrace(Usage(self.gm, self.graph), self.graph, threshold)  # today's weights
        position = self.position
        newly = [position[root] for root in removed if root in position and not self.dead[position[root]]]
        if newly:
            self.dead[torch.tensor(newly, dtype=torch.long)] = True
            self.fading[self.dead] = 0
            self.parts.scale((~self.dead).double())
        return len(newly)

    def zero_copy(self, other: nn.Module) -> None:
        """Set to zero, in another copy of the model (an EMA of its weights, which trainers save), every class
        this one holds at zero: the copy then prunes as exactly as the model. Call it after the copy's update."""
        parts = self._copies.get(id(other))
        if parts is None:
            parts = self._copies[id(other)] = ClassParts(self.gm, self.graph, self.position, self.include_producers,
                                                         model=other)
        if bool(self.dead.any()):
            parts.scale((~self.dead).double())

    def group_norms(self) -> torch.Tensor:
        """Per class, the L2 norm of all its entries (0 exactly when the class is at zero)."""
        return self.parts.norms()

    def summary(self) -> SparsitySummary:
        # the traced copy shares the model's weights; the channel graph depends on the structure only
        the_plan = Planner(self.gm, graph=self.graph).plan(threshold=1e-12, round_to=1)
        zero = int((self.group_norms() == 0).sum())
        return SparsitySummary(len(self.roots), zero, count_macs(self.gm), plan_macs(self.gm, the_plan),
                               self.strength, self.steps, self.target)
