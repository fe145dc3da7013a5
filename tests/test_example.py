"""The pose example: deterministic synthetic data, the thesis' joint extraction and PCKh, and the
whole pipeline in --quick mode on the bundled model."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from examples.evaluate import extract_joints, normalized_errors, pckh  # noqa: E402
from examples.synthetic_pose import heatmaps, render  # noqa: E402

BUNDLED = ROOT / "lit" / "data" / "example_shg.pt"


def test_synthetic_samples_are_seeded_and_normalized():
    a, b, c = render(3, seed=5), render(3, seed=5), render(3, seed=6)
    np.testing.assert_array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image)
    assert a.image.shape == (2, 128, 128) and a.heatmaps.shape == (8, 32, 32)
    assert a.image.min() >= 0.0 and a.image.max() <= 1.0
    for j, (x, y) in enumerate(a.joints / 4):  # each label peaks where its joint is
        if 0 <= x < 32 and 0 <= y < 32:
            peak_y, peak_x = np.unravel_index(a.heatmaps[j].argmax(), a.heatmaps[j].shape)
            assert abs(peak_x + 0.5 - x) <= 1 and abs(peak_y + 0.5 - y) <= 1


def test_blob_size_shrinks_with_distance():
    near = heatmaps(np.array([[64.0, 64.0]]), np.array([1.2]), 128)
    far = heatmaps(np.array([[64.0, 64.0]]), np.array([3.2]), 128)
    assert (near > 0.5).sum() > (far > 0.5).sum()


def test_joint_extraction_and_pckh():
    truth = np.array([[[40.0, 20.0], [40.0, 40.0], [20.0, 44.0], [60.0, 44.0],
                       [16.0, 70.0], [64.0, 70.0], [14.0, 90.0], [66.0, 92.0]]])
    maps = heatmaps(truth[0], np.full(8, 2.0), 128)[None]
    maps[0, 7] = 0.0  # the left hand is not visible
    found = extract_joints(maps) * 4
    np.testing.assert_allclose(found[0, :7], truth[0, :7], atol=0.6)
    assert np.isnan(found[0, 7]).all()
    errors = normalized_errors(found, truth)
    assert np.isinf(errors[0, 7])
    s = pckh(errors, 0.5)
    assert s[:7].tolist() == [100.0] * 7 and s[7] == 0.0


@pytest.mark.skipif(not BUNDLED.exists(), reason="the bundled example model is built by examples/train_shg.py")
@pytest.mark.slow
def test_pipeline_quick(tmp_path):
    out = tmp_path / "results.json"
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "pipeline.py"), "--quick", "--json", str(out)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "quick: mechanics OK" in result.stdout
    doc = json.loads(out.read_text())
    assert set(doc) == {"original", "pruned", "finetuned", "merged", "check"}
    for stage in ("original", "pruned", "finetuned", "merged"):
        assert set(doc[stage]) == {"params", "macs", "pckh@0.5", "median_error", "ort_ms", "ort_ms_1thread"}
    assert set(doc["check"]) == {"max_rel_err"} and doc["check"]["max_rel_err"] < 1e-4
    assert doc["pruned"]["params"] < doc["original"]["params"]


def test_train_shg_uses_the_librarys_schedule():
    """examples/train_shg.py --target-macs: the library's schedule, a few steps on a small SHG."""
    import torch

    import lit
    from lit.models.hourglass import StackedHourglass

    from examples.train_shg import train
    from helpers import SMALL_SHG

    torch.manual_seed(0)
    model = StackedHourglass(**SMALL_SHG)
    log = train(model, steps=12, batch_size=2, size=64, target_macs=0.5, log_every=4)
    assert log["steps"] == 12 and "target 50%" in log["sparsity"]
    result = lit.prune(model, torch.randn(1, 2, 64, 64), threshold=1e-9, round_to=1)
    assert result.macs_after <= 0.52 * result.macs_before and result.max_output_change < 1e-5
    with pytest.raises(ValueError, match="give steps"):
        train(StackedHourglass(**SMALL_SHG), minutes=0.1, target_macs=0.5, size=64)
