import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lit.checkpoint import save_model_checkpoint
from lit.models.hourglass import StackedHourglass

SMALL_SHG = dict(in_channels=2, joints=8, stacks=1, depth=2, features=32, blocks=1, stem=16)
SMALL_SHAPE = (1, 2, 64, 64)
TESTS = str(Path(__file__).parent)


def run_lit(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """The real console entry point in a fresh interpreter."""
    return subprocess.run([sys.executable, "-m", "lit", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300, env={**os.environ, "PYTHONWARNINGS": "ignore", "PYTHONPATH": TESTS})


@pytest.fixture(scope="session")
def small_shg() -> StackedHourglass:
    torch.manual_seed(0)
    return StackedHourglass(**SMALL_SHG).eval()


@pytest.fixture()
def small_ckpt(tmp_path, small_shg) -> Path:
    path = tmp_path / "shg.pt"
    save_model_checkpoint(small_shg, path, SMALL_SHAPE)
    return path


GRADED_LAYER = "stem_res1.conv1"  # its channel c has significance (c + 1) / 16


@pytest.fixture()
def graded_ckpt(tmp_path) -> Path:
    """A small SHG whose GRADED_LAYER makes unused counts depend on the threshold in a known way."""
    torch.manual_seed(0)
    model = StackedHourglass(**SMALL_SHG).eval()
    conv = model.get_submodule(GRADED_LAYER)
    with torch.no_grad():
        grades = (torch.arange(conv.in_channels) + 1.0) / conv.in_channels
        conv.weight.copy_(grades.reshape(1, -1, 1, 1).expand_as(conv.weight))
    path = tmp_path / "graded.pt"
    save_model_checkpoint(model, path, SMALL_SHAPE)
    return path


class Marker:
    """Unpickling this creates a directory: proof that code from a file ran."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.makedirs, (self.target,))
