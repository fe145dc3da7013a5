"""Fixtures shared by the test modules (plain helpers live in helpers.py)."""
import os
import sys
from pathlib import Path

import pytest
import torch

from lit.formats.checkpoint import save_model_checkpoint
from lit.models.hourglass import StackedHourglass

from helpers import GRADED_LAYER, SMALL_SHAPE, SMALL_SHG


@pytest.fixture(scope="session")
def small_shg() -> StackedHourglass:
    torch.manual_seed(0)
    return StackedHourglass(**SMALL_SHG).eval()


@pytest.fixture()
def small_ckpt(tmp_path, small_shg) -> Path:
    path = tmp_path / "shg.pt"
    save_model_checkpoint(small_shg, path, SMALL_SHAPE)
    return path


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


# ONNX Runtime sessions made in Streamlit's script threads (the viewer's time measurement, in the
# AppTest tests) can abort the interpreter's teardown after every test has run ("terminate called
# without an active exception", exit 134; tests/test_costs.py alone: 2 runs in 6, at b0e2b82 too). The
# results are final by then: the process leaves with pytest's own exit status instead.
_EXIT_STATUS: list[int] = []


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS.append(int(exitstatus))


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    if _EXIT_STATUS:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS[-1])
