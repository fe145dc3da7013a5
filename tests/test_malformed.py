"""Issue 38: malformed files, seeded structural mutants of a real ONNX export and a real LIT checkpoint (the kinds
of damage the fuzzing of the bundled model found: a negative or huge input dim, integer or bool weights, unknown
ops, missing tensors, wrong shapes). `lit inspect` and `lit prune` end in exit 0 or 2 with one line, never 3,
never hang, and never change their input."""
from __future__ import annotations

import io
import random
import signal

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper
from torch import nn

from lit.cli import main
from lit.formats.checkpoint import make_checkpoint
from lit.models.hourglass import StackedHourglass

from helpers import SMALL_SHAPE, SMALL_SHG


def _onnx_bytes() -> bytes:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 8, 3), nn.BatchNorm2d(8), nn.ReLU(), nn.Conv2d(8, 4, 1)).eval()
    with torch.no_grad():
        net[3].weight[:, :3] = 0
    out = io.BytesIO()
    torch.onnx.export(net, (torch.randn(1, 3, 8, 8),), out, dynamo=False, input_names=["input"],
                      dynamic_axes={"input": {0: "batch"}})
    return out.getvalue()


def _checkpoint(**changes) -> dict:
    config = {**SMALL_SHG, "depth": 1}
    torch.manual_seed(0)
    ckpt = make_checkpoint(StackedHourglass(**config), "StackedHourglass", config, SMALL_SHAPE)
    ckpt.update(changes)
    return ckpt


def _onnx_mutant(kind: str, rng: random.Random) -> bytes:
    model = onnx.load_from_string(_onnx_bytes())
    graph = model.graph
    dims = graph.input[0].type.tensor_type.shape.dim
    conv = next(n for n in graph.node if n.op_type == "Conv")
    weight = next(t for t in graph.initializer if t.name == conv.input[1])
    if kind == "huge_dim":
        dims[0].Clear()
        dims[0].dim_value = 2 ** 40
    elif kind == "negative_dim":
        dims[2].Clear()
        dims[2].dim_value = -8
    elif kind in ("int64_weight", "bool_weight"):
        array = numpy_helper.to_array(weight)
        weight.CopyFrom(numpy_helper.from_array((array * 10).astype(np.int64 if kind == "int64_weight" else bool),
                                                weight.name))
    elif kind == "unknown_op":
        rng.choice(list(graph.node)).op_type = "NoSuchOp"
    elif kind == "missing_tensor":
        graph.initializer.remove(weight)
    elif kind == "wrong_shape":
        del weight.dims[:]
        weight.dims.extend([rng.randint(1, 5), 3, 3, 3])
    elif kind == "dangling_input":
        rng.choice(list(graph.node)).input[0] = "nowhere"
    elif kind == "old_opset":
        model.opset_import[0].version = 1
    return model.SerializeToString()


def _checkpoint_mutant(kind: str, rng: random.Random) -> dict:
    if kind == "negative_shape":
        return _checkpoint(input_shape=[1, 2, -64, 64])
    if kind == "text_shape":
        return _checkpoint(input_shape=["one", 2, 64, 64])
    if kind == "huge_shape":
        return _checkpoint(input_shape=[1, 2, 2 ** 20, 2 ** 20])
    ckpt = _checkpoint()
    state = ckpt["state_dict"]
    key = rng.choice([k for k in state if k.endswith("weight")])
    if kind in ("int64_weight", "bool_weight"):
        state[key] = (state[key] * 10).to(torch.int64 if kind == "int64_weight" else torch.bool)
    elif kind == "missing_key":
        del state[key]
    elif kind == "wrong_shape":
        state[key] = torch.zeros(3, 1)
    elif kind == "unknown_architecture":
        ckpt["architecture"] = "NoSuchNet"
    elif kind == "bad_config":
        ckpt["config"] = {"no_such_option": 3}
    return ckpt


ONNX_KINDS = ["huge_dim", "negative_dim", "int64_weight", "bool_weight", "unknown_op", "missing_tensor",
              "wrong_shape", "dangling_input", "old_opset"]
CHECKPOINT_KINDS = ["negative_shape", "text_shape", "huge_shape", "int64_weight", "bool_weight", "missing_key",
                    "wrong_shape", "unknown_architecture", "bad_config"]


class Hung(BaseException):
    """Not an Exception: the CLI's catch-all cannot turn a hang into a tidy exit."""


def _hung(signum, frame):
    raise Hung("a malformed file hung for 60 s")


def _run(args: list[str], capsys) -> tuple[int, str]:
    signal.signal(signal.SIGALRM, _hung)
    signal.alarm(60)
    try:
        code = main(args)
    finally:
        signal.alarm(0)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("kind", [f"onnx:{k}" for k in ONNX_KINDS] + [f"checkpoint:{k}" for k in CHECKPOINT_KINDS])
def test_a_malformed_file_ends_in_one_line_and_is_left_alone(tmp_path, capsys, kind):
    family, what = kind.split(":")
    rng = random.Random(kind)  # seeded by the case: the same mutant every run
    path = tmp_path / ("model.onnx" if family == "onnx" else "model.pt")
    if family == "onnx":
        path.write_bytes(_onnx_mutant(what, rng))
    else:
        torch.save(_checkpoint_mutant(what, rng), path)
    before = path.read_bytes()
    for args in (["inspect", str(path)], ["prune", str(path), "-o", str(tmp_path / f"out{path.suffix}")]):
        code, err = _run(args, capsys)
        assert code in (0, 2), (args[0], code, err)
        if code == 2:
            assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
            assert "internal error" not in err
    assert path.read_bytes() == before


def test_the_loader_names_integer_weights_and_bad_shapes(tmp_path, capsys):
    torch.save(_checkpoint_mutant("int64_weight", random.Random(0)), tmp_path / "int.pt")
    torch.save(_checkpoint_mutant("negative_shape", random.Random(0)), tmp_path / "neg.pt")
    assert _run(["inspect", str(tmp_path / "int.pt")], capsys)[1].count("weights must be floating point") == 1
    code, err = _run(["prune", str(tmp_path / "neg.pt")], capsys)
    assert code == 2 and "must be positive whole sizes" in err
    (tmp_path / "huge.onnx").write_bytes(_onnx_mutant("huge_dim", random.Random(0)))
    code, err = _run(["prune", str(tmp_path / "huge.onnx")], capsys)
    assert code == 2 and "at most" in err


def test_a_file_onnx_runtime_fails_to_run_is_one_line_on_the_terminal_too(tmp_path, capfd):
    """ONNX Runtime logs a failing node to the process's stderr itself (its C++ logger, not Python's sys.stderr);
    LIT's sessions log from its FATAL level only, so the terminal shows LIT's one line (with ORT's reason)."""
    model = onnx.load_from_string(_onnx_bytes())
    conv = next(n for n in model.graph.node if n.op_type == "Conv")
    bias = next(t for t in model.graph.initializer if t.name == conv.input[2])
    bias.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(bias)[:5].copy(), bias.name))  # 5 biases, 8 filters
    path = tmp_path / "bias.onnx"
    onnx.save(model, str(path))
    assert main(["prune", str(path), "--input-shape", "1,3,8,8", "-o", str(tmp_path / "out.onnx")]) == 2
    err = capfd.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "bias" in err, err
