"""Reading PyTorch files (docs/design.md, "Model files and trust"): safetensors, TorchScript archives, and
torch.save files (a LIT checkpoint, a state_dict, a training script's or Ultralytics' dict, a whole module).

Nothing from a file runs unless the user passed ``--trust-pickle``: every torch file is first opened with
``weights_only=True``, whose unpickler refuses any class or function."""
from __future__ import annotations

import pickle
import warnings
import zipfile
from dataclasses import replace
from pathlib import Path

import torch
from torch import nn

from lit import models
from lit.errors import LitError, first_line
from lit.formats import checkpoint
from lit.formats.loaded import TRAINING_RECORD, LoadedModel, refuse_non_float_weights

TRUST_HINT = "pass --trust-pickle only if you trust the file (unpickling runs code from it)"


def load_safetensors(path: Path) -> LoadedModel:
    from safetensors.torch import load_file

    try:
        state = load_file(str(path))
    except Exception as exc:  # safetensors raises its own SafetensorError, OSError, ValueError
        raise LitError(f"{path}: not a readable safetensors file ({first_line(exc)})") from exc
    return LoadedModel(path, "safetensors", state=state)


def is_torchscript(path: Path) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    try:
        with zipfile.ZipFile(path) as archive:
            return any(n.endswith("constants.pkl") or "/code/" in n for n in archive.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def load_torch(path: Path, trust_pickle: bool) -> LoadedModel:
    if is_torchscript(path):
        try:
            module = torch.jit.load(str(path), map_location="cpu")
        except Exception as exc:  # torch.jit.load raises RuntimeError, ValueError, OSError for damaged archives
            raise LitError(f"{path}: not a readable TorchScript archive ({first_line(exc)})") from exc
        return LoadedModel(path, "torchscript", module=module.eval())
    try:
        with warnings.catch_warnings():  # a damaged file's odd protocol number is torch's warning, not the user's
            warnings.simplefilter("ignore", UserWarning)
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if not _needs_globals(exc):
            raise LitError(f"{path}: not a readable PyTorch file ({first_line(exc)})") from exc
        if not trust_pickle:
            raise LitError(f"{path} is a full pickle that needs unpickling; {TRUST_HINT}") from exc
        obj = _load_trusted_pickle(path)
    except Exception as exc:  # torch.load's weights-only unpickler raises many types for a damaged file
        raise LitError(f"{path}: not a readable PyTorch file ({first_line(exc)})") from exc
    return _interpret(path, obj)


def _trainer_records(obj: dict) -> dict:
    """What a trainer's callbacks saved beside a state_dict that LIT reads: the sparsity training's record for the
    prune (Lightning keeps each callback's ``state_dict()`` under "callbacks"; lit.sparsity.record)."""
    callbacks = obj.get("callbacks")
    for state in (callbacks.values() if isinstance(callbacks, dict) else ()):
        if isinstance(state, dict) and isinstance(state.get(TRAINING_RECORD), dict):
            return {TRAINING_RECORD: dict(state[TRAINING_RECORD])}
    return {}


def _needs_globals(exc: pickle.UnpicklingError) -> bool:
    """Whether the weights-only unpickler stopped at a class or function (a real pickle), not at corruption."""
    text = str(exc).lower()
    return "global" in text or "unsupported operand" in text


def _load_trusted_pickle(path: Path) -> object:
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # unpickling runs the file's code: it may raise anything
        raise LitError(f"{path}: unpickling failed ({first_line(exc)}); are its classes importable here?") from exc


def _interpret(path: Path, obj: object) -> LoadedModel:
    if isinstance(obj, nn.Module):
        was_training = obj.training
        dtype = _low_precision_dtype(obj)
        module = obj.float() if dtype is not None else obj
        refuse_non_float_weights(module, path)
        return LoadedModel(path, "pickle", module=module.eval(), input_shape=_recorded_shape(obj),
                           was_training=was_training, dtype=dtype)
    if checkpoint.is_checkpoint(obj):
        return _from_checkpoint(path, obj)
    if isinstance(obj, dict):
        modules = [key for key, value in obj.items() if isinstance(value, nn.Module)]
        if modules:  # {"model": model, "epoch": ...}, a training script's layout: the first module is the model
            return replace(_interpret(path, obj[modules[0]]), container=obj, module_key=modules[0])
        tensors = _largest_state_dict(obj)
        if tensors:
            return LoadedModel(path, "state_dict", state=tensors, meta=_trainer_records(obj))
    raise LitError(f"{path}: holds a {type(obj).__name__}, not a model, checkpoint or state_dict")


def _low_precision_dtype(module: nn.Module) -> torch.dtype | None:
    """float16 or bfloat16 when every floating tensor of ``module`` is stored in it (Ultralytics saves its
    models in float16): such a module is analysed and pruned in float32."""
    dtypes = {t.dtype for t in [*module.parameters(), *module.buffers()] if t.is_floating_point()}
    return dtypes.pop() if len(dtypes) == 1 and dtypes & {torch.float16, torch.bfloat16} else None


def _largest_state_dict(obj: dict) -> dict[str, torch.Tensor]:
    """The tensors of a state_dict, also when it is nested one level ({"state_dict": ...},
    {"model_state_dict": ..., "optimizer": ...}): the dict of named tensors with the most entries."""
    def tensors_of(d: dict) -> dict[str, torch.Tensor]:
        return {k: v for k, v in d.items() if isinstance(k, str) and isinstance(v, torch.Tensor)}

    candidates = [tensors_of(obj)] + [tensors_of(v) for v in obj.values() if isinstance(v, dict)]
    return max(candidates, key=len)


def _recorded_shape(module: nn.Module) -> tuple[int, ...] | None:
    shape = getattr(module, "input_shape", None)
    if isinstance(shape, (tuple, list)) and shape and all(isinstance(d, int) for d in shape):
        return tuple(shape)
    return None


def _from_checkpoint(path: Path, ckpt: dict) -> LoadedModel:
    try:
        architecture, config, state = ckpt["architecture"], dict(ckpt["config"]), ckpt["state_dict"]
        shape = tuple(int(d) for d in ckpt["input_shape"])
    except (KeyError, TypeError, ValueError) as exc:
        raise LitError(f"{path}: incomplete LIT checkpoint (missing or bad {exc})") from exc
    with torch.device("meta"):  # no random init, no second copy: the file's tensors are assigned
        module = models.build(architecture, config)
    parameters = dict(module.named_parameters())
    for key, value in (state.items() if isinstance(state, dict) else ()):
        if key in parameters and isinstance(value, torch.Tensor) and not value.is_floating_point():
            raise LitError(f"{path}: {key} is stored as {str(value.dtype).removeprefix('torch.')}; weights must be "
                           "floating point")
    try:
        checkpoint.give_folded_biases(module, state)
        module.load_state_dict(state, strict=True, assign=True)
    except (RuntimeError, TypeError) as exc:
        raise LitError(f"{path}: checkpoint weights do not fit its config ({first_line(exc)})") from exc
    refuse_non_float_weights(module, path)
    return LoadedModel(path, "checkpoint", module=module.eval(), architecture=architecture, config=config,
                       input_shape=shape, meta=dict(ckpt.get("meta") or {}))
