"""Each ONNX op handler of the importer on its own (issue 28): a one-op graph written as text with
``onnx.parser``, imported into torch.fx, checked for what the op became (a torch layer the plan slices,
channel pieces, an op ONNX Runtime computes) and for computing what ONNX Runtime computes."""
import operator

import numpy as np
import onnx.parser
import pytest
import torch
from onnx import numpy_helper
from torch import nn

from lit.onnx.import_layers import LAYERS
from lit.onnx.import_shapes import _following_sizes
from lit.onnx.importer import import_onnx
from lit.onnx.ops import ChannelConstant, ChannelPieces, OnnxOp, OnnxPointwise, OnnxShape, OnnxSpatial
from lit.onnx.runtime import run_values

RNG = np.random.default_rng(0)
X = RNG.standard_normal((1, 4, 6, 6)).astype(np.float32)


def weights(*shape) -> np.ndarray:
    return RNG.standard_normal(shape).astype(np.float32)


def one_op(body: str, out: str, inputs: str = "float[1,4,6,6] X", **initializers: np.ndarray):
    text = f"""<ir_version: 8, opset_import: ["" : 17]>
    g ({inputs}) => ({out}) {{ {body} }}"""
    model = onnx.parser.parse_model(text)
    model.graph.initializer.extend(numpy_helper.from_array(v, k) for k, v in initializers.items())
    onnx.checker.check_model(model)
    return model


CASES = {
    "Conv": (lambda: one_op("Y = Conv(X, W, B)", "float[1,3,6,6] Y", W=weights(3, 4, 1, 1), B=weights(3)),
             nn.Conv2d),
    "ConvTranspose": (lambda: one_op("Y = ConvTranspose <strides = [2, 2]> (X, W)", "float[1,3,12,12] Y",
                                     W=weights(4, 3, 2, 2)), nn.ConvTranspose2d),
    "BatchNormalization": (lambda: one_op("Y = BatchNormalization(X, S, B, M, V)", "float[1,4,6,6] Y", S=weights(4),
                                          B=weights(4), M=weights(4), V=np.abs(weights(4)) + 0.5), nn.BatchNorm2d),
    "PRelu": (lambda: one_op("Y = PRelu(X, A)", "float[1,4,6,6] Y", A=weights(4, 1, 1)), nn.PReLU),
    "Mul by a per-channel constant": (lambda: one_op("Y = Mul(X, K)", "float[1,4,6,6] Y", K=weights(1, 4, 1, 1)),
                                      ChannelConstant),
    **{f"{op} of a per-channel constant": (lambda op=op: one_op(f"Y = {op}(X, K)", "float[1,4,6,6] Y",
                                                                 K=np.abs(weights(4, 1, 1)) + 0.5), ChannelConstant)
       for op in ("Add", "Sub", "Div")},
    "Gemm": (lambda: one_op("F = Flatten(X)\nY = Gemm <transB = 1> (F, W, B)", "float[1,5] Y", W=weights(5, 144),
                            B=weights(5)), nn.Linear),
    "Split along channels": (lambda: one_op("A, B = Split <axis = 1> (X, S)\nY = Add(A, B)", "float[1,2,6,6] Y",
                                            S=np.array([2, 2], dtype=np.int64)), ChannelPieces),
    "Slice of channels": (lambda: one_op("Y = Slice(X, S, E, A)", "float[1,2,6,6] Y", S=np.array([1]), E=np.array([3]),
                                         A=np.array([1])), ChannelPieces),
    "InstanceNormalization": (lambda: one_op("Y = InstanceNormalization(X, S, B)", "float[1,4,6,6] Y", S=weights(4),
                                             B=weights(4)), nn.InstanceNorm2d),
    "GroupNorm as the exporters write it": (lambda: one_op(
        "R = Reshape(X, G)\nN = InstanceNormalization(R, S, B)\nP = Shape(X)\nU = Reshape(N, P)\nM = Mul(U, W)\n"
        "Y = Add(M, C)", "float[1,4,6,6] Y", G=np.array([0, 2, -1]), S=np.ones(2, np.float32),
        B=np.zeros(2, np.float32), W=weights(4, 1, 1), C=weights(4, 1, 1)), nn.GroupNorm),
    "DepthToSpace (CRD)": (lambda: one_op("Y = DepthToSpace <blocksize = 2, mode = \"CRD\"> (X)", "float[1,1,12,12] Y"),
                           torch.pixel_shuffle),
    "Reshape to heads": (lambda: one_op("Y = Reshape(X, S)", "float[1,2,2,36] Y", S=np.array([1, 2, 2, 36])),
                         torch.reshape),
    "MatMul of two tensors": (lambda: one_op("T = Transpose <perm = [0, 1, 3, 2]> (X)\nY = MatMul(X, T)",
                                             "float[1,4,6,6] Y"), torch.matmul),
    "Softmax": (lambda: one_op("Y = Softmax <axis = -1> (X)", "float[1,4,6,6] Y"), torch.softmax),
    "Gather of one index": (lambda: one_op("Y = Gather <axis = 2> (X, I)", "float[1,4,6] Y", I=np.array(0)),
                            operator.getitem),
    "Split off the channels": (lambda: one_op("A, B = Split <axis = 2> (X, S)\nY = Sub(A, B)", "float[1,4,3,6] Y",
                                              S=np.array([3, 3])), torch.split),
    "Shape read for its batch": (lambda: one_op("P = Shape(X)\nB = Gather(P, I)\nS = Concat <axis = 0> (B, M)\n"
                                                "Y = Reshape(X, S)", "float[1,144] Y", I=np.array([0]),
                                                M=np.array([-1])), OnnxShape),
    "Shape read for its channel count": (lambda: one_op("P = Shape(X)\nC = Gather(P, I)\nS = Concat <axis = 0> (C, M)\n"
                                                        "Y = Reshape(X, S)", "float[4,36] Y", I=np.array([1]),
                                                        M=np.array([-1])), OnnxOp),
    "LSTM": (lambda: one_op("Z = Reshape(X, S)\nY, H, C = LSTM <hidden_size = 3> (Z, W, R, B)", "float[6,1,6,3] Y",
                            S=np.array([6, 6, 4]), W=weights(1, 12, 4), R=weights(1, 12, 3), B=weights(1, 24)), nn.LSTM),
    "GRU": (lambda: one_op("Z = Reshape(X, S)\nY, H = GRU <hidden_size = 3, direction = \"bidirectional\", "
                           "linear_before_reset = 1> (Z, W, R, B)", "float[6,2,6,3] Y", S=np.array([6, 6, 4]),
                           W=weights(2, 9, 4), R=weights(2, 9, 3), B=weights(2, 18)), nn.GRU),
    "Relu": (lambda: one_op("Y = Relu(X)", "float[1,4,6,6] Y"), OnnxPointwise),
    "MaxPool": (lambda: one_op("Y = MaxPool <kernel_shape = [2, 2], strides = [2, 2]> (X)", "float[1,4,3,3] Y"),
                OnnxSpatial),
    "LRN (no rule: kept whole)": (lambda: one_op("Y = LRN <size = 3> (X)", "float[1,4,6,6] Y"), OnnxOp),
}


def test_a_reshape_written_from_its_input_follows_a_narrower_input():
    """The sizes the importer gives an ONNX Reshape (``import_shapes._following_sizes``) read the input's own shape:
    the head split (B, N, 32) -> (B, N, 4, 8) made at one shape splits a tensor of 6 heads and another batch into
    (B, N, 6, 8), and the merge back follows as well, so the pruned graph computes its own sizes."""
    from torch import fx

    graph = fx.Graph()
    x = graph.placeholder("x")
    split = graph.call_function(torch.reshape, (x, _following_sizes(graph, x, (2, 5, 32), (2, 5, 4, 8))))
    merged = graph.call_function(torch.reshape, (split, _following_sizes(graph, split, (2, 5, 4, 8), (2, 5, 32))))
    graph.output((split, merged))
    heads, back = fx.GraphModule(nn.Module(), graph)(torch.randn(3, 5, 48))
    assert tuple(heads.shape) == (3, 5, 6, 8) and tuple(back.shape) == (3, 5, 48)


def test_every_maker_of_the_layer_table_has_a_case_here():
    assert sorted(op for op in LAYERS if not any(name.split()[0] == op for name in CASES)) == []


@pytest.mark.parametrize("name", list(CASES))
def test_an_onnx_op_is_imported_as_what_the_plan_needs_and_computes_the_same(name):
    build, expected = CASES[name]
    proto = build()
    imported = import_onnx(proto, [X.shape])
    kinds = [type(m) for m in imported.module.modules()]
    if not isinstance(expected, type):  # a torch function with a rule of its own
        assert expected in [n.target for n in imported.module.graph.nodes if n.op == "call_function"]
    else:
        assert expected in kinds, kinds
    with torch.no_grad():
        mine = imported.module(torch.from_numpy(X))
    mine = mine[0] if isinstance(mine, (tuple, list)) else mine
    (reference,) = run_values(proto, [X], [proto.graph.output[0].name])[0]
    np.testing.assert_allclose(mine.numpy(), reference, rtol=1e-5, atol=1e-5)


def test_gemm_and_matmul_by_a_constant_become_linear_layers():
    inputs = "float[2,4] X"
    for body, extra in (("Y = Gemm <transB = 1> (X, W, B)", dict(W=weights(3, 4), B=weights(3))),
                        ("Y = MatMul(X, W)", dict(W=weights(4, 3)))):
        proto = one_op(body, "float[2,3] Y", inputs, **extra)
        x = RNG.standard_normal((2, 4)).astype(np.float32)
        imported = import_onnx(proto, [x.shape])
        assert nn.Linear in [type(m) for m in imported.module.modules()]
        with torch.no_grad():
            mine = imported.module(torch.from_numpy(x))
        (reference,) = run_values(proto, [x], ["Y"])[0]
        np.testing.assert_allclose(mine.numpy(), reference, rtol=1e-5, atol=1e-5)


def test_a_shape_whose_channel_count_is_read_stays_an_op_that_keeps_its_channels():
    kinds = [type(m) for m in import_onnx(CASES["Shape read for its channel count"][0](), [X.shape]).module.modules()]
    assert OnnxShape not in kinds and OnnxOp in kinds
    batch = [type(m) for m in import_onnx(CASES["Shape read for its batch"][0](), [X.shape]).module.modules()]
    assert OnnxShape in batch
