"""A library call leaves the caller's model as it was: its mode and its attributes included."""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from torch import nn


@contextmanager
def evaluating(model: nn.Module) -> Iterator[nn.Module]:
    """``model`` in eval mode for the block; afterwards every submodule has its own training flag back
    (a model may mix modes, e.g. a frozen backbone kept in eval), and whatever its forward() cached."""
    with attributes_restored(model):
        model.eval()
        yield model


@contextmanager
def attributes_restored(model: nn.Module):
    """Put back every plain attribute, parameter and buffer slot a traced forward() set on ``model``'s
    modules (the tracer runs forward() with proxies: an ``self.anchors = ...`` would keep one). A lazy
    module that its first call initialized (it becomes its concrete class) keeps that state: the
    initialization happened in place and cannot be taken back consistently."""
    saved = [(m, type(m), dict(m.__dict__), dict(m._parameters), dict(m._buffers)) for m in model.modules()]
    try:
        yield
    finally:
        for module, cls, attributes, parameters, buffers in saved:
            if type(module) is not cls:
                continue
            for name in set(module.__dict__) - set(attributes):
                del module.__dict__[name]
            module.__dict__.update(attributes)
            module._parameters.clear()
            module._parameters.update(parameters)
            module._buffers.clear()
            module._buffers.update(buffers)
