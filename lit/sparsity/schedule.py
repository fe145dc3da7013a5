"""When channel classes go, as shares of the training's length (docs/design.md, "Sparsity training").

    share of the cost left
    1.0 |-------.
        |        `.
        |          `-._
        |              `--.____________   target
        +-------+---------------+---------+
        0     START            STOP       total_steps
         learn    remove (cubic)  recover

Before START nothing goes: the importance of a channel means little in an untrained network.
From START to STOP the share a prune would leave follows the cubic of Zhu & Gupta (2017), which
removes most while the network and the learning rate can still adapt, and little near the end;
from STOP on the classes removed stay at zero and the network recovers around them (under a
decaying learning rate this is where most of the accuracy returns). All three are shares of
``total_steps``, so nothing depends on the model, the data, the optimizer or its learning rate.
"""
from __future__ import annotations

from dataclasses import dataclass

START, STOP = 0.1, 0.6
UPDATES = 50  # removals between START and STOP: each takes out ~2% of what the whole schedule removes


@dataclass(frozen=True)
class Schedule:
    total_steps: int

    @property
    def first(self) -> int:
        return max(1, round(START * self.total_steps))

    @property
    def last(self) -> int:
        return max(self.first + 1, round(STOP * self.total_steps))

    @property
    def every(self) -> int:
        """Steps between two removals (and how long a removed class fades out)."""
        return max(1, (self.last - self.first) // UPDATES)

    def share_at(self, step: int, target: float) -> float:
        """The share of the cost a prune may leave after optimizer step ``step`` (1-based)."""
        if step < self.first:
            return 1.0
        progress = min(1.0, (step - self.first) / (self.last - self.first))
        return target + (1.0 - target) * (1.0 - progress) ** 3

    def removes_at(self, step: int) -> bool:
        return self.first <= step <= self.last and ((step - self.first) % self.every == 0 or step == self.last)
