"""How a prune is shown: the terminal summary and the JSON document, the same for a torch model and an
ONNX file, for the CLI, the viewer and the examples (``lit.prune`` computes, this module only formats)."""
from __future__ import annotations

from lit import units
from lit.apply.pruning import PruneResult
from lit.formats.provenance import produced_by


def members_text(members: list[str], limit: int = 3) -> str:
    more = f" +{len(members) - limit} more" if len(members) > limit else ""
    return ", ".join(members[:limit]) + more


def summary_lines(result: PruneResult, width: int | None = None) -> list[str]:
    """The terminal summary: one row per group (fitting the terminal), then totals and the proof."""
    width = units.terminal_width() if width is None else width
    rows = [(members_text(g.members), f"{g.width_before} -> {g.width_after}",
             units.shorten("kept: " + g.frozen, max(20, width // 2)) if g.frozen else "") for g in result.plan.groups]
    lines = units.table(("group (producer layers)", "width", "note"), rows, width, left=1).splitlines()
    lines = [line.rstrip() for line in lines]
    lines.append(f"parameters {units.change(result.params_before, result.params_after)}")
    lines.append(f"MACs per sample {units.change(result.macs_before, result.macs_after)}")
    lines.extend(constant_lines(result.plan))
    lines.append(f"output change on the example input: {result.max_output_change:.2e} of its largest value")
    lines.append(f"self-check in {result.proved_in} (pruned vs masked original, 2 runs): "
                 f"{result.self_check_error:.1e} - exact")
    return lines


def constant_lines(plan) -> list[str]:
    """What the plan did with channels constant for every input that are not zero: folded into their readers'
    biases, or kept, and why (lit.graph.constants)."""
    lines = []
    if plan.folds:
        channels = sum(len(f) for f in plan.folds.values())
        lines.append(f"constant channels folded into their readers' biases: {channels} input channel(s) of "
                     f"{members_text(list(plan.folds))}")
    if plan.constants_kept:
        first = next(iter(plan.constants_kept.values()))
        lines.append(f"constant channels kept: {len(plan.constants_kept)} reader(s) cannot fold them (e.g. {first})")
    return lines


def kept_lines(plan, threshold: float, limit: int = 5) -> list[str]:
    """Why nothing was removed, group by group: the reasons groups were kept whole (with how many and one
    member each), and how many groups simply have every channel in use at ``threshold``."""
    frozen: dict[str, list[str]] = {}
    used = 0
    for group in plan.groups:
        if group.frozen:
            frozen.setdefault(group.frozen, []).append(members_text(group.members, 1))
        else:
            used += 1
    lines = [f"nothing removed: {used} of {len(plan.groups)} channel groups have every channel in use at threshold "
             f"{threshold:g} (or rounded back to a multiple of {plan.round_to})"]
    for reason, members in sorted(frozen.items(), key=lambda item: -len(item[1]))[:limit]:
        lines.append(f"  kept whole ({len(members)} group{'s' if len(members) > 1 else ''}, e.g. {members[0]}): {reason}")
    if len(frozen) > limit:
        lines.append(f"  ... and {len(frozen) - limit} other reasons (--json lists every group's)")
    return lines


def to_json(result: PruneResult, model_name: str) -> dict:
    """What ``lit prune --json`` and ``--plan`` write: totals, the proof and the plan."""
    plan = result.plan.to_json()
    doc = {
        "model": model_name, "threshold": plan.pop("threshold"), "round_to": plan.pop("round_to"),
        "params_before": result.params_before, "params_after": result.params_after,
        "macs_before": result.macs_before, "macs_after": result.macs_after,
        "max_output_change": result.max_output_change,
        "self_check_error": result.self_check_error, "proved_in": result.proved_in,
        **plan,
        "produced_by": produced_by({"threshold": result.plan.threshold, "round_to": result.plan.round_to,
                                    "criterion": result.plan.criterion}),
    }
    current_config = getattr(result.model, "current_config", None)  # LIT's own architectures rebuild from it
    if callable(current_config):
        doc["architecture"] = current_config()
    return doc
