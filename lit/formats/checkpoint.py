"""The LIT checkpoint: a plain dict that `torch.load(weights_only=True)` can read.

    {"format": "lit-checkpoint", "version": 1, "architecture": <name in lit.models.REGISTRY>,
     "config": {...}, "input_shape": [N, C, H, W], "state_dict": {...}, "meta": {...}}
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from lit.formats.atomic import atomic_write

FORMAT_TAG = "lit-checkpoint"
VERSION = 1


def is_checkpoint(obj: object) -> bool:
    return isinstance(obj, dict) and obj.get("format") == FORMAT_TAG


def make_checkpoint(model: nn.Module, architecture: str, config: dict, input_shape, meta: dict | None = None) -> dict:
    return {
        "format": FORMAT_TAG,
        "version": VERSION,
        "architecture": architecture,
        "config": config,
        "input_shape": [int(d) for d in input_shape],
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": dict(meta or {}),
    }


def save(obj: object, path: Path) -> None:
    """torch.save through a temporary file, so a failure never leaves a half-written `path`."""
    atomic_write(Path(path), lambda tmp: torch.save(obj, tmp))


def like_source(source_kind: str, model: nn.Module, input_shape, meta: dict | None = None) -> object:
    """What to torch.save so a rebuilt model is the same kind of file its source was:
    a LIT checkpoint for a checkpoint, a state_dict for a state_dict, the module itself for a full pickle."""
    if source_kind == "checkpoint":
        return model_checkpoint(model, input_shape, meta)
    if source_kind in ("state_dict", "safetensors"):
        return {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return model


def save_like(source_kind: str, model: nn.Module, path: Path, input_shape, meta: dict | None = None) -> None:
    obj = like_source(source_kind, model, input_shape, meta)
    if source_kind == "safetensors":
        from safetensors.torch import save_file

        atomic_write(Path(path), lambda tmp: save_file({k: v.contiguous().clone() for k, v in obj.items()}, str(tmp)))
        return
    save(obj, path)


def give_folded_biases(module: nn.Module, state: dict) -> None:
    """A prune that folds a constant channel into a layer without a bias gives that layer one
    (lit.graph.constants); LIT's architectures build such layers without one, so each ``<layer>.bias`` the
    state holds for a layer whose bias is None gets a place to load into."""
    for key, value in state.items():
        name, _, attribute = str(key).rpartition(".")
        try:
            layer = module.get_submodule(name)
        except AttributeError:
            continue
        weight = getattr(layer, "weight", None)
        if attribute == "bias" and getattr(layer, "bias", 0) is None and isinstance(weight, torch.Tensor) and \
                isinstance(value, torch.Tensor) and value.shape == weight.shape[:1]:
            layer.bias = nn.Parameter(torch.empty_like(value, device=layer.weight.device))


def model_checkpoint(model: nn.Module, input_shape, meta: dict | None = None) -> dict:
    """The checkpoint of one of LIT's registered architectures; its ``current_config()`` must rebuild it exactly."""
    from lit import models

    architecture, config = type(model).__name__, model.current_config()
    with torch.device("meta"):
        rebuilt = models.build(architecture, config)
    give_folded_biases(rebuilt, model.state_dict())
    rebuilt.load_state_dict(model.state_dict(), strict=True, assign=True)  # raises if config and weights disagree
    return make_checkpoint(model, architecture, config, input_shape, meta)


def save_model_checkpoint(model: nn.Module, path: Path, input_shape, meta: dict | None = None) -> None:
    """Write ``model`` (LIT's own architecture) as a LIT checkpoint that loads without unpickling code."""
    save(model_checkpoint(model, input_shape, meta), path)
