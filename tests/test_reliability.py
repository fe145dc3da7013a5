"""Bad files, faults, untrusted models: nothing crashes, nothing runs, nothing is lost."""
import io
import signal
import time

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.torch import save
from torch import nn

import lit.formats.checkpoint
from lit.cli import main
from lit.formats.checkpoint import save_model_checkpoint
from lit.models.hourglass import StackedHourglass

from helpers import SMALL_SHAPE, SMALL_SHG, Marker, run_lit


def tiny_net():
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 2, 1)).eval()


def valid_files() -> dict[str, bytes]:
    net = tiny_net()
    buffers = {}
    pt = io.BytesIO()
    torch.save(lit.formats.checkpoint.make_checkpoint(StackedHourglass(**{**SMALL_SHG, "depth": 1}), "StackedHourglass",
                                              {**SMALL_SHG, "depth": 1}, SMALL_SHAPE), pt)
    buffers[".pt"] = pt.getvalue()
    buffers[".safetensors"] = save(net.state_dict())
    onnx_bytes = io.BytesIO()
    torch.onnx.export(net, (torch.randn(1, 3, 8, 8),), onnx_bytes, dynamo=False)
    buffers[".onnx"] = onnx_bytes.getvalue()
    return buffers


VALID = valid_files()


@st.composite
def damaged(draw):
    suffix = draw(st.sampled_from(sorted(VALID)))
    data = bytearray(VALID[suffix])
    how = draw(st.sampled_from(["truncate", "flip", "random", "splice"]))
    if how == "truncate":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif how == "flip":
        for _ in range(draw(st.integers(1, 20))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
    elif how == "random":
        data = bytearray(draw(st.binary(min_size=0, max_size=4096)))
    else:
        start = draw(st.integers(0, len(data) - 1))
        data[start : start + 64] = draw(st.binary(min_size=1, max_size=64))
    return suffix, bytes(data)


class Hung(BaseException):
    """Not an Exception, so the CLI's catch-all cannot turn a hang into a tidy exit 2."""


def _hung(signum, frame):
    raise Hung("loading a damaged file hung for 30 s")


@settings(max_examples=120, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=damaged())
def test_damaged_files_end_in_exit_2_with_one_line(case, tmp_path_factory, capsys):
    suffix, data = case
    path = tmp_path_factory.mktemp("fuzz") / f"model{suffix}"
    path.write_bytes(data)
    t0 = time.monotonic()
    signal.signal(signal.SIGALRM, _hung)
    signal.alarm(30)  # a hang fails the test instead of blocking it
    try:
        code = main(["inspect", str(path)])
    finally:
        signal.alarm(0)
    elapsed = time.monotonic() - t0
    err = capsys.readouterr().err
    assert code in (0, 2), code  # a flipped byte inside tensor data can leave a valid file
    if code == 2:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert elapsed < 20


@pytest.mark.slow
def test_damaged_file_through_the_real_command(tmp_path):
    path = tmp_path / "cut.onnx"
    path.write_bytes(VALID[".onnx"][: len(VALID[".onnx"]) // 3])
    result = run_lit("inspect", path)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("command", [
    ["inspect"], ["prune", "--input-shape", "1,3,8,8"], ["merge", "--input-shape", "1,3,8,8"],
    ["export", "--input-shape", "1,3,8,8"], ["view", "--port", "1"],
])
def test_malicious_pickle_never_runs(command, tmp_path, capsys):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save(Marker(str(marker)), evil)
    assert main([command[0], str(evil), *command[1:]]) == 2
    assert "--trust-pickle" in capsys.readouterr().err
    assert not marker.exists()


def test_malicious_pickle_as_check_model_and_npz_inputs(tmp_path, small_ckpt, capsys):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save(Marker(str(marker)), evil)
    onnx_path = tmp_path / "m.onnx"
    assert main(["export", str(small_ckpt), "-o", str(onnx_path)]) == 0
    assert main(["check", str(evil), str(onnx_path)]) == 2
    evil_npz = tmp_path / "evil.npz"
    np.savez(evil_npz, x=np.array([Marker(str(marker))], dtype=object))
    assert main(["check", str(small_ckpt), str(onnx_path), "--inputs", str(evil_npz)]) == 2
    assert not marker.exists()


def test_failed_write_leaves_previous_file_intact(tmp_path, small_ckpt, monkeypatch, capsys):
    out = tmp_path / "merged.pt"
    out.write_bytes(b"previous result")

    def crash_midway(obj, f, *args, **kwargs):
        with open(f, "wb") as handle:
            handle.write(b"half a checkpoint")
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(lit.formats.checkpoint.torch, "save", crash_midway)
    assert main(["merge", str(small_ckpt), "-o", str(out), "--force"]) == 2
    assert "disk full" in capsys.readouterr().err
    assert out.read_bytes() == b"previous result"
    fresh = tmp_path / "fresh.pt"
    assert main(["merge", str(small_ckpt), "-o", str(fresh)]) == 2
    assert not fresh.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["merged.pt", "shg.pt"])  # no temp files left


def test_existing_output_needs_force_and_inputs_are_never_outputs(tmp_path, small_ckpt):
    out = tmp_path / "merged.pt"
    out.write_bytes(b"keep me")
    assert main(["merge", str(small_ckpt), "-o", str(out)]) == 2
    assert out.read_bytes() == b"keep me"
    assert main(["merge", str(small_ckpt), "-o", str(out), "--force"]) == 0
    assert out.read_bytes() != b"keep me"
    before = small_ckpt.read_bytes()
    for command in (["prune", "-o"], ["merge", "-o"], ["inspect", "--json"]):
        assert main([command[0], str(small_ckpt), *command[1:], str(small_ckpt), "--force"]) == 2
    assert small_ckpt.read_bytes() == before


def test_nonfinite_weights_refused_unless_allowed(tmp_path, capsys):
    torch.manual_seed(0)
    model = StackedHourglass(**SMALL_SHG)
    with torch.no_grad():
        model.stem_res1.conv2.weight[0, 0, 0, 0] = float("nan")
        model.stem_res2.conv1.weight[1, 1] = float("inf")
    path = tmp_path / "nan.pt"
    save_model_checkpoint(model, path, SMALL_SHAPE)
    for command in ("prune", "merge", "export"):
        assert main([command, str(path)]) == 2
        assert "--allow-nonfinite" in capsys.readouterr().err
    assert main(["merge", str(path), "--allow-nonfinite"]) == 0
    assert main(["inspect", str(path), "--layer", "stem_res1.conv2"]) == 0
    assert "(1 non-finite)" in capsys.readouterr().out


@pytest.mark.slow
def test_view_warns_when_bound_beyond_this_machine(tmp_path):
    missing = tmp_path / "missing.pt"
    result = run_lit("view", missing, "--host", "0.0.0.0")
    assert "warning: binding 0.0.0.0" in result.stderr and result.returncode == 2
