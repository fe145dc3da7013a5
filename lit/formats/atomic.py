"""Writing results without ever losing a file: atomic replace, inputs never overwritten."""
from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from lit.errors import LitError


def derived_path(source: Path, tag: str, suffix: str | None = None) -> Path:
    """`model.pt` -> `model.<tag>.pt` (or with another suffix) beside the source."""
    return source.with_name(f"{source.stem}.{tag}{suffix or source.suffix}")


def check_output(out: Path, inputs: list[Path], force: bool = False) -> None:
    """Refuse to write over an input, and over an existing file unless forced."""
    target = out.resolve()
    for source in inputs:
        if source.exists() and target == source.resolve():
            raise LitError(f"output {out} is the input file; choose another path with -o")
    if out.exists() and not force:
        raise LitError(f"output {out} exists; pass --force to replace it")
    if out.exists() and out.is_dir():
        raise LitError(f"output {out} is a directory")
    if not out.parent.exists():
        raise LitError(f"output folder {out.parent} does not exist")


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place.

    If ``write`` fails, the temporary file is removed and ``path`` is untouched. A failing file system
    (disk full, no permission) is the environment, not LIT: it surfaces as LitError (exit 2)."""
    path = Path(path)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise LitError(f"cannot write {path} ({exc.strerror or exc})") from exc
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual permissions
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise LitError(f"cannot write {path} ({exc.strerror or exc})") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))
