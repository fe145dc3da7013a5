"""What both sparsity training methods share (``lit.sparsity.training``: the schedule;
``lit.sparsity.proximal``: the expert penalty): the model traced once, its prunable channel classes
and their tensor entries, which classes are at zero, step counting, EMA copies, and the summary."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lit.graph.channel_graph import build_channel_graph, trace_for_channels
from lit.inputs import as_inputs
from lit.modes import evaluating
from lit.plan.backtrace import Usage, backtrace
from lit.plan.macs import count_macs, plan_macs
from lit.plan.planner import Planner
from lit.rules import RuleTable
from lit.significance import DEFAULT_THRESHOLD
from lit.sparsity.classes import ClassParts
from lit.sparsity.record import copy_record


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


class ChannelTraining:
    """The channel classes of ``model`` and their entries (``model``: the network, a DistributedDataParallel
    wrapper unwrapped; its modules are shared, not copied; ``example``: one input batch, for tracing;
    ``rules``: the rule table the channel classes come from, the one the prune will use; default
    ``lit.rules.RULES``). Subclasses say what a step does (``_step``)."""

    def __init__(self, model: nn.Module, example, include_producers: bool = False,
                 rules: RuleTable | None = None):
        self.model = model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model
        self.example, self.rules = as_inputs(example).detached(), rules
        with evaluating(self.model):
            self.gm = trace_for_channels(self.model, example, rules)  # shares the model's modules: sees every update
        self.graph = build_channel_graph(self.gm, rules)
        self.roots = self.graph.prunable_classes()
        self.position = {root: k for k, root in enumerate(self.roots)}  # class root -> its index here
        self.include_producers = include_producers
        self.parts = ClassParts(self.gm, self.graph, self.position, include_producers)
        self._copies: dict[int, ClassParts] = {}  # other copies of the model (an EMA), by id
        self.dead = torch.zeros(len(self.roots), dtype=torch.bool)  # at zero, and kept there
        self.steps = 0
        self.finished = False  # the model was shrunk: this object's work is done
        self._fingerprint = self._parameters_now()

    def _parameters_now(self) -> list[torch.Tensor]:
        """A few entries of every trainable parameter, one tensor per device: what an optimizer step changes."""
        by_device: dict[torch.device, list[torch.Tensor]] = {}
        for p in self.model.parameters():
            if p.requires_grad:
                by_device.setdefault(p.device, []).append(p.detach().reshape(-1)[:8])
        return [torch.cat(entries).double() for entries in by_device.values()]  # a copy, exact in float64

    def _optimizer_stepped(self) -> bool:
        now = self._parameters_now()
        return len(now) != len(self._fingerprint) or any(
            a.shape != b.shape or not torch.equal(a, b) for a, b in zip(now, self._fingerprint))

    def step(self, *args) -> None:
        """Call right after ``optimizer.step()``. A call after which the parameters did not change (a
        gradient-accumulation micro-step, a step GradScaler skipped) is not a step."""
        if not self.roots or self.finished or not self._optimizer_stepped():
            return
        self.after_optimizer_step(*args)
        self._fingerprint = self._parameters_now()

    def after_optimizer_step(self, *args) -> None:
        """``step`` for a caller that knows an optimizer step was just taken (an optimizer's step post-hook, as the
        trainer callbacks register): no check that the parameters changed."""
        if self.roots and not self.finished:
            self.steps += 1
            self._step(*args)

    def _step(self, *args) -> None:
        raise NotImplementedError

    def settle(self, threshold: float = DEFAULT_THRESHOLD) -> int:
        """Set to zero (and keep there) every class that ``lit prune --thresh threshold`` would remove, so
        that prune changes nothing. Returns how many classes it zeroed."""
        removed, _ = backtrace(Usage(self.gm, self.graph), self.graph, threshold)  # today's weights
        position = self.position
        newly = [position[root] for root in removed if root in position and not self.dead[position[root]]]
        if newly:
            self.dead[torch.tensor(newly, dtype=torch.long)] = True
            self.parts.scale((~self.dead).double())
        return len(newly)

    def zero_copy(self, other: nn.Module) -> None:
        """Set to zero, in another copy of the model (an EMA of its weights, which trainers save), every class
        this one holds at zero: the copy then prunes as exactly as the model. Call it after the copy's update."""
        copy_record(self.model, other)
        parts = self._copies.get(id(other))
        if parts is None:
            parts = self._copies[id(other)] = ClassParts(self.gm, self.graph, self.position, self.include_producers,
                                                         model=other)
        if bool(self.dead.any()):
            parts.scale((~self.dead).double())

    def group_norms(self) -> torch.Tensor:
        """Per class, the L2 norm of all its entries (0 exactly when the class is at zero)."""
        return self.parts.norms()

    def _summary(self, strength: float | None, target: float | None) -> SparsitySummary:
        # the traced copy shares the model's weights; the channel graph depends on the structure only
        the_plan = Planner(self.gm, graph=self.graph).plan(threshold=1e-12, round_to=1)
        zero = int((self.group_norms() == 0).sum())
        return SparsitySummary(len(self.roots), zero, count_macs(self.gm), plan_macs(self.gm, the_plan),
                               strength, self.steps, target)
