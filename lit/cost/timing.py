"""Paired latency measurement: candidates interleaved in one process, so machine drift hits all alike."""
from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def paired(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median seconds per call of each function, after one warm-up call each."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        fn()
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(ts) for name, ts in times.items()}


def ort_latencies(models: dict, example, repeats: int, threads: int = 2) -> dict[str, float]:
    """Median seconds of one ONNX Runtime run for each model as it is deployed (exported as ``lit export``
    writes it: BatchNorm merged, exporter folding on; every ORT optimization on), paired."""
    import tempfile
    from pathlib import Path

    from lit.onnx.io import export_deployed

    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for index, (name, model) in enumerate(models.items()):
            paths[name] = Path(tmp) / f"{index}.onnx"
            export_deployed(model, example, paths[name])
        return file_latencies(paths, example, repeats, threads)


def file_latencies(paths: dict, example, repeats: int, threads: int = 2) -> dict[str, float]:
    """Median seconds of one ONNX Runtime run of each ONNX file (every optimization on), paired."""
    from lit.onnx.io import ort_session

    sessions = {name: ort_session(path, optimize=True, threads=threads) for name, path in paths.items()}
    feed = {"input": example.numpy()}
    return paired({name: (lambda s=s: s.run(None, feed)) for name, s in sessions.items()}, repeats)
