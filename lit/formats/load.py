"""Files -> models and weights, and the trust policy for pickles (docs/design.md, "Model files and trust").

Nothing from a file runs unless the user passed ``--trust-pickle``: every torch file is
first opened with ``weights_only=True``, whose unpickler refuses any class or function.
"""
from __future__ import annotations

import copy
import pickle
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from lit import models
from lit.errors import LitError, first_line
from lit.formats import checkpoint
from lit.formats.security import untrusted_files_refused_reason
from lit.formats.weighted_layers import (
    Layer,
    layers_of_module,
    layers_of_onnx,
    layers_of_scripted,
    layers_of_state_dict,
)
from lit.significance import all_finite

TORCH_SUFFIXES = {".pt", ".pth", ".pkl", ".ckpt", ".bin", ".tar", ".ts", ".jit"}
SUPPORTED = "LIT reads .pt/.pth/.ckpt (PyTorch, TorchScript), .safetensors and .onnx files"
TRUST_HINT = "pass --trust-pickle only if you trust the file (unpickling runs code from it)"


ModelKind = Literal["checkpoint", "pickle", "state_dict", "safetensors", "torchscript", "onnx"]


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
        return self.module is not None and self.kind != "torchscript"

    def layers(self) -> list[Layer]:
        """The weighted layers, read once (for ONNX this converts every initializer)."""
        if not self._layers:
            self._layers.extend(self._read_layers())
        return self._layers

    def _read_layers(self) -> list[Layer]:
        if self.kind == "onnx":
            return layers_of_onnx(self.onnx_model)
        if self.kind == "torchscript":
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


def load(path: str | Path, trust_pickle: bool = False, upload: bool = False) -> LoadedModel:
    """Open a model file. ``upload``: bytes from the viewer's upload widget (never unpickled beyond
    weights_only, never resolving ONNX external data, refused outright on unsafe library versions)."""
    path = Path(path)
    if not path.exists():
        raise LitError(f"{path}: no such file")
    if path.is_dir():
        raise LitError(f"{path} is a directory, not a model file")
    suffix = path.suffix.lower()
    unsafe = untrusted_files_refused_reason()
    if unsafe and upload:
        raise LitError(f"uploads are refused: {unsafe}")
    if suffix == ".onnx":
        return _load_onnx(path, upload)
    if suffix == ".safetensors":
        return _load_safetensors(path)
    if suffix in TORCH_SUFFIXES:
        if unsafe and not trust_pickle:
            raise LitError(f"{path}: refused: {unsafe}")
        return _load_torch(path, trust_pickle)
    raise LitError(f"{path}: unknown file type {suffix or '(no suffix)'!r}; {SUPPORTED}")


def require_module(model: LoadedModel, command: str) -> nn.Module:
    if not model.prunable:
        raise LitError(f"{model.path}: a {model.kind} file has no architecture to {command}; pass "
                       "--arch MODULE:CALLABLE (your code builds the model, the file fills it), or use a LIT "
                       "checkpoint or a full pickled nn.Module (with --trust-pickle)")
    return model.module


def refuse_nonfinite(module: nn.Module, source: Path) -> None:
    """Pruning, merging or exporting NaN/Inf weights would only spread them; say where they are."""
    for name, tensor in [*module.named_parameters(), *module.named_buffers()]:
        if not all_finite(tensor):
            count = int((~torch.isfinite(tensor)).sum())
            raise LitError(f"{source}: {name} holds {count} NaN/Inf values; pass --allow-nonfinite to go on anyway")


def _load_onnx(path: Path, upload: bool = False) -> LoadedModel:
    import onnx

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # onnx's parser raises DecodeError, ValueError, OSError... for a damaged file
        raise LitError(f"{path}: not a readable ONNX file ({first_line(exc)})") from exc
    external = external_locations(proto)
    if external and upload:
        raise LitError(f"{path.name}: references external data ({external[0]}); uploads must be one self-contained file")
    if external:
        _checkexternal_locations(path, external)
        try:
            from onnx.external_data_helper import load_external_data_for_model

            load_external_data_for_model(proto, str(path.parent))
        except Exception as exc:  # onnx raises several types for missing or damaged external data
            raise LitError(f"{path}: its external data cannot be read ({first_line(exc)})") from exc
    if not proto.graph.node and not proto.graph.initializer:
        raise LitError(f"{path}: not a readable ONNX file (empty graph)")
    return LoadedModel(path, "onnx", onnx_model=proto)


def external_locations(proto) -> list[str]:
    import onnx

    tensors = list(proto.graph.initializer)
    tensors += [a.t for n in proto.graph.node for a in n.attribute if a.type == onnx.AttributeProto.TENSOR]
    locations = []
    for tensor in tensors:
        if tensor.data_location == onnx.TensorProto.EXTERNAL:
            entry = {e.key: e.value for e in tensor.external_data}
            locations.append(entry.get("location", ""))
    return locations


def _checkexternal_locations(path: Path, locations: list[str]) -> None:
    """External data is read only from plain files inside the model's own folder: no absolute paths,
    no '..', no symbolic links on the way."""
    folder = path.parent.resolve()
    for location in locations:
        relative = Path(location)
        if not location or relative.is_absolute() or ".." in relative.parts:
            raise LitError(f"{path}: external data location {location!r} is outside the model's folder")
        current = folder
        for part in relative.parts:
            current = current / part
            if current.is_symlink():
                raise LitError(f"{path}: external data location {location!r} goes through a symbolic link")
        if not current.resolve().is_relative_to(folder) or not current.is_file():
            raise LitError(f"{path}: external data file {location!r} is missing or outside the model's folder")


def _load_safetensors(path: Path) -> LoadedModel:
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


def _load_torch(path: Path, trust_pickle: bool) -> LoadedModel:
    if is_torchscript(path):
        try:
            module = torch.jit.load(str(path), map_location="cpu")
        except Exception as exc:  # torch.jit.load raises RuntimeError, ValueError, OSError for damaged archives
            raise LitError(f"{path}: not a readable TorchScript archive ({first_line(exc)})") from exc
        return LoadedModel(path, "torchscript", module=module.eval())
    try:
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
            return LoadedModel(path, "state_dict", state=tensors)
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
    try:
        module.load_state_dict(state, strict=True, assign=True)
    except (RuntimeError, TypeError) as exc:
        raise LitError(f"{path}: checkpoint weights do not fit its config ({first_line(exc)})") from exc
    return LoadedModel(path, "checkpoint", module=module.eval(), architecture=architecture, config=config,
                       input_shape=shape, meta=dict(ckpt.get("meta") or {}))
