"""Issue 15: the trust policy's floors, the runtime guard on old libraries, ONNX external data."""
import re
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper
from onnx.external_data_helper import set_external_data

from lit.cli import main
from lit.errors import LitError
from lit.formats import security
from lit.formats.registry import load
from lit_app import data

ROOT = Path(__file__).resolve().parent.parent


def test_pyproject_floors_are_the_runtime_floors():
    text = (ROOT / "pyproject.toml").read_text()
    for package, (floor, _) in security.FLOORS.items():
        assert f'"{package}>={floor[0]}.{floor[1]}"' in text, package
    assert security.unsafe_libraries() == []  # what pip resolved here is above every floor


def test_old_torch_refuses_torch_files_without_trust_pickle(monkeypatch, small_ckpt, capsys):
    monkeypatch.setattr(torch, "__version__", "2.5.1")
    assert main(["inspect", str(small_ckpt)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "torch 2.5.1" in err and "--trust-pickle" in err
    assert "CVE-2025-32434" in err
    assert main(["inspect", str(small_ckpt), "--trust-pickle"]) == 0  # the user's explicit trust


def test_old_library_refuses_every_upload(monkeypatch, small_ckpt):
    monkeypatch.setattr(onnx, "__version__", "1.16.0")
    with pytest.raises(LitError, match="uploads are refused.*onnx 1.16.0"):
        data.open_upload("model.pt", small_ckpt.read_bytes())


def _onnx_with_external(folder: Path, location: str) -> Path:
    """A conv model whose weight lives in an external file at ``location``."""
    weight = numpy_helper.from_array(np.ones((4, 3, 1, 1), np.float32), "w")
    set_external_data(weight, location=location, offset=0, length=48)
    weight.ClearField("raw_data")
    weight.data_location = TensorProto.EXTERNAL
    graph = helper.make_graph([helper.make_node("Conv", ["x", "w"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 4, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 4, 4])], [weight])
    path = folder / "model.onnx"
    onnx.save(helper.make_model(graph), str(path))
    return path


@pytest.fixture()
def secret(tmp_path) -> Path:
    outside = tmp_path / "outside"
    outside.mkdir()
    path = outside / "secret.bin"
    path.write_bytes(np.full(12, 7.0, np.float32).tobytes())
    return path


@pytest.mark.parametrize("kind", ["absolute", "dotdot", "symlink"])
def test_external_data_outside_the_model_folder_is_refused(tmp_path, secret, kind):
    folder = tmp_path / "model"
    folder.mkdir()
    if kind == "absolute":
        location = str(secret)
    elif kind == "dotdot":
        location = "../outside/secret.bin"
    else:
        (folder / "weights.bin").symlink_to(secret)
        location = "weights.bin"
    path = _onnx_with_external(folder, location)
    with pytest.raises(LitError, match="outside the model's folder|symbolic link"):
        load(path)
    assert main(["inspect", str(path)]) == 2
    with pytest.raises(LitError, match="external data"):  # an upload never resolves it, wherever it points
        data.open_upload("model.onnx", path.read_bytes())


def test_external_data_inside_the_folder_loads_on_the_cli_not_as_upload(tmp_path):
    path = _onnx_with_external(tmp_path, "weights.bin")
    (tmp_path / "weights.bin").write_bytes(np.full(12, 0.5, np.float32).tobytes())
    layers = load(path).layers()
    assert len(layers) == 1 and float(layers[0].weight.sum()) == pytest.approx(6.0)
    with pytest.raises(LitError, match="self-contained"):
        data.open_upload("model.onnx", path.read_bytes())


def test_security_md_names_the_floors():
    text = (ROOT / "SECURITY.md").read_text()
    for package, (floor, why) in security.FLOORS.items():
        assert f"{package} {floor[0]}.{floor[1]}" in text
        for cve in re.findall(r"CVE-\d+-\d+", why):
            assert cve in text
