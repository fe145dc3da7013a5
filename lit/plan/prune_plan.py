"""The prune plan: which channels every sliced module keeps (docs/design.md, "The plan").

A plan is data: per group of tied producers its widths, per sliceable layer its kind and kept
input and output positions. ``lit prune --plan`` writes it as JSON; ``lit.apply_plan`` reshapes a
freshly built model with it so that a pruned state_dict loads.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from lit.errors import LitError
from lit.graph.channels import LayerUse
from lit.graph.kinds import kind_named


@dataclass
class Group:
    """Channel spaces tied together (a residual stream, one conv's filters...), pruned as one."""

    members: list[str]  # producer modules whose filters live in this group
    width_before: int
    width_after: int
    kept: dict[str, list[int]]  # member -> kept filter indices
    frozen: str | None = None  # why it could not be pruned


@dataclass
class PrunePlan:
    threshold: float
    round_to: int
    groups: list[Group]
    layers: dict[str, LayerUse] = field(repr=False, default_factory=dict)  # the modules to slice
    keep: dict[str, list[int]] = field(repr=False, default_factory=dict)  # per layer: kept input positions
    keep_out: dict[str, list[int]] = field(repr=False, default_factory=dict)  # per layer: kept output positions
    criterion: str = "a4"  # what the threshold was compared with (lit.plan.criteria)
    attributes: dict[str, dict[str, int]] = field(default_factory=dict)  # module -> int attributes to set (part widths)
    # reader -> removed input position -> the non-zero constant it held, added to the reader's bias (lit.graph.constants)
    folds: dict[str, dict[int, float]] = field(default_factory=dict)
    constants_kept: dict[str, str] = field(default_factory=dict)  # reader -> why it keeps a constant input channel
    # reader -> the kept input positions it reads as zeros: the one stub of a group with every channel unused (a
    # layer cannot be 0 wide), so the stub's whole branch computes a constant, which `lit export` drops
    silent: dict[str, list[int]] = field(default_factory=dict)

    @property
    def removes_anything(self) -> bool:
        return any(g.width_after < g.width_before for g in self.groups)

    def kept_shares(self, name: str) -> tuple[float, float]:
        """(kept input share, kept output share) of layer ``name``."""
        use = self.layers[name]
        return len(self.keep[name]) / max(1, len(use.inputs)), len(self.keep_out[name]) / max(1, len(use.outputs))

    def kept_cost_share(self, name: str | None) -> float:
        """The share of module ``name``'s MACs and parameters the plan keeps (1 for a module it does not slice)."""
        if name is None or name not in self.layers:
            return 1.0
        return self.layers[name].kind.kept_share(*self.kept_shares(name))

    def layers_json(self) -> dict:
        """Per sliced module: its kind ("role"), channel dim, full widths and kept positions (what apply_plan needs)."""
        return {name: {"role": use.kind.name, "dim": use.dim, "inputs": len(use.inputs), "outputs": len(use.outputs),
                       "keep_in": self.keep[name], "keep_out": self.keep_out[name]}
                for name, use in self.layers.items()}

    def to_json(self) -> dict:
        """threshold, round_to, groups and layers: what `lit prune --plan` writes (with the totals)."""
        return {"threshold": self.threshold, "round_to": self.round_to, "criterion": self.criterion,
                "groups": [{"members": g.members, "width_before": g.width_before, "width_after": g.width_after,
                            "kept": g.kept, "frozen": g.frozen} for g in self.groups],
                "layers": self.layers_json(), "attributes": self.attributes,
                "folds": {name: {str(p): v for p, v in fold.items()} for name, fold in self.folds.items()},
                "constants_kept": self.constants_kept, "silent": self.silent}

    @classmethod
    def from_json(cls, doc: dict) -> PrunePlan:
        """The plan as `lit prune --plan` writes it (or ``to_json``): enough to reshape a fresh model."""
        try:
            layers, keep, keep_out = {}, {}, {}
            for name, entry in doc["layers"].items():
                layers[name] = LayerUse(name, kind_named(entry["role"]), list(range(int(entry["inputs"]))),
                                        list(range(int(entry["outputs"]))), int(entry.get("dim", 1)))
                keep[name], keep_out[name] = [int(i) for i in entry["keep_in"]], [int(i) for i in entry["keep_out"]]
            groups = [Group(g["members"], g["width_before"], g["width_after"], g["kept"], g.get("frozen"))
                      for g in doc.get("groups", [])]
            attributes = {str(m): {str(a): int(v) for a, v in values.items()}
                          for m, values in (doc.get("attributes") or {}).items()}
            folds = {str(m): {int(p): float(v) for p, v in fold.items()} for m, fold in (doc.get("folds") or {}).items()}
            silent = {str(m): [int(p) for p in positions] for m, positions in (doc.get("silent") or {}).items()}
            return cls(float(doc.get("threshold", 0.0)), int(doc.get("round_to", 1)), groups, layers, keep, keep_out,
                       str(doc.get("criterion", "a4")), attributes, folds, dict(doc.get("constants_kept") or {}),
                       silent)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise LitError(f"not a LIT prune plan (missing or bad {exc}); write one with `lit prune --plan`") from exc
