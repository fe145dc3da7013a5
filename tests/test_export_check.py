"""`lit merge`, `lit export`, `lit check` on real files, ONNX Runtime with optimizations off."""
import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper
from test_merge import randomize_bn
from torch import nn

from lit.cli import main
from lit.formats.checkpoint import save_model_checkpoint
from lit.formats.registry import load
from lit.models.hourglass import StackedHourglass
from lit.onnx.runtime import ort_session

from helpers import SMALL_SHAPE, SMALL_SHG, run_lit


@pytest.fixture()
def trained_like_ckpt(tmp_path):
    """A small SHG with random BN statistics, so folding really changes the weights."""
    torch.manual_seed(0)
    model = randomize_bn(StackedHourglass(**SMALL_SHG), seed=3)
    path = tmp_path / "shg.pt"
    save_model_checkpoint(model, path, SMALL_SHAPE)
    return path


def count_bn(path):
    return sum(isinstance(m, nn.BatchNorm2d) for m in load(path).module.modules())


def count_ops(path, op):
    return sum(node.op_type == op for node in onnx.load(str(path)).graph.node)


def test_merge_checkpoint_roundtrip(trained_like_ckpt, tmp_path, capsys):
    out = tmp_path / "merged.pt"
    assert main(["merge", str(trained_like_ckpt), "-o", str(out)]) == 0
    assert f"folded {count_bn(trained_like_ckpt)} BatchNorm layers" in capsys.readouterr().out
    original, merged = load(trained_like_ckpt), load(out)
    assert merged.kind == "checkpoint" and merged.config["batchnorm"] is False
    assert not any(isinstance(m, nn.BatchNorm2d) for m in merged.module.modules())
    x = torch.randn(3, *SMALL_SHAPE[1:])
    with torch.no_grad():
        torch.testing.assert_close(merged.module(x), original.module(x), rtol=1e-5, atol=1e-5)
    assert main(["merge", str(trained_like_ckpt), "-o", str(out)]) == 2  # exists, no --force
    assert main(["merge", str(trained_like_ckpt), "-o", str(trained_like_ckpt), "--force"]) == 2  # the input


def test_export_merged_and_unmerged(trained_like_ckpt, tmp_path):
    merged, unmerged = tmp_path / "m.onnx", tmp_path / "u.onnx"
    assert main(["export", str(trained_like_ckpt), "-o", str(merged)]) == 0
    assert main(["export", str(trained_like_ckpt), "-o", str(unmerged), "--no-merge"]) == 0
    assert count_ops(unmerged, "BatchNormalization") == count_bn(trained_like_ckpt) > 0
    assert count_ops(merged, "BatchNormalization") == 0
    assert count_ops(merged, "Conv") == count_ops(unmerged, "Conv")
    for scaffolding in ("Expand", "CastLike", "Shape"):  # --no-merge: a plain file, BatchNorm kept, nothing else
        assert count_ops(unmerged, scaffolding) == 0, scaffolding
    session = ort_session(merged)
    assert session.get_inputs()[0].name == "input"
    x = np.random.default_rng(0).standard_normal((3, *SMALL_SHAPE[1:])).astype(np.float32)  # dynamic batch
    (y,) = session.run(None, {"input": x})
    with torch.no_grad():
        expected = load(trained_like_ckpt).module(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(y, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())
    (y,) = ort_session(unmerged).run(None, {"input": x})
    np.testing.assert_allclose(y, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())


@pytest.mark.slow
def test_check_passes_then_fails_on_one_changed_weight(trained_like_ckpt, tmp_path):
    onnx_path = tmp_path / "m.onnx"
    assert main(["export", str(trained_like_ckpt), "-o", str(onnx_path)]) == 0
    result = run_lit("check", trained_like_ckpt, onnx_path)
    assert result.returncode == 0 and "match" in result.stdout, result.stderr
    proto = onnx.load(str(onnx_path))
    last_conv = [n for n in proto.graph.node if n.op_type == "Conv"][-1]  # the heatmap layer: surely visible
    target = next(i for i in proto.graph.initializer if i.name == last_conv.input[1])
    array = numpy_helper.to_array(target).copy()
    array.flat[0] += 0.5
    target.CopyFrom(numpy_helper.from_array(array, target.name))
    broken = tmp_path / "broken.onnx"
    onnx.save(proto, str(broken))
    result = run_lit("check", trained_like_ckpt, broken)
    assert result.returncode == 1 and "MISMATCH" in result.stdout


def test_check_unusable_inputs_exit_2(trained_like_ckpt, tmp_path):
    onnx_path = tmp_path / "m.onnx"
    assert main(["export", str(trained_like_ckpt), "-o", str(onnx_path)]) == 0
    assert main(["check", str(trained_like_ckpt), str(onnx_path), "--input-shape", "1,3,64,64"]) == 2
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, x=np.zeros((2, 5, 64, 64), np.float32))
    assert main(["check", str(trained_like_ckpt), str(onnx_path), "--inputs", str(wrong)]) == 2
    good = tmp_path / "good.npz"
    np.savez(good, x=np.random.default_rng(1).standard_normal((2, 2, 64, 64)).astype(np.float32))
    assert main(["check", str(trained_like_ckpt), str(onnx_path), "--inputs", str(good)]) == 0
    assert main(["check", str(trained_like_ckpt), str(tmp_path / "missing.onnx")]) == 2


def test_full_pickle_merge_keeps_user_classes(tmp_path):
    from test_merge import Functional

    model = randomize_bn(Functional())
    model.train()
    src = tmp_path / "func.pt"
    torch.save(model, src)
    out = tmp_path / "func.merged.pt"
    assert main(["merge", str(src), "--trust-pickle", "--input-shape", "1,3,9,9"]) == 0
    merged = torch.load(out, weights_only=False)
    assert type(merged) is Functional and isinstance(merged.bn1, nn.Identity)
    x = torch.randn(2, 3, 9, 9)
    with torch.no_grad():
        torch.testing.assert_close(merged(x), model.eval()(x), rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_pickle_without_input_shape_is_exit_2(tmp_path):
    src = tmp_path / "seq.pt"
    torch.save(nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4)), src)
    result = run_lit("merge", src, "--trust-pickle")
    assert result.returncode == 2 and "--input-shape" in result.stderr


def test_check_with_inputs_needs_no_input_shape(tmp_path):
    model = randomize_bn(nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU()))
    src, onnx_path, inputs = tmp_path / "seq.pt", tmp_path / "seq.onnx", tmp_path / "x.npz"
    torch.save(model, src)
    assert main(["export", str(src), "--trust-pickle", "--input-shape", "1,3,8,8", "-o", str(onnx_path)]) == 0
    np.savez(inputs, x=np.random.default_rng(0).standard_normal((3, 3, 8, 8)).astype(np.float32))
    assert main(["check", str(src), str(onnx_path), "--trust-pickle", "--inputs", str(inputs)]) == 0
    assert main(["check", str(src), str(onnx_path), "--trust-pickle"]) == 2  # random inputs need a shape


def test_export_opset_and_output_suffix(trained_like_ckpt, tmp_path):
    out = tmp_path / "m17.onnx"
    assert main(["export", str(trained_like_ckpt), "-o", str(out), "--opset", "17"]) == 0
    assert {o.domain: o.version for o in onnx.load(str(out)).opset_import}[""] == 17
    assert main(["export", str(trained_like_ckpt), "-o", str(tmp_path / "m.pt")]) == 2  # not .onnx


@pytest.mark.slow
def test_dict_output_model_through_prune_merge_export_check(tmp_path):
    import zoo

    torch.manual_seed(0)
    model = zoo.DictSegNet().eval()
    with torch.no_grad():
        model.head.weight[:, :6] = 0.0
        model.aux.weight[:, :6] = 0.0
    src = tmp_path / "seg.pt"
    torch.save(model, src)
    shape = ["--trust-pickle", "--input-shape", "1,3,16,16"]
    for command in (["prune", src, "--round-to", "1", *shape], ["merge", tmp_path / "seg.pruned.pt", *shape],
                    ["export", tmp_path / "seg.pruned.merged.pt", "-o", tmp_path / "seg.onnx", *shape],
                    ["check", tmp_path / "seg.pruned.pt", tmp_path / "seg.onnx", *shape]):
        result = run_lit(*command)
        assert result.returncode == 0, (command, result.stderr)
    assert [o.name for o in onnx.load(str(tmp_path / "seg.onnx")).graph.output] == ["out", "aux"]
    assert "out" in result.stdout and "aux" in result.stdout and "match" in result.stdout
    pruned = torch.load(tmp_path / "seg.pruned.pt", weights_only=False)
    assert pruned.body[3].out_channels == 10


class DataDependent(torch.nn.Module):
    """Python control flow on a tensor's value: torch.export refuses it, TorchScript tracing records the
    branch the example takes."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)

    def forward(self, x):
        y = self.conv(x)
        return y * 2 if float(y.mean()) > -1e9 else y


def test_export_uses_the_torch_export_based_exporter_and_says_so(trained_like_ckpt, tmp_path, capsys):
    out = tmp_path / "exported" / "m.onnx"
    out.parent.mkdir()
    assert main(["export", str(trained_like_ckpt), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "exporter dynamo" in printed and "refused" not in printed
    assert main(["check", str(trained_like_ckpt), str(out)]) == 0
    assert [p.name for p in out.parent.iterdir()] == ["m.onnx"]  # one self-contained file, no stray .data


def test_export_falls_back_to_torchscript_where_torch_export_refuses(tmp_path, capsys):
    from lit.onnx.io import export

    model, x = DataDependent().eval(), torch.randn(1, 3, 8, 8)
    names = export(model, x, tmp_path / "d.onnx")
    assert names == ["output"] and names.exporter == "torchscript" and names.fallback_reason
    session = ort_session(tmp_path / "d.onnx")
    (y,) = session.run(None, {"input": x.numpy()})
    with torch.no_grad():
        np.testing.assert_allclose(y, model(x).numpy(), rtol=1e-5, atol=1e-5)


class _Residual(nn.Module):
    def __init__(self):
        super().__init__()
        self.stem = nn.Conv2d(3, 8, 3, padding=1)
        self.conv1, self.bn1 = nn.Conv2d(8, 8, 3, padding=1, bias=False), nn.BatchNorm2d(8)
        self.conv2, self.bn2 = nn.Conv2d(8, 8, 3, padding=1, bias=False), nn.BatchNorm2d(8)
        self.head = nn.Conv2d(8, 2, 1)

    def forward(self, x):
        x = torch.relu(self.stem(x))
        return self.head(torch.relu(x + self.bn2(self.conv2(torch.relu(self.bn1(self.conv1(x)))))))


def test_a_branch_with_every_channel_unused_is_exported_as_a_constant(tmp_path):
    """issue 40, depth: the branch's inner channels are all unused (BatchNorm's scale and shift zero, as sparsity
    training leaves them), so the prune keeps one as a stub its reader reads as zeros (``PrunePlan.silent``: a
    layer cannot be 0 wide), proved against the masked original; `lit export` then computes the branch no more
    (its bias, bn2's shift, is added to the skip) and the file passes `lit check` against the pruned model."""
    import lit
    from lit.onnx.io import export_deployed

    torch.manual_seed(0)
    model = _Residual().eval()
    randomize_bn(model)
    with torch.no_grad():
        model.bn1.weight.zero_()
        model.bn1.bias.zero_()
    x = torch.randn(1, 3, 12, 12)
    result = lit.prune(model, x, threshold=0.05, round_to=8)
    assert (result.model.conv1.out_channels, result.plan.silent) == (1, {"conv2": [0]})
    assert not result.model.conv2.weight.any() and result.self_check_error == 0.0
    with torch.no_grad():
        assert torch.allclose(result.model(x), model(x), atol=1e-5)  # its channels were constant zeros
    path = tmp_path / "slim.onnx"
    _, exported = export_deployed(result.model, x, path)
    assert exported.constant_branches == 1 and exported.rewrites_note == "; 1 constant branch dropped"
    assert [n.op_type for n in onnx.load(str(path)).graph.node].count("Conv") == 2  # stem and head
    comparisons = lit.check_onnx(result.model, path, torch.randn(3, 3, 12, 12))
    assert all(c.passed for c in comparisons)
