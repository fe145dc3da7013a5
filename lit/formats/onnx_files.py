"""Reading an ONNX file: the ModelProto, its external data only from plain files inside the model's folder."""
from __future__ import annotations

from pathlib import Path

from lit.errors import LitError, first_line
from lit.formats.loaded import LoadedModel


def load_onnx(path: Path, upload: bool = False) -> LoadedModel:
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
