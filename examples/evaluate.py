"""Pose accuracy as in the thesis: joint extraction (figure 7.6) and PCKh S_p (§3.3).

    python examples/evaluate.py MODEL.pt [--samples 400] [--plot curves.png]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from examples.synthetic_pose import JOINTS, batch  # noqa: E402

ABSOLUTE_THRESHOLD = 75 / 255  # T_a of figure 7.6, for heatmaps in [0, 1] instead of [0, 255]
RELATIVE_THRESHOLD = 0.75  # T_r
VALIDATION_SEED = 1_000_003  # never used for training


def extract_joints(heatmaps: np.ndarray) -> np.ndarray:
    """Figure 7.6 for (N, J, H, W) heatmaps: (N, J, 2) centre-of-mass locations in heatmap pixels, NaN if absent."""
    n, j, h, w = heatmaps.shape
    maps = heatmaps.reshape(n * j, h * w)
    peaks = maps.max(axis=1)
    kept = np.where(maps >= ABSOLUTE_THRESHOLD, maps, 0.0)  # remove activations < T_a
    normalized = kept / np.where(peaks > 0, peaks, 1.0)[:, None]  # normalize to [0, 1]
    weights = np.where(normalized >= RELATIVE_THRESHOLD, normalized, 0.0)  # remove < T_r
    total = weights.sum(axis=1)
    ys, xs = np.divmod(np.arange(h * w), w)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = (weights * (xs + 0.5)).sum(axis=1) / total
        cy = (weights * (ys + 0.5)).sum(axis=1) / total
    absent = (peaks < ABSOLUTE_THRESHOLD) | (total == 0)
    cx[absent], cy[absent] = np.nan, np.nan
    return np.stack([cx, cy], axis=1).reshape(n, j, 2)


def normalized_errors(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, J) distance / head length (head-neck distance); a missing joint counts as an infinite error."""
    head_length = np.linalg.norm(truth[:, 0] - truth[:, 1], axis=1, keepdims=True)
    error = np.linalg.norm(predicted - truth, axis=2) / head_length
    return np.where(np.isnan(error), np.inf, error)


def pckh(errors: np.ndarray, p: float) -> np.ndarray:
    """S_p per joint, in percent."""
    return 100.0 * (errors <= p).mean(axis=0)


def evaluate(model: torch.nn.Module, samples: int = 400, size: int = 128, seed: int = VALIDATION_SEED,
             batch_size: int = 50) -> dict:
    model.eval()
    predicted, truth = [], []
    with torch.no_grad():
        for start in range(0, samples, batch_size):
            count = min(batch_size, samples - start)
            images, _, joints = batch(count, seed + start, size)
            out = model(images)
            scale = size / out.shape[-1]
            predicted.append(extract_joints(out.numpy()) * scale)
            truth.append(joints.numpy())
    errors = normalized_errors(np.concatenate(predicted), np.concatenate(truth))
    per_joint_s05 = pckh(errors, 0.5)
    medians = np.median(errors, axis=0)
    return {
        "errors": errors,
        "pckh@0.5": float(per_joint_s05.mean()),
        "median_error": float(np.median(errors)),
        "per_joint": {name: {"pckh@0.5": float(s), "median_error": float(m)}
                      for name, s, m in zip(JOINTS, per_joint_s05, medians)},
    }


def plot_curves(errors: np.ndarray, path: Path, title: str = "") -> None:
    """Per-joint S_p for p in [0, 1] with the median error marked, like figure 3.5."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = np.linspace(0, 1, 101)
    fig, ax = plt.subplots(figsize=(7, 4.5), layout="constrained")
    for j, name in enumerate(JOINTS):
        curve = [(errors[:, j] <= v).mean() * 100 for v in p]
        line, = ax.plot(p, curve, label=name)
        median = np.median(errors[:, j])
        if np.isfinite(median) and median <= 1:
            ax.plot([median], [50], "o", color=line.get_color())
    ax.plot(p, [(errors <= v).mean() * 100 for v in p], "k--", lw=2, label="average")
    ax.set_xlabel("p (fraction of head length)")
    ax.set_ylabel("S_p = PCKh(p) [%]")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(fontsize=8, ncol=2)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def print_table(result: dict) -> None:
    print(f"{'joint':12} {'S_0.5 %':>8} {'median err':>11}")
    for name, r in result["per_joint"].items():
        print(f"{name:12} {r['pckh@0.5']:8.1f} {r['median_error']:11.3f}")
    print(f"{'average':12} {result['pckh@0.5']:8.1f} {result['median_error']:11.3f}")


def main() -> None:
    from lit.formats.registry import load

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--samples", type=int, default=400)
    parser.add_argument("--plot", type=Path, default=None, help="PNG with per-joint S_p curves")
    parser.add_argument("--trust-pickle", action="store_true")
    args = parser.parse_args()
    loaded = load(args.model, args.trust_pickle)
    size = loaded.input_shape[-1] if loaded.input_shape else 128
    result = evaluate(loaded.module, args.samples, size)
    print_table(result)
    if args.plot:
        plot_curves(result["errors"], args.plot, args.model.name)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
