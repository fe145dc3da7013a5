"""ONNX Runtime for every proof, fold and timing: one place for its session options."""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from threading import Lock

import numpy as np


class BoundedCache:
    """A least-recently-used map of at most ``size`` entries, safe to share between threads (the viewer runs a
    page per thread): what a process keeps of the sessions it made never grows without bound."""

    def __init__(self, size: int):
        self.size, self._entries, self._lock = size, OrderedDict(), Lock()

    def get(self, key, make: Callable[[], object]):
        with self._lock:
            if key in self._entries:
                self._entries.move_to_end(key)
                return self._entries[key]
        value = make()  # outside the lock: making a session takes long, and a second make is only wasted work
        with self._lock:
            self._entries[key] = value
            self._entries.move_to_end(key)
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._entries)


@dataclass(frozen=True)
class Regime:
    """How ONNX Runtime's thread pool waits between runs, the one choice a CPU timing depends on most:
    ``hot`` spins (ORT's default: back-to-back inference, a video stream), ``nospin`` sleeps (requests with
    gaps: a server). On 2 cores the two differ by up to 20%; every printed time names its regime."""

    name: str
    spinning: bool

    def apply(self, options, threads: int) -> None:
        """``threads`` intra-op threads on ``options``, waiting between runs as this regime does."""
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        if not self.spinning:
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")


HOT, NOSPIN = Regime("hot", True), Regime("nospin", False)
REGIMES = {r.name: r for r in (HOT, NOSPIN)}


# ONNX Runtime's own log, from its FATAL level only: its errors come back as Python exceptions, which LIT reports in
# its one line (an ERROR level would print them to stderr first, a second line)
LOG_SEVERITY = 4


def ort_session(path, optimize: bool = False, threads: int | None = None, regime: Regime = HOT):
    """ONNX Runtime on the CPU. By default every graph optimization is off: the parity check must not
    let ORT repair what we exported. ``optimize=True`` is the deployment setting, for timing."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimize
                                        else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    options.log_severity_level = LOG_SEVERITY
    if threads:
        regime.apply(options, threads)
    source = path if isinstance(path, bytes) else str(path)  # a file, or a serialized model
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])


def optimized_copy(path, out):
    """``path`` as ONNX Runtime optimizes it at its full level for this machine, written to ``out`` (a session of
    ``out`` with optimizations off then runs the same graph without optimizing it again)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.optimized_model_filepath = str(out)
    options.log_severity_level = LOG_SEVERITY
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return out


def _session(proto, values: list[str]):
    """ONNX Runtime (every optimization off) on ``proto`` with ``values`` added to its outputs."""
    import onnx

    extended = onnx.ModelProto()
    extended.CopyFrom(proto)
    declared = {o.name for o in extended.graph.output}
    extended.graph.output.extend(onnx.ValueInfoProto(name=v) for v in values if v not in declared)
    return ort_session(extended.SerializeToString())


def run_values(proto, runs: list, values: list[str]) -> list[list[np.ndarray]]:
    """Per run, the arrays of ``values`` in ONNX Runtime (every optimization off). A run is one array per graph
    input, in the file's order (lit.onnx.file_inputs.feeds), or one array for a file of one input."""
    session = _session(proto, values)
    names = [i.name for i in session.get_inputs()]
    return [session.run(values, dict(zip(names, [run] if isinstance(run, np.ndarray) else run))) for run in runs]
