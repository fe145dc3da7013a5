"""The few conveniences the public API adds on top of the modules (``import lit`` lists them all)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from lit.cost.inspection import LayerReport, require_layers
from lit.cost.inspection import analyze as analyze_layers
from lit.formats.loaded import LoadedModel
from lit.formats.registry import load
from lit.formats.weighted_layers import layers_of_module
from lit.onnx.io import OutputComparison, parity_check
from lit.significance import DEFAULT_THRESHOLD

EXAMPLE_MODEL = Path(__file__).resolve().parent / "data" / "example_shg.pt"  # the bundled trained SHG


def analyze(model: nn.Module | LoadedModel | str | Path, threshold: float = DEFAULT_THRESHOLD,
            trust_pickle: bool = False) -> list[LayerReport]:
    """A.4 channel and filter significance of every conv/linear layer of a module or a model file."""
    if isinstance(model, (str, Path)):
        model = load(model, trust_pickle)
    layers = model.layers() if isinstance(model, LoadedModel) else layers_of_module(model)
    return analyze_layers(require_layers(layers, type(model).__name__), threshold)


def check_onnx(model: nn.Module, onnx_path: str | Path, inputs: np.ndarray | torch.Tensor | None = None,
               input_shape: tuple[int, ...] | None = None, samples: int = 8, seed: int = 0,
               rtol: float = 1e-4, atol_scale: float = 1e-4) -> list[OutputComparison]:
    """``lit check``: run ``model`` and the ONNX file (ONNX Runtime, optimizations off) on ``inputs`` (or
    ``samples`` seeded random inputs of ``input_shape``) and compare every output."""
    if inputs is None:
        if input_shape is None:
            import onnxruntime  # noqa: F401  (the file's declared input shape)

            from lit.onnx.runtime import ort_session

            declared = ort_session(onnx_path).get_inputs()[0].shape
            input_shape = tuple(d if isinstance(d, int) else 1 for d in declared)
        inputs = np.random.default_rng(seed).standard_normal((samples, *input_shape[1:])).astype(np.float32)
    if isinstance(inputs, torch.Tensor):
        inputs = inputs.detach().cpu().numpy()
    return parity_check(model, onnx_path, np.ascontiguousarray(inputs, dtype=np.float32), rtol, atol_scale)
