"""Exit codes and one-line errors of the real `lit` command (subprocess)."""
import pytest
import torch
from torch import nn

from helpers import run_lit


def assert_one_line_error(result, *words):
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for word in words:
        assert word in lines[0], lines[0]


@pytest.mark.slow
def test_version_names_this_tool():
    result = run_lit("--version")
    assert result.returncode == 0 and "layer-inspection-tool" in result.stdout and "LLVM" in result.stdout


@pytest.mark.slow
def test_bad_inputs_exit_2_with_one_line(tmp_path, small_ckpt):
    assert_one_line_error(run_lit("inspect", tmp_path / "missing.pt"), "no such file")
    (tmp_path / "model.h5").write_bytes(b"\x89HDF")
    assert_one_line_error(run_lit("inspect", tmp_path / "model.h5"), "unknown file type")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(small_ckpt.read_bytes()[:5000])
    assert_one_line_error(run_lit("inspect", truncated), "not a readable PyTorch file")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"\x00\xffnot onnx at all" * 50)
    assert_one_line_error(run_lit("inspect", garbage), "ONNX")
    assert_one_line_error(run_lit("inspect", small_ckpt, "--thresh", "1.5"), "--thresh")
    assert_one_line_error(run_lit("inspect", small_ckpt, "--thresh", "abc"), "thresh")


@pytest.mark.slow
def test_model_without_layers_and_debug_traceback(tmp_path):
    path = tmp_path / "norm.pt"
    torch.save(nn.BatchNorm2d(4).state_dict(), path)
    assert_one_line_error(run_lit("inspect", path), "no convolution or linear layers")
    result = run_lit("--debug", "inspect", path)
    assert result.returncode == 2 and "Traceback" in result.stderr


@pytest.mark.slow
def test_inspect_table(small_ckpt):
    result = run_lit("inspect", small_ckpt)
    assert result.returncode == 0
    assert "stem_conv.conv" in result.stdout and "total (" in result.stdout
