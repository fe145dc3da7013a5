"""Issue 37: the format registry (lit.formats.registry) decides a file's format by its content first, its suffix
second, and writes each format back as itself; torch.export's .pt2 files are inspected and pruned like any
model (lit.formats.exported_program)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from torch import nn

import lit
from lit.cli import main
from lit.errors import LitError
from lit.formats.exported_program import as_modules
from lit.formats.registry import FORMATS, format_of, load, upload_suffixes

from zoo import TinyMobileNetV2


class Residual(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.bn = nn.Conv2d(3, 8, 3, padding=1), nn.BatchNorm2d(8)
        self.b, self.head = nn.Conv2d(8, 8, 3, padding=1), nn.Linear(8, 5)

    def forward(self, x):
        h = torch.relu(self.bn(self.a(x)))
        h = h + self.b(h)
        return self.head(h.mean((2, 3)))


def residual() -> tuple[nn.Module, torch.Tensor]:
    torch.manual_seed(0)
    model = Residual().eval()
    with torch.no_grad():
        model.b.weight[:, 5:] = 0  # stream channels 5-7 are read by nobody
        model.head.weight[:, 5:] = 0
    return model, torch.randn(1, 3, 16, 16)


def save_pt2(model, x, path):
    torch.export.save(torch.export.export(model, (x,)), str(path))
    return path


def test_the_format_is_read_from_the_content_before_the_suffix(tmp_path):
    model, x = residual()
    onnx_as_pt = tmp_path / "model.pt"
    lit.export_onnx(model, x, tmp_path / "model.onnx")
    shutil.copy(tmp_path / "model.onnx", onnx_as_pt)
    torch.save(model.state_dict(), tmp_path / "weights.onnx")
    save_pt2(model, x, tmp_path / "program.zip")
    assert format_of(onnx_as_pt).name == "onnx" and load(onnx_as_pt).onnx_model is not None
    assert format_of(tmp_path / "weights.onnx").name == "torch" and load(tmp_path / "weights.onnx").kind == "state_dict"
    assert format_of(tmp_path / "program.zip").name == "exported_program"
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(LitError, match="unknown file type '.txt'; LIT reads"):
        format_of(tmp_path / "notes.txt")


def test_every_format_names_its_suffixes_and_uploads_never_unpickle_code():
    assert {f.name for f in FORMATS} == {"onnx", "safetensors", "exported_program", "torchscript", "torch"}
    assert ".pt2" not in upload_suffixes() and ".onnx" in upload_suffixes() and ".pkl" not in upload_suffixes()


def test_a_pt2_file_is_inspected_and_pruned_into_a_pt2_that_torch_export_loads(tmp_path, capsys):
    model, x = residual()
    source = save_pt2(model, x, tmp_path / "model.pt2")
    before = source.read_bytes()
    assert main(["inspect", str(source)]) == 0
    table = capsys.readouterr().out
    assert all(name in table for name in ("a ", "b ", "head")) and "Conv2d" in table and "Linear" in table
    out = tmp_path / "slim.pt2"
    assert main(["prune", str(source), "-o", str(out), "--thresh", "1e-6", "--round-to", "1"]) == 0
    assert "52.8% removed" in capsys.readouterr().out
    pruned = torch.export.load(str(out)).module()
    assert sum(p.numel() for p in pruned.parameters()) < sum(p.numel() for p in model.parameters())
    assert torch.allclose(pruned(x), model(x), atol=1e-5)
    assert source.read_bytes() == before
    assert main(["prune", str(source), "-o", str(tmp_path / "slim.pt")]) == 2  # a .pt2 is written as a .pt2
    assert "must end in .pt2" in capsys.readouterr().err


def test_a_pt2_file_prunes_like_its_torch_model():
    torch.manual_seed(0)
    model, x = TinyMobileNetV2().eval(), torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.Conv2d) and m.groups == 1 and m.in_channels > 3:
                m.weight[:, : m.in_channels // 3] = 0
    program = torch.export.export(model, (x,))
    from_torch, from_pt2 = lit.prune(model, x, 1e-6, 1), lit.prune(as_modules(program.module()), x, 1e-6, 1)
    assert from_torch.params_after < from_torch.params_before
    assert (from_pt2.params_before, from_pt2.params_after) == (from_torch.params_before, from_torch.params_after)


class InPlace(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Conv2d(3, 4, 1), nn.Conv2d(4, 4, 1)

    def forward(self, x):
        h = self.a(x)
        k = self.b(h)
        h.mul_(2.0)  # h is read again below: its in-place overload must stay in place
        return k + h


def test_an_in_place_op_whose_input_is_read_again_keeps_its_meaning():
    torch.manual_seed(0)
    model, x = InPlace().eval(), torch.randn(1, 3, 8, 8)
    rebuilt = as_modules(torch.export.export(model, (x,)).module())
    assert isinstance(rebuilt.a, nn.Conv2d) and isinstance(rebuilt.b, nn.Conv2d)
    assert np.allclose(rebuilt(x).detach(), model(x).detach(), atol=1e-6)
