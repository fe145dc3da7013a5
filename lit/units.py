"""Numbers people read (issue 38): counts with SI units, bytes in KiB/MiB, shares in percent, names shortened in
the middle, tables that fit the terminal. The CLI and the viewer format through here; ``--json`` and the
viewer's sort keys keep the raw numbers."""
from __future__ import annotations

import os
import shutil
import sys

_SI = ((1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "K"))
_BINARY = ((1 << 30, "GiB"), (1 << 20, "MiB"), (1 << 10, "KiB"))


def count(value: float | int | None, unit: str = "") -> str:
    """``150994944`` -> ``151 M``; three significant digits, an SI prefix from a thousand up, ``unit`` after."""
    if value is None:
        return "-"
    suffix = f" {unit}" if unit else ""
    magnitude = abs(value)
    for scale, prefix in _SI:
        if magnitude >= scale * 0.9995:
            return f"{_three_digits(value / scale)} {prefix}{unit}"
    return f"{value:,}{suffix}" if isinstance(value, int) else f"{_three_digits(value)}{suffix}"


def _three_digits(value: float) -> str:
    magnitude = abs(value)
    if magnitude >= 100:
        return f"{value:.0f}"
    return f"{value:.1f}" if magnitude >= 10 else f"{value:.2f}"


def size(value: int | None) -> str:
    """Bytes: ``1536`` -> ``1.5 KiB``."""
    if value is None:
        return "-"
    for scale, unit in _BINARY:
        if value >= scale:
            return f"{_three_digits(value / scale)} {unit}"
    return f"{value} B"


def percent(share: float | None, digits: int = 1) -> str:
    """A share in [0, 1] as ``12.3%``."""
    return "-" if share is None else f"{100 * share:.{digits}f}%"


def change(before: int, after: int, unit: str = "") -> str:
    """``933 K -> 172 K (81.6% removed)``."""
    removed = (before - after) / before if before else 0.0
    return f"{count(before, unit)} -> {count(after, unit)} ({percent(removed)} removed)"


def shorten(text: str, width: int) -> str:
    """``text`` in at most ``width`` characters, cut in the middle (``stem_res1....conv2``): layer names differ at
    both ends."""
    if len(text) <= width:
        return text
    if width <= 3:
        return text[:width]
    head = (width - 3) // 2
    return f"{text[:head]}...{text[len(text) - (width - 3 - head):]}"  # ASCII: every terminal has it


def terminal_width(unlimited: int = 10_000) -> int:
    """The columns to fit: ``COLUMNS`` when set, else the terminal's; output to a pipe or a file is not cut (a
    shortened layer name would not grep)."""
    if os.environ.get("COLUMNS", "").isdigit() or sys.stdout.isatty():
        return shutil.get_terminal_size((unlimited, 24)).columns
    return unlimited


def table(header: tuple[str, ...], rows: list[tuple[str, ...]], width: int | None = None, left: int = 1,
          footer: tuple[str, ...] | None = None) -> str:
    """Columns padded to their widest cell, the first ``left`` left-aligned and the rest right-aligned; the first
    column is shortened in the middle so every line fits ``width`` (the terminal's by default)."""
    width = terminal_width() if width is None else width
    every = [header, *rows, *([footer] if footer else [])]
    widths = [max(len(row[i]) for row in every) for i in range(len(header))]
    spare = width - (sum(widths) + 2 * (len(widths) - 1))
    if spare < 0:
        widths[0] = max(len(header[0]), 8, widths[0] + spare)

    def line(row):
        cells = [shorten(row[0], widths[0]), *row[1:]]
        return "  ".join(c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    rule = "  ".join("-" * w for w in widths)
    lines = [line(header), rule, *(line(row) for row in rows)]
    if footer:
        lines += [rule, line(footer)]
    return "\n".join(lines)


class working:  # noqa: N801 - used as a context manager, named like the action it shows
    """``with working("pruning (trace, plan, self-check)"):`` shows a spinner and the seconds so far on stderr while
    the block runs, only when stderr is a terminal (so logs and pipes stay clean), and clears its line after."""

    FRAMES = "|/-\\"

    def __init__(self, what: str, stream=None):
        self.what, self.stream = what, stream or sys.stderr
        self.active = hasattr(self.stream, "isatty") and self.stream.isatty()

    def __enter__(self):
        if self.active:
            import threading
            import time

            self._stop, self._start = threading.Event(), time.monotonic()

            def spin():
                frame = 0
                while not self._stop.wait(0.2):
                    self.stream.write(f"\r{self.FRAMES[frame % 4]} {self.what} "
                                      f"{time.monotonic() - self._start:.0f} s")
                    self.stream.flush()
                    frame += 1

            self._thread = threading.Thread(target=spin, daemon=True, name="lit-progress")
            self._thread.start()
        return self

    def __exit__(self, *exc):
        if self.active:
            self._stop.set()
            self._thread.join()
            self.stream.write("\r" + " " * (len(self.what) + 12) + "\r")
            self.stream.flush()
        return False
