"""``python -m lit.rules > docs/supported_ops.md``: the default rule table as a markdown table."""
from __future__ import annotations

import operator

import torch
import torch.nn.functional as F

from lit.rules import RULES, RuleTable


def _function_name(fn) -> str:
    name = getattr(fn, "__name__", str(fn))
    for prefix, namespace in (("F", F), ("operator", operator), ("torch", torch)):
        if getattr(namespace, name, None) is fn:
            return f"{prefix}.{name}"
    return name


def supported_ops_markdown(table: RuleTable = RULES) -> str:
    """One row per rule: its name, the first paragraph of its docstring, the ops it handles."""
    ops: dict[object, list[str]] = {}
    for cls, rule in table.modules.items():
        ops.setdefault(rule, []).append(f"nn.{cls.__name__}")
    for fn, rule in table.functions.items():
        ops.setdefault(rule, []).append(_function_name(fn))
    for name, rule in table.named_functions.items():
        ops.setdefault(rule, []).append(name.rsplit(".", 1)[-1])
    for name, rule in table.methods.items():
        ops.setdefault(rule, []).append(f".{name}()")
    lines = ["| rule | what it does to channels | ops |", "|---|---|---|"]
    for rule, names in ops.items():
        doc = " ".join((rule.__doc__ or "").strip().split("\n\n")[0].split())
        lines.append(f"| {rule.__name__} | {doc} | {', '.join(f'`{o}`' for o in names)} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print("# Ops the channel graph understands\n\nGenerated from the rule table in `lit/rules/` by "
          "`python -m lit.rules > docs/supported_ops.md`; anything else keeps its channels.\n")
    print(supported_ops_markdown())
