"""What a model is called on: one tensor, a tuple of positional inputs, or a dict of keyword inputs.

LIT follows the convention users know from Torch-Pruning and ``torch.onnx.export``: a tensor is
``model(x)``, a tuple is ``model(*inputs)``, a dict is ``model(**inputs)``. Integer and boolean tensors
(token ids, attention masks) are inputs like any other. The self-check draws its second input with
``redrawn``: the same shapes and dtypes, floats from a normal distribution, integers within the range the
example itself spans (token ids stay below the embedding's size, a 0/1 mask stays 0/1).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from lit.errors import LitError


@dataclass(frozen=True)
class ModelInputs:
    """A model's inputs: ``args`` by position, then ``kwargs`` by parameter name."""

    args: tuple = ()
    kwargs: dict = field(default_factory=dict)

    def run(self, model: nn.Module):
        return model(*self.args, **self.kwargs)

    def values(self) -> list:
        """Every input in the order the traced graph takes them: positional first, then keyword."""
        return [*self.args, *self.kwargs.values()]

    def tensors(self) -> list[torch.Tensor]:
        return [v for v in self.values() if isinstance(v, torch.Tensor)]

    @property
    def first(self) -> torch.Tensor:
        """The first tensor input (the image of an image model): shapes in messages and ONNX exports."""
        found = self.tensors()
        if not found:
            raise LitError("the example has no tensor input")
        return found[0]

    @property
    def single(self) -> bool:
        """One positional tensor and nothing else: the common image-model case, the one an ONNX file has."""
        return len(self.args) == 1 and not self.kwargs and isinstance(self.args[0], torch.Tensor)

    def describe(self) -> str:
        """The inputs' shapes and non-float dtypes in a few words: "(1, 3, 64, 64)" or "ids (2, 7) int64"."""
        def one(value) -> str:
            if not isinstance(value, torch.Tensor):
                return repr(value)
            dtype = "" if value.dtype == torch.float32 else f" {str(value.dtype).removeprefix('torch.')}"
            return f"{tuple(value.shape)}{dtype}"

        parts = [one(v) for v in self.args] + [f"{k}={one(v)}" for k, v in self.kwargs.items()]
        return parts[0] if len(parts) == 1 and self.single else ", ".join(parts)

    def map(self, fn) -> ModelInputs:
        """The same inputs with ``fn`` applied to every tensor."""
        def each(value):
            return fn(value) if isinstance(value, torch.Tensor) else value

        return ModelInputs(tuple(each(v) for v in self.args), {k: each(v) for k, v in self.kwargs.items()})

    def detached(self) -> ModelInputs:
        return self.map(lambda t: t.detach().clone())

    def double(self) -> ModelInputs:
        return self.map(lambda t: t.double() if t.is_floating_point() else t)

    def redrawn(self, seed: int = 1) -> ModelInputs:
        """Random inputs of the same shapes and dtypes, within the example's own value ranges (see module doc)."""
        generator = torch.Generator().manual_seed(seed)

        def draw(value: torch.Tensor) -> torch.Tensor:
            if value.is_floating_point():
                return torch.randn(value.shape, generator=generator).to(value.dtype)
            if value.dtype == torch.bool:
                return torch.randint(0, 2, value.shape, generator=generator).bool()
            if value.is_complex() or value.numel() == 0:
                return value.clone()
            low, high = int(value.min()), int(value.max())
            return torch.randint(low, high + 1, value.shape, generator=generator, dtype=value.dtype)

        return self.map(draw)


def as_inputs(example) -> ModelInputs:
    """``example`` as the model is called on it: a tensor, a tuple or list (positional), a dict (keywords)."""
    if isinstance(example, ModelInputs):
        return example
    if isinstance(example, torch.Tensor):
        return ModelInputs((example,))
    if isinstance(example, (tuple, list)) and example:
        return ModelInputs(tuple(example))
    if isinstance(example, dict) and example and all(isinstance(k, str) for k in example):
        return ModelInputs((), dict(example))
    raise LitError(f"the example must be a tensor, a tuple of the model's positional inputs or a dict of its "
                   f"keyword inputs; got {type(example).__name__}")
