"""What LIT's trust policy rests on (SECURITY.md): the library versions below which opening a file
is not safe, and the runtime guard that treats every file as untrusted there."""
from __future__ import annotations

import re

# one source of truth for the floors; pyproject.toml states the same (a test compares them)
FLOORS: dict[str, tuple[tuple[int, int], str]] = {
    "torch": ((2, 10), "torch.load(weights_only=True) runs code from crafted files up to 2.5.1 (CVE-2025-32434) "
                       "and its unpickler can be driven to memory corruption below 2.10.0 (CVE-2026-24747)"),
    "onnx": ((1, 21), "external-data paths escape the model's folder (CVE-2024-27318, CVE-2026-27489) and "
                      "external-data metadata injects attributes (CVE-2026-34445) below 1.21.0"),
}


def _version_of(package: str) -> str:
    """The version of the package as loaded, or, not loaded yet, as installed (importing onnx only to read its
    version would cost every command a second)."""
    import sys
    from importlib import metadata

    module = sys.modules.get(package)
    if module is not None:
        return str(getattr(module, "__version__", "0"))
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return str(getattr(__import__(package), "__version__", "0"))


def parse_version(text: str) -> tuple[int, int]:
    match = re.match(r"(\d+)\.(\d+)", text)
    return (int(match.group(1)), int(match.group(2))) if match else (0, 0)


def unsafe_libraries() -> list[str]:
    """'torch 2.5.1 (< 2.10: why)' for every installed library below its floor."""
    found = []
    for package, (floor, why) in FLOORS.items():
        version = _version_of(package)
        if parse_version(version) < floor:
            found.append(f"{package} {version} (< {floor[0]}.{floor[1]}: {why})")
    return found


def untrusted_files_refused_reason() -> str | None:
    """None where the installed libraries can open untrusted files safely; else why not, in one line."""
    unsafe = unsafe_libraries()
    if not unsafe:
        return None
    return (f"{'; '.join(unsafe)}: LIT treats every file that needs unpickling, and every upload, as untrusted "
            "on these versions; upgrade, or pass --trust-pickle for a file you trust")
