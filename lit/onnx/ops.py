"""The ONNX ops of an imported graph that are not torch layers (docs/design.md, "ONNX"): computed by ONNX
Runtime itself on a one-node model, so nothing of their arithmetic is reimplemented, and given the
channel rule that says what they do to channels: ``OnnxPointwise`` (every element on its own),
``OnnxSpatial`` (over the dims after the channels), ``OnnxOp`` (anything else: kept whole).
``ChannelConstant`` is the one torch layer here: x (op) a per-channel constant, sliced like a BatchNorm.
"""
from __future__ import annotations

import hashlib

import numpy as np
import torch
from torch import nn

from lit.onnx.access import STANDARD_DOMAINS, outer_scope
from lit.onnx.runtime import BoundedCache
from lit.rules import RULES, RuleTable, keep, metadata, per_channel_module, pointwise_module, spatial_module
from lit.rules.shapes import pieces_module

BINARY = {"Add": torch.add, "Sub": torch.sub, "Mul": torch.mul, "Div": torch.div, "Max": torch.maximum,
          "Min": torch.minimum}


# (node and constants digest, opset, input dtypes) -> an ONNX Runtime session, shared by copies of a module (the
# self-check copies the model); bounded: a large model's few hundred nodes fit, a long-running viewer does not grow
SESSIONS = BoundedCache(2048)


class OnnxOp(nn.Module):
    """One ONNX node, computed by ONNX Runtime on its own (a one-node model per input dtypes); LIT keeps
    its channels whole. ``follows``: a constant whose first two entries are the first input's N and C (a
    Resize's output sizes), set from the input at each run, so the node follows a pruned input."""

    def __init__(self, node, constants: dict[str, np.ndarray], opset: int, domain_version: int = 1,
                 follows: str | None = None):
        super().__init__()
        from onnx import numpy_helper

        self.op_type = node.op_type
        self.variable = [name for name in [*node.input, *outer_scope(node)] if name and name not in constants]
        self.node_bytes = node.SerializeToString()
        self.constant_bytes = [numpy_helper.from_array(v, n).SerializeToString() for n, v in constants.items()]
        self.opset, self.outputs = opset, sum(1 for n in node.output if n)
        self.domain, self.domain_version = node.domain, domain_version  # an op of ONNX Runtime's own (com.microsoft)
        self.key = hashlib.sha1(self.node_bytes + b"".join(self.constant_bytes)).hexdigest()
        self.follows = follows

    def _model(self, dtypes: tuple[np.dtype, ...] | None, leading: tuple[int, ...] = ()):
        import onnx
        from onnx import helper, numpy_helper

        node = onnx.NodeProto.FromString(self.node_bytes)
        inputs = [helper.make_tensor_value_info(n, helper.np_dtype_to_tensor_dtype(d) if dtypes else 0, None)
                  for n, d in zip(self.variable, dtypes or [None] * len(self.variable))]
        constants = [onnx.TensorProto.FromString(b) for b in self.constant_bytes]
        if leading:  # the followed constant's N and C from this run's input
            constants = [c if c.name != self.follows else numpy_helper.from_array(
                np.concatenate([np.array(leading, np.int64), numpy_helper.to_array(c)[len(leading):]]), c.name)
                for c in constants]
        if dtypes and np.dtype(np.float64) in dtypes:  # the self-check's float64 retry: constants follow
            constants = [numpy_helper.from_array(numpy_helper.to_array(c).astype(np.float64), c.name)
                         if c.data_type == onnx.TensorProto.FLOAT else c for c in constants]
        graph = helper.make_graph([node], "op", inputs, [onnx.ValueInfoProto(name=n) for n in node.output if n],
                                  constants)
        opsets = [helper.make_opsetid("", self.opset)]
        if self.domain not in STANDARD_DOMAINS:
            opsets.append(helper.make_opsetid(self.domain, self.domain_version))
        return helper.make_model(graph, opset_imports=opsets)

    def _session(self, dtypes: tuple[np.dtype, ...], leading: tuple[int, ...]):
        from lit.onnx.runtime import ort_session

        # one thread (no pool threads to spin): hundreds of these sessions run between torch's own ops
        return ort_session(self._model(dtypes, leading).SerializeToString(), threads=1)

    def _reference(self, dtypes: tuple[np.dtype, ...], leading: tuple[int, ...]):
        import onnx
        from onnx.reference import ReferenceEvaluator

        return ReferenceEvaluator(onnx.ModelProto.FromString(self._model(dtypes, leading).SerializeToString()))

    def _make(self, dtypes: tuple[np.dtype, ...], leading: tuple[int, ...]):
        try:
            return self._session(dtypes, leading)
        except Exception:  # no ONNX Runtime kernel for these dtypes (float64, in the self-check's retry)
            return self._reference(dtypes, leading)

    def forward(self, *inputs: torch.Tensor):
        feeds = [x.detach().cpu().numpy() for x in inputs]
        dtypes = tuple(f.dtype for f in feeds)
        leading = tuple(int(d) for d in feeds[0].shape[:2]) if self.follows else ()
        session = SESSIONS.get((self.key, self.opset, dtypes, leading), lambda: self._make(dtypes, leading))
        results = session.run(None, dict(zip(self.variable, feeds)))
        results = [torch.from_numpy(np.array(r)) for r in results]
        return results[0] if self.outputs == 1 else tuple(results)


class _ChannelWise(OnnxOp):
    """An ONNX node that computes each channel from that channel alone."""

    def acts_per_channel(self, shape: tuple[int, ...]) -> bool:
        """Each output channel is computed from the same input channel alone (lit.graph.constants): true of the op
        for one variable input and one output of that input's channels."""
        return len(self.variable) == 1 and self.outputs == 1 and len(shape) >= 2


class OnnxPointwise(_ChannelWise):
    """An ONNX node that maps every element on its own (an activation, arithmetic with a scalar)."""


class OnnxSpatial(_ChannelWise):
    """An ONNX node over the dims after the channels (a pool, Resize, Pad of the spatial dims)."""


class OnnxShape(OnnxOp):
    """A Shape node whose readers take only dims other than the channels (the batch, a grid size): it reads no
    channel values and gives no channel count, so its input's channels are free to go."""


class ChannelConstant(nn.Module):
    """x (op) c for a constant c with one value per channel (MobileOne's scale and shift, a mean): sliced
    with the channels like a BatchNorm."""

    def __init__(self, op: str, value: np.ndarray, constant_first: bool):
        super().__init__()
        self.op, self.constant_first = op, constant_first
        self.num_features = value.shape[0]
        self.register_buffer("value", torch.from_numpy(value.copy()))

    def acts_per_channel(self, shape: tuple[int, ...]) -> bool:  # lit.graph.constants
        return True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = (self.value, x) if self.constant_first else (x, self.value)
        return BINARY[self.op](a, b)


class ChannelPieces(nn.Module):
    """ONNX Split or Slice along the channels: contiguous pieces (start, stop) of dim ``axis`` (1, or the last of
    a channels-last tensor; one piece and ``single``: a Slice's one output). The ``pieces`` kind recomputes the
    bounds after a prune, and the written file gets them as the node's split sizes or slice bounds."""

    def __init__(self, width: int, pieces: list[tuple[int, int]], single: bool, axis: int = 1):
        super().__init__()
        self.width, self.pieces, self.single, self.axis = width, list(pieces), single, axis

    def forward(self, x: torch.Tensor):
        parts = tuple(x.narrow(self.axis, start, stop - start) for start, stop in self.pieces)
        return parts[0] if self.single else parts


ONNX_OP_RULES = ((OnnxOp, keep), (OnnxShape, metadata), (OnnxPointwise, pointwise_module), (OnnxSpatial, spatial_module),
                 (ChannelConstant, per_channel_module), (ChannelPieces, pieces_module))


def onnx_rules(base: RuleTable | None = None) -> RuleTable:
    """The rule table for an imported ONNX graph: a copy of ``base`` (the default table, with whatever
    ``lit.register_rule`` added) and the rules of the classes above; no shared table is changed."""
    table = (base or RULES).copy()
    for op_class, rule in ONNX_OP_RULES:
        table.register(op_class, rule)
    return table
