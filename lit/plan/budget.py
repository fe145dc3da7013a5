"""A budget: what share of the original a prune may leave, of which measure (issue 37).

Parsed once at the edge (the CLI's ``--target-macs`` / ``--target-params``, the API's ``budget=`` or its
``target_macs=`` / ``target_params=`` shorthands, the trainer callbacks) and passed whole: the planner asks it
how to count a plan, and everything that prints it asks it for its words.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from lit.errors import LitError

Measure = Literal["macs", "params", "latency"]
_WORDS = {"macs": "MACs", "params": "parameters", "latency": "latency"}


@dataclass(frozen=True)
class Budget:
    measure: Measure
    share: float = 1.0  # of the original's, in (0, 1] (MACs, parameters)
    ms: float | None = None  # a latency budget: milliseconds per run as deployed, measured on this machine
    threads: int = 2  # ... on this many ONNX Runtime threads
    regime: str = "hot"  # ... in this regime (lit.onnx.runtime.REGIMES: hot, nospin)

    def __post_init__(self):
        if self.measure not in _WORDS:
            raise LitError(f"a budget measures one of {', '.join(_WORDS)}, not {self.measure!r}")
        if self.measure == "latency":
            if isinstance(self.ms, bool) or not isinstance(self.ms, (int, float)) or not 0 < self.ms < float("inf"):
                raise LitError(f"a latency budget is a positive number of milliseconds, got {self.ms!r}")
            if self.regime not in ("hot", "nospin") or not isinstance(self.threads, int) or self.threads < 1:
                raise LitError(f"a latency budget runs hot or nospin on 1 or more threads, got {self.regime!r} "
                               f"on {self.threads!r}")
            return
        if isinstance(self.share, bool) or not isinstance(self.share, (int, float)) or not 0 < self.share <= 1:
            raise LitError(f"the budget must be a share of the original in (0, 1], got {self.share!r}")

    @classmethod
    def macs(cls, share: float) -> Budget:
        """At most ``share`` of the original's multiply-accumulates per sample."""
        return cls("macs", share)

    @classmethod
    def params(cls, share: float) -> Budget:
        """At most ``share`` of the original's parameters."""
        return cls("params", share)

    @classmethod
    def latency_ms(cls, ms: float, threads: int = 2, regime: str = "hot") -> Budget:
        """At most ``ms`` milliseconds per run of the deployed model (``lit export``'s file in ONNX Runtime, on
        this machine, ``threads`` threads, ``regime`` hot or nospin): planned by measuring
        (``lit.cost.latency_budget``)."""
        return cls("latency", ms=ms, threads=threads, regime=regime)

    @classmethod
    def from_shares(cls, target_macs: float | None = None, target_params: float | None = None,
                    names: tuple[str, str] = ("target_macs", "target_params")) -> Budget | None:
        """The budget the ``target_macs=`` / ``target_params=`` shorthands describe (None for neither); a bad
        value is named as the caller spells it (``names``: the API's keywords, or the CLI's flags)."""
        if target_macs is not None and target_params is not None:
            raise LitError(f"give one budget: {names[0]} or {names[1]}")
        for name, value, measure in zip(names, (target_macs, target_params), ("macs", "params")):
            if value is not None:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= 1:
                    raise LitError(f"{name} must be a share of the original in (0, 1], got {value!r}")
                return cls(measure, float(value))
        return None

    @property
    def words(self) -> str:
        """'MACs' or 'parameters'."""
        return _WORDS[self.measure]

    def __str__(self) -> str:
        if self.measure == "latency":
            return f"{self.ms:.2f} ms per run ({self.regime}, {self.threads} thread(s))"
        return f"{self.share:.0%} of the {self.words}"

    def to_json(self) -> dict:
        if self.measure == "latency":
            return {"measure": "latency", "ms": self.ms, "threads": self.threads, "regime": self.regime}
        return {"measure": self.measure, "share": self.share}


def budget_of(budget: Budget | None, target_macs: float | None, target_params: float | None) -> Budget | None:
    """One budget from an API call's ``budget=`` and its shorthands (bad input when more than one is given)."""
    shorthand = Budget.from_shares(target_macs, target_params)
    if budget is not None and shorthand is not None:
        raise LitError("give one budget: budget= or target_macs= / target_params=")
    return budget if budget is not None else shorthand
