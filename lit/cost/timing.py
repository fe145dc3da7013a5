"""One timing helper for every figure LIT prints: blocks of back-to-back runs, alternating between the
candidates, in a named regime (``lit.onnx.runtime.Regime``: hot or nospin).

Timed run by run in turn, two ONNX Runtime sessions disturb each other through their thread pools (a 6 ms
model read 14 ms after the other's spinning threads); in blocks, each candidate's runs follow each other as
in deployment, and alternating the blocks spreads the machine's drift over all of them alike.
"""
from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

from lit.onnx.runtime import HOT, Regime

BLOCK = 10  # runs per block


def in_blocks(openers: dict[str, Callable[[], Callable[[], object]]], repeats: int,
              block: int = BLOCK) -> dict[str, float]:
    """The one timing loop: median seconds per call of each candidate, ``repeats`` calls each, in blocks of
    ``block`` back-to-back calls, the blocks alternating between the candidates. Each block calls what its
    candidate's opener gives it and drops it afterwards (a session can live for its block only)."""
    times: dict[str, list[float]] = {name: [] for name in openers}
    block = max(1, min(block, repeats))
    for _ in range(max(1, -(-repeats // block))):
        for name, opener in openers.items():
            fn = opener()
            for _ in range(block):
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
            del fn
    return {name: statistics.median(ts) for name, ts in times.items()}


def blocked(fns: dict[str, Callable[[], object]], repeats: int, block: int = BLOCK) -> dict[str, float]:
    """``in_blocks`` for functions that stay alive (models, open sessions): one block each first as warm-up."""
    for fn in fns.values():
        for _ in range(max(1, min(block, repeats))):
            fn()
    return in_blocks({name: (lambda fn=fn: fn) for name, fn in fns.items()}, repeats, block)


def machine() -> str:
    """The CPU and runtime a time was measured on."""
    import onnxruntime as ort

    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, ONNX Runtime {ort.__version__} CPU"


@dataclass(frozen=True)
class Timing:
    """How a time was measured, in words a reader can reproduce."""

    regime: Regime
    threads: int
    batch: int
    repeats: int
    block: int = BLOCK

    def conditions(self) -> str:
        """Everything but the regime: threads, batch, runs, blocks, machine."""
        return (f"{self.threads} thread(s), batch {self.batch}, median of {self.repeats} runs in alternating blocks "
                f"of {min(self.block, self.repeats)}, {machine()}")

    def describe(self) -> str:
        spin = "spinning on" if self.regime.spinning else "spinning off"
        return f"{self.regime.name} ({spin}), {self.conditions()}"


def export_for_timing(model, example, path) -> None:
    """``model`` exported deployed (BatchNorm merged, folding on) for a timing: by the TorchScript-based exporter,
    5x faster to write than torch.export's and timed alike once ORT has optimized it; torch.export's where the
    TorchScript one refuses the model."""
    from lit.errors import LitError
    from lit.onnx.io import export_deployed

    try:
        export_deployed(model, example, path, exporter="torchscript")
    except (LitError, RuntimeError, TypeError, ValueError):
        export_deployed(model, example, path)


def ort_latencies(models: dict, example, repeats: int, threads: int = 2, regime: Regime = HOT) -> dict[str, float]:
    """Median seconds of one ONNX Runtime run for each model as it is deployed (exported as ``lit export``
    writes it: BatchNorm merged, exporter folding on; every ORT optimization on), in ``regime``."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for index, (name, model) in enumerate(models.items()):
            paths[name] = Path(tmp) / f"{index}.onnx"
            export_for_timing(model, example, paths[name])
        return file_latencies(paths, example, repeats, threads, regime)


def file_latencies(paths: dict, example, repeats: int, threads: int = 2, regime: Regime = HOT,
                   block: int = BLOCK) -> dict[str, float]:
    """Median seconds of one ONNX Runtime run of each ONNX file (every optimization on), in ``regime``.

    Only one session is alive at a time: each block opens its file's session (ORT's optimized graph is
    written once and reopened, so a block costs a load, not an optimization), warms it with one run, runs the
    block and closes it. Two sessions alive at once on a 2-core machine, hot, read one model at twice its
    time: the idle session's threads spin on a core the running one needs (measured on tv/resnet18:
    1.8 ms alone, 3.7 ms beside the original's session)."""
    import tempfile
    from pathlib import Path

    from lit.onnx.io import ort_session
    from lit.onnx.runtime import optimized_copy

    feed = {"input": example.numpy()}

    def opener(path):
        def open_block():
            session = ort_session(path, optimize=False, threads=threads, regime=regime)
            session.run(None, feed)  # a fresh session's first run allocates: not timed
            return lambda: session.run(None, feed)
        return open_block

    with tempfile.TemporaryDirectory() as tmp:
        optimized = {name: optimized_copy(path, Path(tmp) / f"{index}.onnx")
                     for index, (name, path) in enumerate(paths.items())}
        return in_blocks({name: opener(path) for name, path in optimized.items()}, repeats, block)
