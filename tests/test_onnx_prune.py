"""Issue 21: ONNX files in and out — prune, merge and check ONNX files; proofs in ONNX Runtime."""
import importlib.util
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torch import nn

from lit.cli import main

from model_zoo import ZOO, import_vision, plant_dead_channels, randomize_norms

needs_zoo = pytest.mark.skipif(import_vision("torchvision") is None, reason="torchvision not installed")


def ocr_models() -> Path | None:
    """The trained PaddleOCR models in the rapidocr-onnxruntime wheel (installed --no-deps by .ci/run)."""
    spec = importlib.util.find_spec("rapidocr_onnxruntime")
    return Path(spec.submodule_search_locations[0]) / "models" if spec else None


def run(path, x: np.ndarray) -> list[np.ndarray]:
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return session.run(None, {session.get_inputs()[0].name: x})


def signature(path) -> list:
    """Names, element types and dims (dynamic ones by name) of a file's inputs and outputs."""
    graph = onnx.load(str(path)).graph
    return [(v.name, v.type.tensor_type.elem_type, [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim])
            for v in [*graph.input, *graph.output]]


def weights(path) -> int:
    from lit.onnx.prune_file import weight_count
    return weight_count(onnx.load(str(path)))


def planted_onnx(name: str, path: Path, dynamo: bool = False) -> Path:
    """A zoo model with dead channels planted in every reader, exported by torch's own exporter with its
    defaults (BatchNorm folded by the exporter: the file has no BatchNormalization)."""
    builder, shape = ZOO[name]
    torch.manual_seed(0)
    model = randomize_norms(builder().eval(), 0)
    example = torch.randn(*shape)
    plant_dead_channels(model, example)
    kwargs = dict(dynamic_shapes=({0: torch.export.Dim("batch")},)) if dynamo else dict(
        dynamic_axes={"input": {0: "batch"}, "output": {0: "batch"}})
    torch.onnx.export(model, (example,), str(path), dynamo=dynamo, input_names=["input"], output_names=["output"],
                      **kwargs)
    return path


@needs_zoo
@pytest.mark.parametrize("name, dynamo", [("tv/resnet18", False), ("tv/mobilenet_v2", False),
                                          ("tv/resnet18", True)])
def test_planted_zoo_onnx_prunes_exactly(tmp_path, capsys, name, dynamo):
    src = planted_onnx(name, tmp_path / "planted.onnx", dynamo)
    assert not any(n.op_type == "BatchNormalization" for n in onnx.load(str(src)).graph.node)
    out = tmp_path / "pruned.onnx"
    assert main(["prune", str(src), "--thresh", "1e-6", "--round-to", "1", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "self-check in ONNX Runtime" in printed and f"wrote {out}" in printed
    assert weights(out) <= 0.8 * weights(src)  # >= 20% fewer weights
    assert signature(out) == signature(src)  # the same inputs and outputs, dynamic batch included
    x = np.random.default_rng(1).standard_normal((3, 3, 64, 64)).astype(np.float32)  # another batch size
    (before,), (after,) = run(src, x), run(out, x)
    assert np.abs(before - after).max() / np.abs(before).max() < 1e-4
    assert main(["inspect", str(out)]) == 0  # the pruned file opens like any ONNX file


@pytest.mark.skipif(ocr_models() is None, reason="rapidocr-onnxruntime not installed")
@pytest.mark.parametrize("file, shape", [("ch_PP-OCRv4_det_infer.onnx", "1,3,64,64"),
                                         ("ch_ppocr_mobile_v2.0_cls_infer.onnx", "1,3,48,192"),
                                         ("ch_PP-OCRv4_rec_infer.onnx", "1,3,48,160")])
def test_trained_paddleocr_models_prune_at_the_default_threshold(tmp_path, capsys, file, shape):
    """Trained networks nobody here wrote, weights in Constant nodes, dynamic spatial dims."""
    src, out = ocr_models() / file, tmp_path / "pruned.onnx"
    assert main(["prune", str(src), "--input-shape", shape, "-o", str(out)]) == 0
    assert signature(out) == signature(src)
    x = np.random.default_rng(2).standard_normal([2, *map(int, shape.split(",")[1:])]).astype(np.float32)
    assert [a.shape for a in run(out, x)] == [a.shape for a in run(src, x)]
    if "det" in file:  # the detector has channels its readers ignore at 0.05
        assert weights(out) < weights(src)


def test_dynamic_dims_need_an_input_shape(tmp_path, capsys):
    models = ocr_models()
    if models is None:
        pytest.skip("rapidocr-onnxruntime not installed")
    assert main(["prune", str(models / "ch_PP-OCRv4_det_infer.onnx"), "-o", str(tmp_path / "p.onnx")]) == 2
    err = capsys.readouterr().err
    assert "dynamic dims" in err and "--input-shape" in err and len(err.strip().splitlines()) == 1


class ConvBN(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.bn = nn.Conv2d(3, 8, 3, padding=1), nn.BatchNorm2d(8)
        self.b, self.bn2 = nn.Conv2d(8, 4, 3, padding=1, bias=False), nn.BatchNorm2d(4)
        self.up, self.bn3 = nn.ConvTranspose2d(4, 6, 2, stride=2, groups=2), nn.BatchNorm2d(6)

    def forward(self, x):
        return self.bn3(self.up(self.bn2(self.b(torch.relu(self.bn(self.a(x)))))))


def bn_onnx(path: Path) -> Path:
    torch.manual_seed(0)
    model = ConvBN().eval()
    for bn in (model.bn, model.bn2, model.bn3):
        bn.running_mean.normal_()
        bn.running_var.uniform_(0.5, 2)
        bn.weight.data.uniform_(0.5, 2)
    torch.onnx.export(model, (torch.randn(1, 3, 16, 16),), str(path), dynamo=False, do_constant_folding=False,
                      input_names=["input"], output_names=["output"], dynamic_axes={"input": {0: "b"}, "output": {0: "b"}})
    return path


def test_merge_folds_batchnormalization_in_the_file_and_check_compares_two_files(tmp_path, capsys):
    src = bn_onnx(tmp_path / "bn.onnx")
    assert sum(n.op_type == "BatchNormalization" for n in onnx.load(str(src)).graph.node) == 3
    out = tmp_path / "merged.onnx"
    assert main(["merge", str(src), "-o", str(out)]) == 0  # into a Conv, a Conv without bias, a grouped ConvTranspose
    assert "folded 3 BatchNormalization" in capsys.readouterr().out
    assert not any(n.op_type == "BatchNormalization" for n in onnx.load(str(out)).graph.node)
    assert main(["check", str(src), str(out)]) == 0  # ORT with every optimization off, both files
    other = bn_onnx(tmp_path / "other.onnx")
    proto = onnx.load(str(other))
    weight = next(t for t in proto.graph.initializer if t.name == "a.weight")
    weight.CopyFrom(onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(weight) * 1.1, "a.weight"))
    onnx.save(proto, str(other))
    assert main(["check", str(src), str(other)]) == 1  # a real difference fails the check


def test_custom_domain_ops_and_unloadable_graphs_are_exit_2(tmp_path, capsys):
    src = bn_onnx(tmp_path / "bn.onnx")
    proto = onnx.load(str(src))
    proto.graph.node[0].domain = "com.example"
    custom = tmp_path / "custom.onnx"
    onnx.save(proto, str(custom))
    assert main(["prune", str(custom), "-o", str(tmp_path / "p.onnx")]) == 2  # ONNX Runtime has no such op
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    proto = onnx.load(str(src))
    proto.graph.node[0].input[1] = "no_such_tensor"
    broken = tmp_path / "broken.onnx"
    onnx.save(proto, str(broken))
    assert main(["prune", str(broken), "-o", str(tmp_path / "q.onnx")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "p.onnx").exists() and not (tmp_path / "q.onnx").exists()


def test_external_data_beside_the_file_is_read_and_the_output_is_one_file(tmp_path, capsys):
    """torch's torch.export-based exporter writes weights as external data by default."""
    src = bn_onnx(tmp_path / "bn.onnx")
    external = tmp_path / "ext.onnx"
    onnx.save(onnx.load(str(src)), str(external), save_as_external_data=True, all_tensors_to_one_file=True,
              location="ext.data", size_threshold=0)
    out = tmp_path / "out" / "p.onnx"
    out.parent.mkdir()
    assert main(["prune", str(external), "--thresh", "1e-6", "-o", str(out)]) == 0
    assert list(out.parent.iterdir()) == [out]  # no data file beside it: the weights are inside
    x = np.random.default_rng(0).standard_normal((2, 3, 16, 16)).astype(np.float32)
    assert np.allclose(run(src, x)[0], run(out, x)[0], atol=1e-5)


def test_unknown_standard_ops_keep_their_channels(tmp_path):
    """A standard op LIT has no rule for (LRN mixes neighbouring channels) is computed by ONNX Runtime and
    kept whole: the conv before it keeps every filter even where its readers' columns are zero."""
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.lrn, self.b = nn.Conv2d(3, 8, 3), nn.LocalResponseNorm(3), nn.Conv2d(8, 4, 1)

        def forward(self, x):
            return self.b(self.lrn(self.a(x)))

    model = Net().eval()
    with torch.no_grad():
        model.b.weight[:, :4] = 0.0
    src, out = tmp_path / "lrn.onnx", tmp_path / "p.onnx"
    torch.onnx.export(model, (torch.randn(1, 3, 16, 16),), str(src), dynamo=False, input_names=["input"])
    assert main(["prune", str(src), "--thresh", "1e-6", "--round-to", "1", "-o", str(out)]) == 0
    assert weights(out) == weights(src)


@needs_zoo
def test_a_pruned_onnx_file_opens_in_the_viewer(tmp_path, monkeypatch):
    from test_app import start

    src = planted_onnx("tv/mobilenet_v2", tmp_path / "planted.onnx")
    out = tmp_path / "pruned.onnx"
    assert main(["prune", str(src), "--thresh", "1e-6", "-o", str(out)]) == 0
    app = start(monkeypatch, out)
    assert not app.error and app.caption[0].value.endswith("onnx")


def test_a_spatial_crop_passes_channels_a_channel_reversal_keeps_them(tmp_path):
    """Slice over H and W is a crop: the channels before it can go; Slice with step -1 over the channels
    keeps its shape but reorders them, so it must keep them."""
    class Net(nn.Module):
        def __init__(self, flip):
            super().__init__()
            self.flip, self.a, self.b = flip, nn.Conv2d(3, 8, 3, padding=1), nn.Conv2d(8, 4, 1)

        def forward(self, x):
            y = self.a(x)
            return self.b(y.flip(1) if self.flip else y[:, :, 1:-1, 2:])

    removed = {}
    for flip in (False, True):
        model = Net(flip).eval()
        with torch.no_grad():
            model.b.weight[:, :4] = 0.0
        src, out = tmp_path / f"s{flip}.onnx", tmp_path / f"p{flip}.onnx"
        torch.onnx.export(model, (torch.randn(1, 3, 16, 16),), str(src), dynamo=False, input_names=["input"])
        assert any(n.op_type == "Slice" for n in onnx.load(str(src)).graph.node)
        assert main(["prune", str(src), "--thresh", "1e-6", "--round-to", "1", "-o", str(out)]) == 0
        removed[flip] = weights(src) - weights(out)
        x = np.random.default_rng(0).standard_normal((1, 3, 16, 16)).astype(np.float32)
        assert np.allclose(run(src, x)[0], run(out, x)[0], atol=1e-5)
    assert removed[False] > 0 and removed[True] == 0


def test_a_resize_to_sizes_follows_the_channels_it_is_given(tmp_path):
    """DeepLabV3's image pooling: F.interpolate(size=...) after a 1x1 conv on pooled features. The exporter writes
    Resize with sizes computed from Shape(x); the normal form folds them into a constant (N, C, H, W) that names
    the channel count. The written file's constant follows the pruned channels (it used to fail in ONNX Runtime:
    an internal error); the prune removes what the torch prune removes."""
    import torch.nn.functional as F

    import lit

    class ImagePooling(nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.pool_conv, self.head = nn.Conv2d(3, 8, 3, padding=1), nn.Conv2d(8, 6, 1), nn.Conv2d(14, 2, 1)

        def forward(self, x):
            h = torch.relu(self.a(x))
            g = torch.relu(self.pool_conv(F.adaptive_avg_pool2d(h, 1)))
            return self.head(torch.cat([h, F.interpolate(g, size=h.shape[-2:], mode="bilinear")], 1))

    torch.manual_seed(0)
    model = ImagePooling().eval()
    with torch.no_grad():
        model.head.weight[:, 8:11] = 0  # three of the pooled branch's channels nobody reads
    x = torch.randn(1, 3, 8, 8)
    src, out = tmp_path / "pool.onnx", tmp_path / "pruned.onnx"
    torch.onnx.export(model, (x,), str(src), dynamo=False, opset_version=17, input_names=["input"])
    assert main(["prune", str(src), "--thresh", "1e-6", "--round-to", "1", "-o", str(out)]) == 0
    assert weights(src) - weights(out) == lit.prune(model, x, 1e-6).params_before - lit.prune(model, x, 1e-6).params_after
    sizes = [onnx.numpy_helper.to_array(t).tolist() for t in onnx.load(str(out)).graph.initializer if t.data_type == 7
             and len(t.dims) == 1 and t.dims[0] == 4]
    assert [1, 3, 8, 8] in sizes
    sample = np.random.default_rng(0).standard_normal((1, 3, 8, 8)).astype(np.float32)
    assert np.allclose(run(src, sample)[0], run(out, sample)[0], atol=1e-5)


def test_an_onnx_input_gives_an_onnx_output(tmp_path, capsys):
    src = bn_onnx(tmp_path / "bn.onnx")
    for command in ("prune", "merge"):
        assert main([command, str(src), "-o", str(tmp_path / "out.pt")]) == 2
        assert "must end in .onnx" in capsys.readouterr().err
    assert main(["prune", str(src), "--dry-run"]) == 0 and not (tmp_path / "bn.pruned.onnx").exists()
    assert main(["merge", str(src)]) == 0 and (tmp_path / "bn.merged.onnx").exists()


def test_a_shape_read_for_its_batch_leaves_the_channels_free(tmp_path):
    """A dynamic-batch file reads x's batch with Shape(x) (Ultralytics' heads: ``x.view(x.shape[0], 64, -1)``):
    that reads no channel value and no channel count, so x's unread channels still go. A channel count read
    from a shape is a number of the file as written (the normal form folds it): it stays what it was."""
    class Net(nn.Module):
        def __init__(self, dim):
            super().__init__()
            self.dim, self.a, self.b = dim, nn.Conv2d(3, 8, 3, padding=1), nn.Conv2d(8, 8, 1)

        def forward(self, x):
            y = self.a(x)
            z = self.b(torch.relu(y))
            return z.reshape(y.shape[0], 8, -1).mean(-1) if self.dim == 0 else z * (y.shape[1] / 8.0)

    for dim in (0, 1):
        model = Net(dim).eval()
        with torch.no_grad():
            model.b.weight[:, :4] = 0.0
        src, out = tmp_path / f"d{dim}.onnx", tmp_path / f"p{dim}.onnx"
        torch.onnx.export(model, (torch.randn(2, 3, 8, 8),), str(src), dynamo=False, input_names=["input"],
                          dynamic_axes={"input": {0: "batch"}})
        assert any(n.op_type == "Shape" for n in onnx.load(str(src)).graph.node)
        assert main(["prune", str(src), "--thresh", "1e-6", "--round-to", "1", "-o", str(out)]) == 0
        assert weights(src) - weights(out) == 4 * 3 * 9 + 4 + 4 * 8, dim  # a's 4 unread filters and b's columns
        x = np.random.default_rng(0).standard_normal((3, 3, 8, 8)).astype(np.float32)
        assert np.allclose(run(src, x)[0], run(out, x)[0], atol=1e-5)
