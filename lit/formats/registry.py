"""The format registry: every file format LIT reads and writes, one class each, in one place.

A format sniffs a file by its content first (the bytes it starts with, the names in its zip archive), its
suffix second; opens it as a ``LoadedModel``; and writes a model of its kind (the pruned or merged one) the
way its source was written. No other module of LIT compares suffixes or format names: commands ask
``format_of(path)`` / ``format_for(loaded)``, and act on what the file holds (an ``nn.Module`` or an
``onnx.ModelProto``). A new format is one class here and one entry in ``FORMATS``.
"""
from __future__ import annotations

import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from torch import nn

from lit.errors import LitError
from lit.formats.atomic import atomic_write
from lit.formats.loaded import LoadedModel, is_optimizer_state
from lit.formats.security import untrusted_files_refused_reason

Say = Callable[[str], None]


@dataclass(frozen=True)
class Written:
    """What ``Format.write`` needs besides the model: the example input, the shape to record, meta to store,
    the container's other copies of the model (pruned or merged alike)."""

    example: object = None
    input_shape: tuple[int, ...] | None = None
    meta: dict | None = None
    companions: dict[str, nn.Module] | None = None


class Format:
    name = "format"
    description = ""
    suffixes: tuple[str, ...] = ()
    kinds: tuple[str, ...] = ()  # the LoadedModel kinds this format opens
    upload_safe = False  # may the viewer's upload widget open it (never unpickles, one self-contained file)
    upload_suffixes: tuple[str, ...] | None = None  # the suffixes an upload may have (default: all of suffixes)

    def sniff(self, head: bytes, archive: list[str] | None) -> bool:
        """Whether a file that starts with ``head`` (and, for a zip, holds ``archive``) is of this format."""
        return False

    def open(self, path: Path, trust_pickle: bool, upload: bool) -> LoadedModel:
        raise NotImplementedError

    def write(self, loaded: LoadedModel, model, out: Path, extra: Written, say: Say) -> None:
        """Write ``model`` (made from ``loaded``) to ``out`` as the same kind of file."""
        raise LitError(f"LIT does not write {self.description} files")

    def output_path(self, out: Path) -> Path:
        """``out``, checked: the written file is of the input's format, so its suffix must say so."""
        if self.suffixes and out.suffix.lower() not in self.suffixes:
            raise LitError(f"output {out} must end in {self.suffixes[0]}: the input is {self.description} and so is "
                           "the output")
        return out


class OnnxFile(Format):
    name, description, suffixes, kinds, upload_safe = "onnx", "an ONNX file", (".onnx",), ("onnx",), True

    def sniff(self, head, archive):
        return archive is None and head[:1] == b"\x08"  # a ModelProto starts with field 1, ir_version (a varint)

    def open(self, path, trust_pickle, upload):
        from lit.formats.onnx_files import load_onnx

        return load_onnx(path, upload)

    def write(self, loaded, model, out, extra, say):
        atomic_write(out, lambda tmp: tmp.write_bytes(model.SerializeToString()))


class SafetensorsFile(Format):
    name, description, suffixes, kinds, upload_safe = ("safetensors", "a safetensors file", (".safetensors",),
                                                       ("safetensors",), True)

    def sniff(self, head, archive):
        size = int.from_bytes(head[:8], "little") if len(head) >= 9 else 0
        return archive is None and 0 < size < 1 << 30 and head[8:9] == b"{"

    def open(self, path, trust_pickle, upload):
        from lit.formats.torch_files import load_safetensors

        return load_safetensors(path)

    def write(self, loaded, model, out, extra, say):
        from lit.formats.checkpoint import save_like

        save_like("safetensors", model, out, extra.input_shape, extra.meta)


class ExportedProgramFile(Format):
    name, description, suffixes, kinds = "exported_program", "a torch.export file (.pt2)", (".pt2",), ("exported_program",)

    def sniff(self, head, archive):
        return archive is not None and any(n.endswith("serialized_exported_program.json") or "/models/" in n
                                           and n.endswith(".json") for n in archive)

    def open(self, path, trust_pickle, upload):
        from lit.formats.exported_program import load_exported_program

        module, shape = load_exported_program(path)
        return LoadedModel(path, "exported_program", module=module, input_shape=shape)

    def write(self, loaded, model, out, extra, say):
        from lit.formats.exported_program import save_exported_program

        save_exported_program(model, extra.example, lambda save: atomic_write(out, save))


class TorchScriptFile(Format):
    name, description, kinds = "torchscript", "a TorchScript archive", ("torchscript",)

    def sniff(self, head, archive):
        return archive is not None and any(n.endswith("constants.pkl") or "/code/" in n for n in archive)

    def open(self, path, trust_pickle, upload):
        from lit.formats.torch_files import load_torch

        return load_torch(path, trust_pickle)  # never an upload: load() refuses formats that are not upload_safe


class TorchFile(Format):
    """torch.save files: a LIT checkpoint, a state_dict (Lightning's .ckpt, a training script's dict), an
    Ultralytics checkpoint, a whole pickled module."""

    name, description, upload_safe = "torch", "a PyTorch file", True
    suffixes = (".pt", ".pth", ".pkl", ".ckpt", ".bin", ".tar")
    upload_suffixes = (".pt", ".pth", ".ckpt")  # the names people give torch.save files of models
    kinds = ("checkpoint", "pickle", "state_dict")

    def sniff(self, head, archive):
        return (archive is not None and any(n.endswith("data.pkl") for n in archive)) or head[:1] == b"\x80"

    def open(self, path, trust_pickle, upload):
        from lit.formats.torch_files import load_torch

        unsafe = untrusted_files_refused_reason()
        if unsafe and not trust_pickle:
            raise LitError(f"{path}: refused: {unsafe}")
        return load_torch(path, trust_pickle)

    def write(self, loaded, model, out, extra, say):
        from lit.formats.checkpoint import save, save_like

        if loaded.container is None and loaded.dtype is None:
            save_like(loaded.kind, model, out, extra.input_shape, extra.meta)
            return
        save(loaded.saved_like(model, extra.input_shape, extra.meta, extra.companions), out)
        dropped = [key for key, value in (loaded.container or {}).items() if is_optimizer_state(value)]
        if dropped:
            say(f"dropped {', '.join(map(repr, dropped))} from the file: an optimizer state for the old shapes")


FORMATS: tuple[Format, ...] = (ExportedProgramFile(), TorchScriptFile(), TorchFile(), SafetensorsFile(), OnnxFile())
SUPPORTED = "LIT reads " + ", ".join(f"{f.description} ({'/'.join(f.suffixes) or 'zip'})" for f in FORMATS)
SNIFFED_BYTES = 64


def _head_and_archive(path: Path) -> tuple[bytes, list[str] | None]:
    with open(path, "rb") as handle:
        head = handle.read(SNIFFED_BYTES)
    if not zipfile.is_zipfile(path):
        return head, None
    try:
        with zipfile.ZipFile(path) as archive:
            return head, archive.namelist()
    except (zipfile.BadZipFile, OSError):
        return head, None


def format_of(path: Path) -> Format:
    """The format of the file at ``path``: by its content, else by its suffix (bad input if neither says)."""
    head, archive = _head_and_archive(path)
    for candidate in FORMATS:
        if candidate.sniff(head, archive):
            return candidate
    by_suffix = format_of_suffix(path)
    if by_suffix is None:
        raise LitError(f"{path}: unknown file type {path.suffix or '(no suffix)'!r}; {SUPPORTED}")
    return by_suffix


def format_of_suffix(path: Path) -> Format | None:
    """The format whose suffix ``path`` has (for outputs that do not exist yet); None if none."""
    return next((f for f in FORMATS if path.suffix.lower() in f.suffixes), None)


def format_for(loaded: LoadedModel) -> Format:
    """The format a loaded model came from (and is written back in)."""
    return next(f for f in FORMATS if loaded.kind in f.kinds)


def upload_suffixes() -> tuple[str, ...]:
    return tuple(s for f in FORMATS if f.upload_safe for s in (f.upload_suffixes or f.suffixes))


def upload_suffix(name: str) -> str:
    """The suffix of an uploaded file's ``name``, which the viewer's temporary copy keeps (bad input for a
    name no upload may have: the registry sniffs content first, suffix second)."""
    suffix = Path(name).suffix.lower()
    if suffix not in upload_suffixes():
        raise LitError(f"{name}: uploads must be one of {', '.join(upload_suffixes())}")
    return suffix


def require_file(path: str | Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise LitError(f"{path}: no such file")
    if path.is_dir():
        raise LitError(f"{path} is a directory, not a model file")
    return path


def load(path: str | Path, trust_pickle: bool = False, upload: bool = False) -> LoadedModel:
    """Open a model file of any format LIT reads. ``upload``: bytes from the viewer's upload widget (never
    unpickled beyond weights_only, never resolving ONNX external data, refused outright on unsafe library
    versions)."""
    path = require_file(path)
    unsafe = untrusted_files_refused_reason()
    if unsafe and upload:
        raise LitError(f"uploads are refused: {unsafe}")
    found = format_of(path)
    if upload and not found.upload_safe:
        raise LitError(f"{path.name}: {found.description} is not accepted as an upload; run `lit view` on it instead")
    return found.open(path, trust_pickle, upload)
