"""Load time vs analysis time, and peak memory vs file size, for `lit inspect`.

    python bench/inspect_bench.py

Goal (issue 2): analysis adds at most 50% to the load time; peak memory stays within 1.5x the file.
"""
from __future__ import annotations

import gc
import tempfile
import time
from pathlib import Path

import torch
from torch import nn

from lit.cost.inspection import analyze
from lit.formats.checkpoint import save_model_checkpoint
from lit.formats.registry import load
from lit.models.hourglass import StackedHourglass


def rss_peak_reset() -> int:
    Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
    return _status("VmHWM")


def _status(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    raise KeyError(key)


def measure(path: Path, repeats: int = 7) -> dict:
    loads, analyses, peaks = [], [], []
    for _ in range(repeats):
        gc.collect()
        base = rss_peak_reset()
        t0 = time.perf_counter()
        model = load(path)
        layers = model.layers()
        t1 = time.perf_counter()
        analyze(layers)
        t2 = time.perf_counter()
        peaks.append(_status("VmHWM") - base)
        loads.append(t1 - t0)
        analyses.append(t2 - t1)
        del model, layers
    size = path.stat().st_size
    load_s, analysis_s, peak = min(loads), min(analyses), max(peaks)  # best times, worst memory
    return dict(file_mb=size / 2**20, load_s=load_s, analysis_s=analysis_s,
                analysis_over_load=analysis_s / load_s, peak_over_file=peak / size)


def wide_network() -> nn.Module:
    """Four 3x3 convs of 1792 channels (~115M weights, ~440 MB)."""
    return nn.Sequential(*[nn.Conv2d(1792, 1792, 3, bias=False) for _ in range(4)])


def main() -> None:
    torch.manual_seed(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        shg = Path(tmp) / "shg.pt"
        save_model_checkpoint(StackedHourglass(), shg, (1, 2, 256, 256))
        rows.append(("default SHG (LIT checkpoint)", measure(shg)))
        wide = Path(tmp) / "wide.pt"
        net = wide_network()
        weights = sum(p.numel() for p in net.parameters())
        torch.save(net.state_dict(), wide)
        del net
        rows.append((f"wide CNN, {weights / 1e6:.0f}M conv weights (state_dict)", measure(wide)))
    print(f"{'model':48} {'file MB':>8} {'load s':>8} {'analyze s':>10} {'analyze/load':>13} {'peak/file':>10}")
    for name, r in rows:
        print(f"{name:48} {r['file_mb']:8.1f} {r['load_s']:8.3f} {r['analysis_s']:10.3f} "
              f"{r['analysis_over_load']:13.2f} {r['peak_over_file']:10.2f}")


if __name__ == "__main__":
    main()
