"""``--arch``: the user's own code builds the model, a state_dict file fills it (reshaped to a prune plan
first, where the weights are a pruned model's). Nothing from the file runs."""
from __future__ import annotations

import importlib
import importlib.util
import json
import sys
from dataclasses import replace
from pathlib import Path

from torch import nn

from lit.apply.surgery import apply_plan
from lit.errors import LitError, first_line
from lit.formats.loaded import LoadedModel


def build_architecture(spec: str, kwargs: dict | None = None) -> nn.Module:
    """``package.module:callable`` (e.g. ``torchvision.models:resnet18``, ``timm:create_model`` with
    ``{"model_name": ...}``, ``mypkg.nets:MyNet``) or ``path/to/file.py:callable``, imported and called with
    ``kwargs``. The current folder is searched first, as uvicorn and gunicorn do."""
    module_name, _, attribute = spec.rpartition(":") if spec.count(":") > 1 else spec.partition(":")
    if not module_name or not attribute:
        raise LitError(f"--arch must be MODULE:CALLABLE or FILE.py:CALLABLE, e.g. torchvision.models:resnet18, "
                       f"got {spec!r}")
    target = _import_user_module(module_name)
    try:
        for part in attribute.split("."):
            target = getattr(target, part)
        model = target(**(kwargs or {}))
    except Exception as exc:  # the user's constructor may raise anything
        raise LitError(f"--arch: {spec}({', '.join(kwargs or {})}) failed ({first_line(exc)})") from exc
    if not isinstance(model, nn.Module):
        raise LitError(f"--arch: {spec} returned a {type(model).__name__}, not an nn.Module")
    return model


def build_example(spec: str):
    """``--example MODULE:CALLABLE`` (or ``FILE.py:CALLABLE``): the user's code returns the model's example
    input, a tensor, tuple or dict (``lit.inputs``); imported like ``--arch``."""
    from lit.inputs import as_inputs

    module_name, _, attribute = spec.rpartition(":") if spec.count(":") > 1 else spec.partition(":")
    if not module_name or not attribute:
        raise LitError(f"--example must be MODULE:CALLABLE or FILE.py:CALLABLE, e.g. my_inputs.py:batch, got {spec!r}")
    target = _import_user_module(module_name, "--example")
    try:
        for part in attribute.split("."):
            target = getattr(target, part)
        value = target()
    except Exception as exc:  # the user's function may raise anything
        raise LitError(f"--example: {spec}() failed ({first_line(exc)})") from exc
    try:
        return as_inputs(value)
    except LitError as exc:
        raise LitError(f"--example: {spec}() returned a {type(value).__name__}; {exc}") from None


def _import_user_module(name: str, flag: str = "--arch"):
    """``name`` as a file path (``nets/mine.py``) or a module name, with the current folder first on the path."""
    if name.endswith(".py"):
        path = Path(name).resolve()
        if not path.is_file():
            raise LitError(f"{flag}: no file {name} (from {Path.cwd()})")
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules.setdefault(path.stem, module)  # classes defined there pickle and repr by that name
        try:
            spec.loader.exec_module(module)
        except Exception as exc:  # the user's file: running it may raise anything
            raise LitError(f"{flag}: {name} fails to import ({first_line(exc)})") from exc
        return module
    cwd = str(Path.cwd())
    added = cwd not in sys.path
    if added:
        sys.path.insert(0, cwd)
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        raise LitError(f"{flag}: no module named {exc.name or name} (searched the current folder {cwd} and "
                       "Python's path; a file can be given as path/to/file.py:CALLABLE)") from exc
    except Exception as exc:  # the user's module: importing it may raise anything
        raise LitError(f"{flag}: cannot import {name} ({first_line(exc)})") from exc
    finally:
        if added:
            sys.path.remove(cwd)


def attach_architecture(loaded: LoadedModel, spec: str, kwargs: dict | None = None,
                        plan_path: str | Path | None = None) -> LoadedModel:
    """``--arch`` for any command: build ``spec(**kwargs)``, reshape it to the plan file if given, fill it."""
    plan = None
    if plan_path is not None:
        try:
            plan = json.loads(Path(plan_path).read_text())
        except (OSError, ValueError) as exc:
            raise LitError(f"{plan_path}: not a readable prune plan ({first_line(exc)})") from exc
    return with_architecture(loaded, build_architecture(spec, kwargs), plan)


def with_architecture(loaded: LoadedModel, model: nn.Module, plan: dict | None = None) -> LoadedModel:
    """Fill ``model`` (built by the user's code, reshaped to a prune ``plan`` if given) with the file's
    state_dict, strictly: every key must match. Nothing from the file runs."""
    if loaded.state is None:
        raise LitError(f"{loaded.path}: --arch needs a state_dict or .safetensors file, this is a {loaded.kind} file")
    if plan is not None:
        model = apply_plan(model, plan)
    state = _matching_keys(loaded.state, model.state_dict())
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise LitError(f"{loaded.path}: {_key_mismatch(state, model)}; "
                       f"is --arch the model these weights came from{' (and --arch-plan its plan)' if plan is None else ''}?") from exc
    return replace(loaded, module=model.eval())


def _matching_keys(state: dict, expected: dict) -> dict:
    """Lightning and wrappers prefix every key ('model.', 'module.'): drop a shared prefix if that fits."""
    if set(state) == set(expected) or not state:
        return state
    first = next(iter(state)).split(".")[0] + "."
    if all(k.startswith(first) for k in state):
        stripped = {k[len(first):]: v for k, v in state.items()}
        if set(stripped) == set(expected):
            return stripped
    return state


def _key_mismatch(state: dict, model: nn.Module) -> str:
    expected = model.state_dict()
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    shapes = [k for k in set(state) & set(expected) if tuple(state[k].shape) != tuple(expected[k].shape)]
    parts = []
    for label, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", sorted(shapes))):
        if keys:
            more = f" +{len(keys) - 3} more" if len(keys) > 3 else ""
            parts.append(f"{label} keys: {', '.join(keys[:3])}{more}")
    return "; ".join(parts) or "the state_dict does not fit"
