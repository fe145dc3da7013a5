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


class _TwoImages(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b, self.head = nn.Conv2d(3, 8, 3, padding=1), nn.Conv2d(1, 8, 3, padding=1), nn.Conv2d(8, 4, 1)

    def forward(self, rgb, depth):
        return self.head(torch.relu(self.a(rgb) + self.b(depth)))


def test_an_onnx_file_of_two_inputs_takes_an_input_shape_for_each(tmp_path):
    """Dynamic sizes in both inputs: --input-shape once per input, in the file's order; once is one line, exit 2."""
    torch.manual_seed(0)
    model = _TwoImages().eval()
    with torch.no_grad():
        model.head.weight[:, :3] = 0  # 3 summed channels nobody reads
    path, out = tmp_path / "two.onnx", tmp_path / "slim.onnx"
    axes = {"rgb": {0: "n", 2: "h", 3: "w"}, "depth": {0: "n", 2: "h", 3: "w"}}
    torch.onnx.export(model, (torch.randn(1, 3, 16, 16), torch.randn(1, 1, 16, 16)), str(path), dynamo=False,
                      input_names=["rgb", "depth"], dynamic_axes=axes)
    assert_one_line_error(run_lit("prune", path, "--input-shape", "1,3,16,16", "-o", out), "2 inputs (rgb, depth)")
    done = run_lit("prune", path, "--thresh", "1e-6", "--round-to", "1", "--input-shape", "1,3,16,16", "--input-shape",
                   "1,1,16,16", "-o", out)
    assert done.returncode == 0, done.stderr
    assert "8 -> 5" in done.stdout and out.exists()
