"""An opened model file (``LoadedModel``) and what every command asks of one: an architecture to act on,
finite weights. Which format a file is, and how each is read and written, is ``lit.formats.registry``."""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from lit.errors import LitError
from lit.formats import checkpoint
from lit.formats.weighted_layers import (
    Layer,
    layers_of_module,
    layers_of_onnx,
    layers_of_scripted,
    layers_of_state_dict,
)
from lit.significance import all_finite

ModelKind = Literal["checkpoint", "pickle", "state_dict", "safetensors", "torchscript", "exported_program", "onnx"]

TRAINING_RECORD = "lit_sparsity"  # what a sparsity training records on the model for the prune (lit.sparsity.record)


@dataclass(frozen=True)
class LoadedModel:
    """A model file, opened; what it holds depends on ``kind``:

    - ``checkpoint`` (LIT's own): ``module`` built from ``architecture`` and ``config``, ``input_shape``, ``meta``;
    - ``pickle`` (a trusted nn.Module, alone or the first module of a dict): ``module``; ``container`` and
      ``module_key`` when it came from a dict; ``dtype`` when it is stored in float16/bfloat16;
    - ``torchscript``: ``module`` (a ScriptModule: analysed, never rebuilt);
    - ``state_dict`` / ``safetensors``: ``state`` (and ``module`` once the user's code gives the architecture:
      ``lit.with_architecture``);
    - ``onnx``: ``onnx_model``, the ModelProto.

    Frozen: a changed view of a file is a new LoadedModel (``dataclasses.replace``)."""

    path: Path
    kind: ModelKind
    module: nn.Module | None = None
    state: dict | None = None
    onnx_model: object = None
    architecture: str | None = None
    config: dict | None = None
    input_shape: tuple[int, ...] | None = None
    meta: dict = field(default_factory=dict)
    was_training: bool = False  # a pickled module saved in train mode (we always switch to eval)
    dtype: torch.dtype | None = None  # a pickled module stored in float16/bfloat16: opened in float32, saved back in it
    container: dict | None = None  # the pickled dict the module came from ({"model": ..., "ema": ..., ...})
    module_key: str | None = None  # the container's key of ``module``
    _layers: list[Layer] = field(default_factory=list, init=False, repr=False, compare=False)  # filled by layers()

    @property
    def prunable(self) -> bool:
        """Whether there is an architecture to rebuild (prune, merge, export): from the file, or for a
        state_dict from the user's own code (``--arch``, ``with_architecture``)."""
        return self.module is not None and not isinstance(self.module, torch.jit.ScriptModule)

    def layers(self) -> list[Layer]:
        """The weighted layers, read once (for ONNX this converts every initializer)."""
        if not self._layers:
            self._layers.extend(self._read_layers())
        return self._layers

    def _read_layers(self) -> list[Layer]:
        if self.onnx_model is not None:
            return layers_of_onnx(self.onnx_model)
        if isinstance(self.module, torch.jit.ScriptModule):
            return layers_of_scripted(self.module)
        if self.module is not None:
            return layers_of_module(self.module)
        return layers_of_state_dict(self.state or {})

    def companions(self) -> dict[str, nn.Module]:
        """The container's other modules with ``module``'s architecture (an EMA copy), by key: copies in
        float32 and eval mode, as ``module`` is opened."""
        return {key: copy.deepcopy(self.container[key]).float().eval() for key in self._companion_keys()}

    def _companion_keys(self) -> list[str]:
        if self.container is None:
            return []
        shapes = {k: v.shape for k, v in self.module.state_dict().items()}
        return [key for key, value in self.container.items()
                if key != self.module_key and type(value) is type(self.module)
                and {k: v.shape for k, v in value.state_dict().items()} == shapes]

    def saved_like(self, model: nn.Module, input_shape, meta: dict | None = None,
                   companions: dict[str, nn.Module] | None = None) -> object:
        """What to torch.save so that ``model`` (made from this file's module) is the same kind of file:
        in the file's dtype, inside its container (``companions`` replacing the container's other copies of
        the model, which are dropped, None, when not given; an optimizer state dropped: its shapes are the
        old model's)."""
        def stored(m: nn.Module) -> nn.Module:
            return copy.deepcopy(m).to(self.dtype) if self.dtype is not None else m

        obj = checkpoint.like_source(self.kind, stored(model), input_shape, meta)
        if self.container is None:
            return obj
        stale = set(self._companion_keys())
        out = {key: None if is_optimizer_state(value) or key in stale else value
               for key, value in self.container.items()}
        out[self.module_key] = obj
        out.update({key: stored(m) for key, m in (companions or {}).items()})
        return out


def is_optimizer_state(value: object) -> bool:
    return isinstance(value, dict) and "state" in value and "param_groups" in value


def require_module(model: LoadedModel, command: str) -> nn.Module:
    if not model.prunable:
        raise LitError(f"{model.path}: a {model.kind} file has no architecture to {command}; pass "
                       "--arch MODULE:CALLABLE (your code builds the model, the file fills it), or use a LIT "
                       "checkpoint or a full pickled nn.Module (with --trust-pickle)")
    return model.module


def refuse_non_float_weights(module: nn.Module, source: Path) -> None:
    """A layer's weights are floating point; an integer or bool parameter is a damaged or foreign file."""
    for name, tensor in module.named_parameters():
        if not tensor.is_floating_point():
            raise LitError(f"{source}: {name} is stored as {str(tensor.dtype).removeprefix('torch.')}; weights must "
                           "be floating point")


def refuse_nonfinite(module: nn.Module, source: Path) -> None:
    """Pruning, merging or exporting NaN/Inf weights would only spread them; say where they are."""
    for name, tensor in [*module.named_parameters(), *module.named_buffers()]:
        if not all_finite(tensor):
            count = int((~torch.isfinite(tensor)).sum())
            raise LitError(f"{source}: {name} holds {count} NaN/Inf values; pass --allow-nonfinite to go on anyway")
