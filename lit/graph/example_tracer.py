"""The torch.fx tracer LIT traces with: models written the way people write them, traced as the example
input runs them.

Plain ``torch.fx`` refuses three everyday patterns; this tracer answers them from the example input:

- ``forward(self, x, *args, **kwargs)`` and defaulted parameters: the parameters the example gives
  (``lit.inputs``: by position, then by keyword) and those without a default become graph inputs;
  the others take their defaults, ``*args`` and ``**kwargs`` stay empty (that is how the model is
  called on the example).
- ``list(x.chunk(2, 1))``, ``for part in x.split(...)``, ``len(...)``: the number of items is the one
  the example gives (a split's count depends on shapes only). ``y[:, 0::3] = ...`` is recorded as an
  ``operator.setitem`` node (no rule handles it: its channels are kept).
- ``if self.shape != x.shape:`` (a cache guarded by the input shape): a condition computed only from
  shapes, dims and dtypes is answered for the example's shape. A condition on tensor *values* is still
  refused (the module is kept whole): the example must not decide what the model computes.

What the trace records is then what the model does on inputs of the example's shape; the pruner's
self-check runs the model's own forward() on two inputs of that shape. Every module attribute a forward
sets while being traced (an anchor cache) is put back afterwards: tracing leaves the model as it was.

The tracer also notes which int attributes each traced forward() reads (``attribute_reads``): a size written
as ``self.split_size`` reaches the graph as a plain number, and where two attributes hold that number (GPT-2's
``split_size`` and ``embed_dim``) the one the forward read is the one it was written with.
"""
from __future__ import annotations

import functools
import inspect
import operator
import threading

import torch
from torch import fx, nn

from lit.errors import LitError
from lit.inputs import as_inputs

_SHAPE_ATTRIBUTES = frozenset({"shape", "ndim", "dtype", "device", "is_cuda", "layout"})
_SHAPE_METHODS = frozenset({"size", "dim", "numel", "ndimension", "nelement", "get_device"})


class ReadInt(int):
    """An int attribute's value as a traced forward() read it (``self.num_heads``): an int in every way, that also
    says which attribute it came from, so a size written with it in the graph is known to be that attribute
    (``reshape(B, N, 3, self.num_heads, self.head_dim)`` with 3 heads: which 3 is num_heads)."""

    attribute: str

    def __new__(cls, value: int, attribute: str):
        made = super().__new__(cls, value)
        made.attribute = attribute
        return made

    def __repr__(self) -> str:  # the generated code writes the number
        return int.__repr__(self)

    def __reduce__(self):  # a copied graph holds the number
        return int, (int(self),)


class ExampleTracer(fx.Tracer):
    """torch.fx's tracer with some submodules kept whole (leaves), control flow on shapes and item counts
    answered from ``example``, and a note of the innermost module whose forward() failed to trace."""

    def __init__(self, example, leaves: set[str], leaf_types: tuple[type, ...] = ()):
        super().__init__()
        self.example, self.leaves, self.leaf_types = as_inputs(example), leaves, leaf_types
        self.inputs: dict[str, object] = {}  # graph input (placeholder target) -> its example value, in graph order
        self.culprit: str | None = None
        self._values: dict[fx.Node, object] = {}
        self._running = False
        self._thread = threading.get_ident()
        self.attribute_reads: dict[int, set[str]] = {}  # id(module) -> the int attributes its forward() read
        self._watched: list[type] = []  # classes whose attribute reads are noted (until the trace ends)

    def trace(self, root, concrete_args=None):
        self._watch_reads(type(root))
        try:
            return super().trace(root, concrete_args)
        finally:  # every class watched for attribute reads is as it was
            while self._watched:
                del self._watched.pop().__getattribute__

    def _watch_reads(self, cls: type) -> None:
        """Note every public int attribute read on instances of ``cls`` until the trace ends (a ``__getattribute__``
        of its own, removed in ``trace``). A class with its own attribute lookup is left alone."""
        if cls in self._watched or "__getattribute__" in cls.__dict__:
            return
        looked_up, reads = cls.__getattribute__, self.attribute_reads

        def __getattribute__(instance, name):
            value = looked_up(instance, name)
            if type(value) is int and not name.startswith("_"):
                reads.setdefault(id(instance), set()).add(name)
                return ReadInt(value, name)
            return value
        try:
            cls.__getattribute__ = __getattribute__
        except TypeError:  # a class that takes no attributes (an extension type): its reads are not noted
            return
        self._watched.append(cls)

    def _passing_through(self) -> bool:
        """Whether a module call or attribute read is not the trace's: while it computes a value on the example,
        or from another thread (fx patches ``nn.Module.__call__`` and ``__getattr__`` for the whole process, so
        a forward another thread runs meanwhile, a viewer page's, would otherwise land in this graph)."""
        return self._running or threading.get_ident() != self._thread

    def getattr(self, attr, attr_val, parameter_proxy_cache):
        return attr_val if self._passing_through() else super().getattr(attr, attr_val, parameter_proxy_cache)

    def is_leaf_module(self, m: nn.Module, qualname: str) -> bool:
        # an nn.MultiheadAttention LIT wrote with fewer heads stays one call, as torch's own class does
        return (qualname in self.leaves or type(m) in self.leaf_types or isinstance(m, nn.MultiheadAttention)
                or super().is_leaf_module(m, qualname))

    def call_module(self, m, forward, args, kwargs):
        if self._passing_through():  # run the module, record nothing
            return forward(*args, **kwargs)
        qualname = self.path_of_module(m)
        if not self.is_leaf_module(m, qualname):
            self._watch_reads(type(m))
        try:
            return super().call_module(m, forward, args, kwargs)
        except Exception:  # anything a forward() raises under tracing: this module is the one to keep whole
            if self.culprit is None and not self.is_leaf_module(m, qualname):
                self.culprit = qualname
            raise

    def create_args_for_root(self, root_fn, is_module, concrete_args=None):
        """One graph input per parameter the example gives or without a default; other defaults as written;
        no ``*args``/``**kwargs``. A keyword the forward does not take is refused."""
        if concrete_args is not None:
            return super().create_args_for_root(root_fn, is_module, concrete_args)
        parameters = list(inspect.signature(inspect.unwrap(root_fn)).parameters.values())
        parameters = parameters[1:] if is_module else parameters
        positional = list(self.example.args)
        args: list = [self.root] if is_module else []
        taken = set()
        for parameter in parameters:
            if parameter.kind not in (parameter.POSITIONAL_ONLY, parameter.POSITIONAL_OR_KEYWORD):
                break
            taken.add(parameter.name)
            given = bool(positional) or parameter.name in self.example.kwargs
            if given or parameter.default is parameter.empty:
                value = positional.pop(0) if positional else self.example.kwargs.get(parameter.name)
                self.inputs[parameter.name] = value
                args.append(self.create_proxy("placeholder", parameter.name, (), {}))
            else:
                args.append(parameter.default)
        while len(args) > (1 if is_module else 0) and not isinstance(args[-1], fx.Proxy):
            args.pop()  # trailing defaults are left to the signature: a decorator may pass them itself (HF)
        unknown = [k for k in self.example.kwargs if k not in taken]
        if positional or unknown:
            what = f"{len(positional)} more positional inputs" if positional else f"keyword input {unknown[0]!r}"
            raise LitError(f"the example gives {what} than forward() of {type(self.root).__name__} takes "
                           f"by name ({', '.join(taken) or 'none'})")
        return root_fn, args

    def proxy(self, node: fx.Node) -> fx.Proxy:
        return _ExampleProxy(node, self)

    def to_bool(self, obj: fx.Proxy) -> bool:
        if not self._from_shapes_only(obj.node):
            return super().to_bool(obj)
        return bool(self._value(obj.node))

    def iter(self, obj: fx.Proxy):
        return iter([obj[i] for i in range(self.count(obj))])

    def count(self, obj: fx.Proxy) -> int:
        """How many items a traced value has on the example: a tuple's length, a tensor's first dim."""
        value = self._value(obj.node)
        if isinstance(value, torch.Tensor) and value.dim() == 0:
            raise TypeError("len() of a 0-d tensor")
        return len(value)

    def _from_shapes_only(self, node: fx.Node) -> bool:
        """Whether a value depends on tensors only through their shapes, dims and dtypes."""
        if node.op == "call_function" and node.target is getattr and len(node.args) > 1:
            return node.args[1] in _SHAPE_ATTRIBUTES
        if node.op == "call_method" and node.target in _SHAPE_METHODS:
            return True
        if node.op not in ("call_function", "call_method"):
            return False
        found: list[fx.Node] = []
        fx.node.map_arg((node.args, node.kwargs), found.append)
        return all(self._from_shapes_only(n) for n in found)

    def _value(self, node: fx.Node):
        """The node's value when the graph built so far runs on the example: every node up to it is
        evaluated once, in order (a copy of the example and of each parameter, so that an in-place op
        changes neither; only shapes and counts are read from these values)."""
        for current in self.graph.nodes:
            if current not in self._values:
                self._values[current] = self._evaluate(current)
            if current is node:
                break
        return self._values[node]

    def _evaluate(self, node: fx.Node):
        args, kwargs = fx.node.map_arg((node.args, node.kwargs), self._values.__getitem__)
        self._running = True
        try:
            return self._run(node, args, kwargs)
        finally:
            self._running = False

    def _run(self, node: fx.Node, args, kwargs):
        with torch.no_grad():
            if node.op == "placeholder":
                value = self.inputs[node.target]
                return value.clone() if isinstance(value, torch.Tensor) else value
            if node.op == "get_attr":
                value = functools.reduce(getattr, node.target.split("."), self.root)
                return value.clone() if isinstance(value, torch.Tensor) else value
            if node.op == "call_module":
                return self.root.get_submodule(node.target)(*args, **kwargs)
            if node.op == "call_method":
                return getattr(args[0], node.target)(*args[1:], **kwargs)
            return node.target(*args, **kwargs)


class _ExampleProxy(fx.Proxy):
    """A proxy that ``len()`` answers from the example, and that records ``x[index] = value``."""

    def __len__(self) -> int:
        return self.tracer.count(self)

    def __setitem__(self, index, value) -> None:
        self.tracer.create_proxy("call_function", operator.setitem, (self, index, value), {})
