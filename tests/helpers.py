"""What several test modules share: the small models and shapes, the CLI in a fresh process, a marker
object for pickle tests. (Fixtures stay in conftest.py; import helpers from here, never from conftest.)"""
import os
import subprocess
import sys
from pathlib import Path

SMALL_SHG = dict(in_channels=2, joints=8, stacks=1, depth=2, features=32, blocks=1, stem=16)
SMALL_SHAPE = (1, 2, 64, 64)
TESTS = str(Path(__file__).parent)
GRADED_LAYER = "stem_res1.conv1"  # in the graded_ckpt fixture, its channel c has significance (c + 1) / 16


def run_lit(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """The real console entry point in a fresh interpreter."""
    return subprocess.run([sys.executable, "-m", "lit", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300, env={**os.environ, "PYTHONWARNINGS": "ignore", "PYTHONPATH": TESTS})


class Marker:
    """Unpickling this creates a directory: proof that code from a file ran."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.makedirs, (self.target,))
