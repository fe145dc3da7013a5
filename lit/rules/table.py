"""The rule table: which rule handles which op. Ops are module classes (exact type: a subclass may
compute anything in its forward()), functions (by identity, or by qualified name for library
functions torch.fx keeps as calls without LIT importing the library) and tensor methods."""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from torch import fx, nn

from lit.rules.base import Rule

if TYPE_CHECKING:
    from lit.graph.channel_graph import Builder


class RuleTable:
    """Op -> rule. ``register`` adds or replaces one entry; ``copy`` gives an independent table; ``freeze``
    makes a table read-only (the shared default, ``lit.rules.RULES``, is frozen: nothing a caller does changes
    what another caller's prune sees). ``user_ops`` names the ops the user's code added
    (``lit.register_rule``), for a failed self-check's message."""

    def __init__(self) -> None:
        self.modules: dict[type, Rule] = {}
        self.functions: dict[Callable, Rule] = {}
        self.named_functions: dict[str, Rule] = {}  # "package.module.function"
        self.methods: dict[str, Rule] = {}  # "relu" for x.relu()
        self.user_ops: tuple[str, ...] = ()
        self.frozen = False

    def register(self, op: type | Callable | str, rule: Rule) -> None:
        """``op``: an ``nn.Module`` subclass (its exact type is then traced as a leaf and handled by
        ``rule``), a function (``torch.clamp``, your own ``torch.fx.wrap``-ped function), a qualified
        function name (``"mypkg.ops.fused_act"``), or a tensor method name with a dot (``".relu"``)."""
        if self.frozen:
            raise TypeError("this rule table is shared and read-only: lit.register_rule(op, rule) returns a new table "
                            "with the rule (pass it as rules=), or register into table.copy()")
        if not callable(rule):
            raise TypeError(f"a rule is a function (builder, node) -> Channels | None, got {rule!r}")
        if isinstance(op, type):
            if not issubclass(op, nn.Module):
                raise TypeError(f"{op.__name__} is not an nn.Module subclass")
            self.modules[op] = rule
        elif isinstance(op, str) and op.startswith("."):
            self.methods[op[1:]] = rule
        elif isinstance(op, str):
            self.named_functions[op] = rule
        elif callable(op):
            self.functions[op] = rule
        else:
            raise TypeError(f"cannot register a rule for {op!r}: give a module class, a function or '.method'")

    def copy(self) -> RuleTable:
        """An independent, writable table with the same rules."""
        table = RuleTable()
        table.modules, table.functions = dict(self.modules), dict(self.functions)
        table.named_functions, table.methods = dict(self.named_functions), dict(self.methods)
        table.user_ops = self.user_ops
        return table

    def freeze(self) -> RuleTable:
        """This table, read-only from now on (its entries as read-only mappings); returned for chaining."""
        from types import MappingProxyType

        self.modules, self.functions = MappingProxyType(dict(self.modules)), MappingProxyType(dict(self.functions))
        self.named_functions, self.methods = MappingProxyType(dict(self.named_functions)), MappingProxyType(dict(self.methods))
        self.frozen = True
        return self

    def module_types(self) -> tuple[type, ...]:
        return tuple(self.modules)

    def lookup(self, b: Builder, node: fx.Node) -> tuple[Rule | None, str]:
        """The rule for ``node`` (None: not understood, keep) and a short name of what the node calls."""
        if node.op == "call_module":
            module = b.module(node.target)
            return self.modules.get(type(module)), f"{node.target}: {type(module).__name__}"
        if node.op == "call_method":
            return self.methods.get(node.target), f"{node.name}: .{node.target}()"
        name = getattr(node.target, "__name__", str(node.target))
        qualified = f"{getattr(node.target, '__module__', '')}.{getattr(node.target, '__qualname__', name)}"
        found = self.functions.get(node.target) if _hashable(node.target) else None
        return found or self.named_functions.get(qualified), f"{node.name}: {name}"


def _hashable(target) -> bool:
    try:
        hash(target)
    except TypeError:
        return False
    return True
