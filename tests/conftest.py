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
