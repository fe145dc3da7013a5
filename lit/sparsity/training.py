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
prune would leave (``lit.sparsity.class_costs``), never an open-loop strength, so the learning rate,
the optimizer and its schedule play no part. A removed class fades out over the steps to the next
removal instead of vanishing at once.

The fixed-strength proximal group lasso of earlier versions is the expert mode, a class of its own:
``lit.sparsity.ChannelPenalty`` (``lit.sparsity.proximal``); it needs the learning rate: ``step(lr)``.
"""
from __future__ import annotations

import torch
from torch import nn

from lit.apply.pruning import prune
from lit.errors import LitError
from lit.plan.budget import Budget, budget_of
from lit.rules import RuleTable
from lit.significance import DEFAULT_THRESHOLD
from lit.sparsity.base import ChannelTraining, SparsitySummary
from lit.sparsity.class_costs import ClassCosts
from lit.sparsity.record import record
from lit.sparsity.schedule import Schedule
from lit.sparsity.shrink import kept_indices, move_optimizer

SAMPLES = 8  # gradient samples per removal interval (the importance estimate)
SHRINK_TOLERANCE = 1e-5  # of the largest output: only exact zeros go, so float rounding is all there is


def _check_budget(budget: Budget | None, total_steps) -> Budget:
    if budget is None:
        raise LitError("give one budget, target_macs= or target_params= (a share in (0, 1]) or budget=, "
                       "with total_steps=")
    if isinstance(total_steps, bool) or not isinstance(total_steps, int) or total_steps < 1:
        raise LitError(f"total_steps must be the number of optimizer steps, an integer >= 1, got {total_steps!r}")
    return budget


class ChannelSparsity(ChannelTraining):
    """Drives whole channel classes of ``model`` to exact zeros during training; see the module docstring.

    Args:
        model: the network (a DistributedDataParallel wrapper is unwrapped); its modules are shared, not copied.
        example: one input batch, for tracing (the model's training flags are restored after).
        target_macs: the share of the MACs per sample a prune may leave at the end, in (0, 1].
        total_steps: how many optimizer steps the training will take (``step()`` calls that follow one).
        target_params: instead of ``target_macs``, the share of the parameters.
        budget: instead of either, a ``lit.Budget`` (``Budget.macs(0.5)``).
        include_producers: also zero what makes a class (filters, biases, BatchNorm), not only its readers.
        settle_threshold: at the end of the removals and after the last step, classes that ``lit prune
            --thresh`` this would still remove are zeroed too, so that such a prune changes nothing
            (None: not done).
        rules: the rule table the channel classes come from (give the prune the same); default ``lit.rules.RULES``.
        round_to: the rounding the prune will use: the budget is met by the plan with widths rounded up to it
            (what the rounding gives back is not trained away), so that a prune at that rounding writes at most
            the share asked for. It is recorded on the model with the budget (``lit.sparsity.record``), and
            ``lit prune`` on the checkpoint uses it unless given --round-to (planned at 1, a 50% training pruned
            at lit prune's default 8 left 54%: issue 40). The default stays 1 until the sparsity bench is rerun
            with 8: on a toy residual net, 8 let the schedule empty a branch and the settle the rest.
        optimizer: the optimizer training ``model``: its state is cleared when the removals end, so that the
            recovery starts from statistics of the network it trains. Adam's second-moment estimate
            (beta2 = 0.999) otherwise remembers the gradients of the wider network the removals went
            through and holds the recovery's steps down (measured, bench/sparsity_bench.py: pose SHG at
            30% of the MACs 85.6 -> 89.3 PCKh over three seeds, no sparsity 90.0; SGD rows unchanged).
    """

    def __init__(self, model: nn.Module, example: torch.Tensor, target_macs: float | None = None,
                 total_steps: int | None = None, *, target_params: float | None = None, strength: float | None = None,
                 include_producers: bool = False, settle_threshold: float | None = DEFAULT_THRESHOLD,
                 rules: RuleTable | None = None, optimizer: torch.optim.Optimizer | None = None,
                 budget: Budget | None = None, round_to: int = 1):
        if strength is not None:
            raise LitError("strength= is the fixed-strength expert mode, a class of its own: "
                           "lit.sparsity.ChannelPenalty(model, example, strength=S)")
        self.budget = _check_budget(budget_of(budget, target_macs, target_params), total_steps)
        self.settle_threshold = settle_threshold
        self.optimizer = optimizer
        self.measure, self.target = self.budget.measure, float(self.budget.share)
        self.schedule = Schedule(int(total_steps))
        super().__init__(model, example, include_producers, rules)
        count = len(self.roots)
        self.fading = torch.zeros(count, dtype=torch.long)  # steps left until a removed class reaches zero
        self.importance = torch.zeros(count, dtype=torch.float64)
        self._loss_squares, self._seen = torch.zeros(count, dtype=torch.float64), 0
        self.round_to = round_to
        # the loss estimate is a mean over steps: SAMPLES of them between two removals are as good as all of them,
        # and a pass over every gradient is a real share of a small model's step; after the last removal, none
        self._sample_every = max(1, self.schedule.every // SAMPLES)
        self.costs = ClassCosts(self.gm, self.graph, self.roots, self.measure, round_to)
        record(self.model, round_to, self.budget)  # for the prune that follows (lit.sparsity.record)
        floor = self.costs.share_left(set(self.roots))
        if floor > self.target:
            raise LitError(f"the budget, {self.budget}, cannot be reached: with every prunable "
                           f"channel class removed, {floor:.0%} of the {self.measure} are left (the rest is "
                           "frozen: inputs, outputs, ops LIT keeps whole; see lit.explain)")

    def step(self) -> None:
        """Call right after ``optimizer.step()``. A call after which the parameters did not change (a
        gradient-accumulation micro-step, a step GradScaler skipped) is not a step."""
        super().step()

    def _step(self) -> None:
        schedule, steps = self.schedule, self.steps
        if steps <= schedule.last and (steps % self._sample_every == 0 or schedule.removes_at(steps)):
            self._loss_squares += self.parts.gradient_dots().pow(2)  # the importance: a mean over sampled steps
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
        if steps == schedule.last and self.optimizer is not None:
            self.optimizer.state.clear()  # each parameter's state starts afresh at its next step

    def _removed_roots(self, chosen: torch.Tensor) -> set[int]:
        return {self.roots[k] for k in chosen.nonzero().flatten().tolist()}

    def _remove_to(self, share: float) -> None:
        """Start removing the cheapest classes until a prune would leave at most ``share`` of the cost."""
        committed = self.dead | (self.fading > 0)
        scores = dict(zip(self.roots, self.importance.tolist()))
        if self.costs.share_left(self._removed_roots(committed), scores) <= share:
            return
        order = self._cheapest_first((~committed).nonzero().flatten())

        def left(k: int) -> float:
            chosen = committed.clone()
            chosen[order[:k]] = True
            return self.costs.share_left(self._removed_roots(chosen), scores)

        low, high = 0, len(order)  # left(high) <= share: the floor was checked at the start
        while high - low > 1:
            middle = (low + high) // 2
            low, high = (low, middle) if left(middle) <= share else (middle, high)
        chosen = committed.clone()
        chosen[order[:high]] = True
        kept_by_rounding = self._removed_roots(chosen) - self.costs.removed_when_rounded(self._removed_roots(chosen),
                                                                                          scores)
        newly = [k for k in order[:high].tolist() if self.roots[k] not in kept_by_rounding]
        self.fading[newly] = self.schedule.every  # what the rounding gives back is not trained away

    def _cheapest_first(self, alive: torch.Tensor) -> torch.Tensor:
        """The classes ``alive`` (indices), the least loss per unit of cost saved first."""
        per_cost = self.importance[alive] / self.costs.saving[alive].clamp_min(1e-12)
        return alive[torch.argsort(per_cost, stable=True)]

    def settle(self, threshold: float = DEFAULT_THRESHOLD) -> int:
        newly = super().settle(threshold)
        self.fading[self.dead] = 0
        return newly

    @property
    def removals_done(self) -> bool:
        """Whether the schedule has removed all it will: from here on the removed classes only stay at zero."""
        return self.steps >= self.schedule.last

    def shrink(self, optimizer: torch.optim.Optimizer | None = None) -> nn.Module:
        """Once ``removals_done``: the slim network (the removed classes pruned, exactly: they are zero) to
        train on, ``optimizer`` moved onto it in place with its state sliced alike (``lit.sparsity.shrink``),
        in the model's training mode. Train and save the returned model from here on (wrap it in DDP
        again if you use it); this object's work is done, its ``step()`` does nothing after."""
        if not self.removals_done:
            raise LitError(f"shrink() once the removals end: after step {self.schedule.last} of "
                           f"{self.schedule.total_steps}, this is step {self.steps}")
        result = prune(self.model, self.example, threshold=1e-12, round_to=1, rules=self.rules)
        if result.max_output_change > SHRINK_TOLERANCE:
            raise LitError(f"shrinking would change the model's output by {result.max_output_change:.1e}: "
                           "were its weights changed outside the optimizer step?")
        slim = result.model.train(self.model.training)
        if optimizer is not None:
            move_optimizer(optimizer, self.model, slim, kept_indices(self.model, result.plan))
        self.finished = True
        return slim

    def summary(self) -> SparsitySummary:
        return self._summary(None, self.target)
