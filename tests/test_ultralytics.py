"""Ultralytics YOLO as its users hold it (issue 26): the model objects pruned as given, the checkpoint files
Ultralytics' own trainer writes pruned by ``lit prune``, and the result handed back to Ultralytics (load,
predict, export, train). Ultralytics is AGPL-3.0: a test extra (``.[yolo]``), never a LIT dependency."""
import shutil

import numpy as np
import pytest
import torch

import lit
from lit.onnx.runtime import ort_session

import yolo_models
from helpers import run_lit

pytestmark = pytest.mark.skipif(not yolo_models.available(), reason="needs ultralytics (pip install -e '.[yolo]')")


@pytest.mark.parametrize("name", ["yolov8n.yaml", "yolo11n.yaml", "yolov8n-seg.yaml", "yolov8n-pose.yaml",
                                  "yolov8n-cls.yaml"])
def test_ultralytics_models_prune_as_given_through_their_channel_splits(name):
    model = yolo_models.build(name)
    shape = yolo_models.input_shape(name, 128)
    planted = yolo_models.plant(model, shape)
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(1))
    result = lit.prune(model, x, threshold=1e-6)
    assert type(result.model) is type(model)
    assert result.max_output_change < 1e-5
    total, removed = yolo_models.planted_removed(planted, result.plan.keep)
    assert removed > total / 2
    reasons = " ".join(g.frozen or "" for g in result.plan.groups)
    assert "could not be traced" not in reasons and "chunk along channels" not in reasons


def trained_checkpoint(tmp_path, data):
    """A yolov8n checkpoint as Ultralytics' own trainer writes it (one short epoch on the synthetic set)."""
    from ultralytics import YOLO

    with yolo_models.quiet(), yolo_models.pure_torch_nms():
        YOLO("yolov8n.yaml").train(data=str(data), epochs=1, imgsz=64, batch=4, workers=0, device="cpu",
                                   project=str(tmp_path / "runs"), name="dense", exist_ok=True, plots=False,
                                   amp=False, verbose=False)
    return tmp_path / "runs" / "dense" / "weights" / "last.pt"


@pytest.mark.slow
def test_a_pruned_ultralytics_checkpoint_goes_back_into_ultralytics(tmp_path):
    from ultralytics import YOLO
    from ultralytics.models.yolo.detect import DetectionTrainer

    data = yolo_models.write_dataset(tmp_path / "data")
    source = trained_checkpoint(tmp_path, data)
    checkpoint = torch.load(source, weights_only=False)
    module_key = "ema" if checkpoint.get("ema") is not None else "model"
    model = checkpoint[module_key].float().eval()
    planted = yolo_models.plant(model, (1, 3, 64, 64))  # dead channels in the weights Ultralytics trained
    checkpoint[module_key] = model.half()
    planted_file = tmp_path / "planted.pt"
    torch.save(checkpoint, planted_file)

    slim = tmp_path / "slim.pt"
    done = run_lit("prune", planted_file, "--trust-pickle", "--input-shape", "1,3,64,64", "--thresh", "1e-6",
                   "--round-to", "1", "-o", slim)
    assert done.returncode == 0, done.stderr
    written = torch.load(slim, weights_only=False)
    assert set(written) == set(checkpoint) and written["train_args"] == checkpoint["train_args"]
    assert written[module_key].model[0].conv.weight.dtype == torch.float16

    with yolo_models.quiet(), yolo_models.pure_torch_nms():
        original, pruned = YOLO(str(planted_file)), YOLO(str(slim))
        assert type(pruned.model) is type(original.model)
        params = [sum(p.numel() for p in m.model.parameters()) for m in (original, pruned)]
        assert params[1] < params[0] and planted
        image = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
        boxes = [m.predict(image, imgsz=64, conf=0.001, verbose=False)[0].boxes.data for m in (original, pruned)]
        assert len(boxes[0]) > 0 and boxes[0].shape == boxes[1].shape
        torch.testing.assert_close(boxes[1], boxes[0], atol=1e-2, rtol=1e-3)  # float16 weights, fused on load

        exported = YOLO(str(slim)).export(format="onnx", imgsz=64, simplify=False, verbose=False)
        x = torch.rand(1, 3, 64, 64)
        with torch.no_grad():
            reference = original.model.float()(x)[0].numpy()
        onnx_output = ort_session(exported).run(None, {"images": x.numpy()})[0]
        np.testing.assert_allclose(onnx_output, reference, atol=1e-3 * np.abs(reference).max())

        class SlimTrainer(DetectionTrainer):  # README: the trainer that fine-tunes the model it is given
            def get_model(self, cfg=None, weights=None, verbose=True):
                return weights

        shapes = [p.shape for p in pruned.model.parameters()]
        tuned = YOLO(str(slim))
        tuned.train(data=str(data), epochs=1, imgsz=64, batch=4, workers=0, device="cpu", trainer=SlimTrainer,
                    project=str(tmp_path / "runs"), name="slim", exist_ok=True, plots=False, amp=False,
                    verbose=False)
        best = YOLO(str(tmp_path / "runs" / "slim" / "weights" / "last.pt"))
        assert [p.shape for p in best.model.parameters()] == shapes
    shutil.rmtree(tmp_path / "runs", ignore_errors=True)


@pytest.mark.slow
def test_sparsity_inside_ultralytics_training_leaves_exact_zeros_in_the_checkpoint_it_saves(tmp_path):
    """issue 29: `yolo train` with LIT's callbacks; the checkpoint Ultralytics writes (its EMA copy of the
    weights) prunes to the budget with no output change, by the README's command (issue 40: at the rounding the
    training recorded in that copy)."""
    import json

    from ultralytics import YOLO

    data = yolo_models.write_dataset(tmp_path / "data", images=16)
    callbacks = lit.sparsity.ultralytics_callbacks(target_macs=0.5)
    with yolo_models.quiet(), yolo_models.pure_torch_nms():
        model = YOLO("yolov8n.yaml")
        for event, callback in callbacks.items():
            model.add_callback(event, callback)
        model.train(data=str(data), epochs=3, imgsz=64, batch=4, nbs=4, workers=0, device="cpu",
                    project=str(tmp_path / "runs"), name="sparse", exist_ok=True, plots=False, amp=False,
                    verbose=False)
    summary = callbacks["on_train_end"].sparsity.summary()
    assert summary.steps > 0 and summary.macs_if_pruned <= 0.5 * summary.macs_before * 1.01
    best = tmp_path / "runs" / "sparse" / "weights" / "best.pt"
    report = tmp_path / "prune.json"
    done = run_lit("prune", best, "--trust-pickle", "--input-shape", "1,3,64,64", "--thresh", "1e-9",
                   "-o", tmp_path / "slim.pt", "--json", report)  # no --round-to: the one training recorded (issue 40)
    assert done.returncode == 0, done.stderr
    assert "round-to 1: what the sparsity training toward 50% of the MACs planned with" in done.stdout
    result = json.loads(report.read_text())
    assert result["macs_after"] <= 0.5 * result["macs_before"] * 1.01
    assert result["max_output_change"] < 1e-5
