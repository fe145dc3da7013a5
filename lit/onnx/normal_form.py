"""The normal form every command on an ONNX file starts from: the exporters' scaffolding rewritten
(``lit.onnx.rewrites``) and other tools' forms read as what they are (``lit.onnx.tool_rewrites``)."""
from __future__ import annotations

from lit.onnx.rewrites import (
    computed_sizes_as_constants,
    flatten_computed_reshapes,
    fold_constants,
    sequence_splits,
    static_shapes,
)
from lit.onnx.tool_rewrites import gemm_over_last_axis, plain_fused_ops, unshare_constants


def normalize(proto, input_shapes: list[tuple[int, ...]]):
    """The file in LIT's normal form (see the module's docstring); the input proto is not changed."""
    plain = plain_fused_ops(proto)
    folded = sequence_splits(fold_constants(static_shapes(plain)))
    flattened = flatten_computed_reshapes(folded, input_shapes)
    return unshare_constants(gemm_over_last_axis(computed_sizes_as_constants(flattened, input_shapes)))
