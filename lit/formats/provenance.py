"""What made a report (issue 38): LIT's version, the libraries', the machine, the date and the settings, so that
two reports can be compared. Every ``--json`` document and the viewer's report carry it as ``produced_by``."""
from __future__ import annotations

import datetime
import os
import platform
from importlib import metadata


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def machine() -> str:
    """The CPU and its core count, as timing figures name them."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next((line.split(":", 1)[1].strip() for line in info if line.startswith("model name")), cpu)
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores"


def produced_by(settings: dict | None = None) -> dict:
    """LIT's and its libraries' versions, Python's, the machine, the date (UTC) and ``settings`` (threshold,
    round-to, budget, criterion...)."""
    from lit import __version__

    return {"lit": __version__, "torch": _version("torch"), "onnx": _version("onnx"),
            "onnxruntime": _version("onnxruntime"), "python": platform.python_version(), "machine": machine(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "settings": dict(settings or {})}
