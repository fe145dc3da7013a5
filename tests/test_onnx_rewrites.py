"""Issue 27: the ONNX graph layer and its rewrite rules, each on a small graph written as text, checked in
ONNX Runtime; the importer's Split/Slice pieces; parity of the ONNX prune with the torch prune."""
import numpy as np
import onnx
import onnx.parser
import pytest
import torch
from onnx import helper, numpy_helper
from torch import nn

from lit.onnx.access import OnnxGraph, constant_array
from lit.onnx.normal_form import normalize
from lit.onnx.prune_file import prune_onnx
from lit.onnx.rewrites import (
    flatten_computed_reshapes,
    fold_constants,
    remove_unused,
    sequence_splits,
    static_shapes,
)
from lit.onnx.runtime import run_values
from lit.onnx.tool_rewrites import (
    float32_twin,
    gemm_over_last_axis,
    low_precision,
    plain_fused_ops,
    share_equal_copies,
    unshare_constants,
)


def parse(text: str, **initializers: np.ndarray):
    model = onnx.parser.parse_model(text)
    model.graph.initializer.extend(numpy_helper.from_array(v, k) for k, v in initializers.items())
    onnx.checker.check_model(model)
    return model


def outputs(model, x: np.ndarray) -> list[np.ndarray]:
    return run_values(model, [x], [o.name for o in model.graph.output])[0]


def ops(model) -> list[str]:
    return [n.op_type for n in model.graph.node]


HEADER = '<ir_version: 8, opset_import: ["" : 17]>'
rng = np.random.default_rng(0)
X = rng.standard_normal((2, 4, 6, 6)).astype(np.float32)


@pytest.mark.parametrize("attribute, expected", [
    ("value_ints = [1, -1]", np.array([1, -1])), ("value_floats = [0.5, 2.0]", np.array([0.5, 2.0], np.float32)),
    ("value_int = 3", np.array(3)), ("value_float = 1.5", np.array(1.5, np.float32)),
    ("value_strings = [\"a\", \"b\"]", np.array(["a", "b"], dtype=object))])
def test_constant_nodes_are_read_in_every_attribute_form(attribute, expected):
    model = parse(f'{HEADER} g (float[N] x) => (float[N] y) {{ c = Constant <{attribute}> () y = Identity(x) }}')
    value = constant_array(model.graph.node[0])
    assert value.dtype == expected.dtype and np.array_equal(value, expected)
    assert np.array_equal(OnnxGraph(model).constants["c"], expected)


def test_sparse_constant_is_read_dense():
    sparse = helper.make_sparse_tensor(numpy_helper.from_array(np.array([5.0, 7.0], np.float32), "v"),
                                       numpy_helper.from_array(np.array([1, 3], np.int64), "i"), [4])
    node = helper.make_node("Constant", [], ["c"], sparse_value=sparse)
    assert constant_array(node).tolist() == [0.0, 5.0, 0.0, 7.0]


def test_fold_gives_each_reader_of_a_shared_initializer_its_own_copy():
    """The TorchScript exporter's dedup: two Convs read one bias through Identity nodes."""
    text = f'''{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 4, 6, 6] y) {{
        b1 = Identity(b) b2 = Identity(b) h = Conv(x, w1, b1) y = Conv(h, w2, b2) }}'''
    w = rng.standard_normal((4, 4, 1, 1)).astype(np.float32)
    model = parse(text, b=np.ones(4, np.float32), w1=w, w2=w.copy())
    folded = fold_constants(model)
    assert ops(folded) == ["Conv", "Conv"]
    graph = OnnxGraph(folded)
    assert graph.uses["b1"] == graph.uses["b2"] == 1 and "b" not in graph.constants  # one copy each, old one gone
    assert np.array_equal(outputs(model, X)[0], outputs(folded, X)[0])
    assert len(model.graph.node) == 4  # the input proto is not changed


def test_fold_computes_castlike_and_shape_of_constants():
    """The torch.export-based exporter's zero bias: Expand(CastLike(0, x), Shape(w)[0:1])."""
    text = f'''{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 3, 6, 6] y) {{
        s = Shape <start = 0, end = 1> (w) zero = Constant <value_float = 0.0> ()
        z = CastLike(zero, x) bias = Expand(z, s) y = Conv(x, w, bias) }}'''
    model = parse(text, w=rng.standard_normal((3, 4, 1, 1)).astype(np.float32))
    folded = fold_constants(model)
    assert ops(folded) == ["Conv"] and OnnxGraph(folded).constants["bias"].tolist() == [0.0, 0.0, 0.0]
    assert OnnxGraph(folded).uses["w"] == 1  # the Shape that read the weight is gone
    assert np.array_equal(outputs(model, X)[0], outputs(folded, X)[0])


def test_fold_leaves_random_and_quantize_ops():
    text = f'''{HEADER} g (float[N, 4] x) => (float[N, 4] y) {{
        q = DequantizeLinear(qw, scale) y = Add(x, q) }}'''
    model = parse(text, qw=np.arange(4, dtype=np.int8), scale=np.array(0.5, np.float32))
    assert ops(fold_constants(model)) == ["DequantizeLinear", "Add"]


def test_static_shapes_become_constants_and_the_batch_stays():
    """A chunk's split point from the channel count (TorchScript's export of ``x.chunk(2, 1)``)."""
    text = f'''{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 2, 6, 6] y, int64[1] n) {{
        s = Shape(x) one = Constant <value_int = 1> () c = Gather(s, one) two = Constant <value_int = 2> ()
        half = Div(c, two) ends = Unsqueeze(half, zero) y = Slice(x, zero, ends, zero_one)
        n = Shape <start = 0, end = 1> (x) }}'''
    model = parse(text, zero=np.array([0], np.int64), zero_one=np.array([1], np.int64))
    rewritten = fold_constants(static_shapes(model))
    assert "Gather" not in ops(rewritten) and ops(rewritten).count("Shape") == 1  # the batch's Shape stays
    assert OnnxGraph(rewritten).constants["ends"].tolist() == [2]
    for a, b in zip(outputs(model, X), outputs(rewritten, X)):
        assert np.array_equal(a, b)


def test_split_to_sequence_read_at_constant_positions_is_a_split():
    text = f'''{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 2, 6, 6] y) {{
        seq = SplitToSequence <axis = 1> (x, two) a = SequenceAt(seq, zero) b = SequenceAt(seq, last)
        y = Sub(a, b) }}'''
    model = parse(text, two=np.array(2, np.int64), zero=np.array(0, np.int64), last=np.array(-1, np.int64))
    rewritten = sequence_splits(model)
    assert ops(rewritten) == ["Split", "Sub"] and OnnxGraph(rewritten).constants["seq.sizes"].tolist() == [2, 2]
    assert np.array_equal(outputs(model, X)[0], outputs(rewritten, X)[0])


def test_computed_flatten_becomes_flatten_and_other_reshapes_stay():
    """The torch.export-based exporter's ``x.view(x.size(0), -1)``; a reshape to (N, 2, -1) is not a flatten."""
    text = f'''{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 144] y, float[N, 2, 72] z) {{
        s = Shape <start = 0, end = 1> (x) flat = Concat <axis = 0> (s, minus) y = Reshape(x, flat)
        split = Concat <axis = 0> (s, two_minus) z = Reshape(x, split) }}'''
    model = parse(text, minus=np.array([-1], np.int64), two_minus=np.array([2, -1], np.int64))
    rewritten = flatten_computed_reshapes(model, [(1, 4, 6, 6)])
    assert ops(rewritten).count("Flatten") == 1 and ops(rewritten).count("Reshape") == 1
    for a, b in zip(outputs(model, X), outputs(rewritten, X)):
        assert np.array_equal(a, b)


def test_gemm_over_collapsed_rows_becomes_a_matmul_and_other_gemms_stay():
    """onnx-simplifier's Linear over the last axis: Reshape(x, [-1, K]) -> Gemm -> Reshape back. The second Gemm's
    result goes back to another layout ((N, 3, 2, 5): not x's rows), so it stays."""
    text = f'''{HEADER} g (float[N, 6, 4] x) => (float[N, 6, 5] y, float[N, 3, 2, 5] z) {{
        rows = Reshape(x, to_rows) h = Gemm <transB = 1> (rows, w, b) y = Reshape(h, back)
        rows2 = Reshape(x, to_rows) h2 = Gemm <transB = 1> (rows2, w, b) z = Reshape(h2, other) }}'''
    model = parse(text, to_rows=np.array([-1, 4], np.int64), back=np.array([-1, 6, 5], np.int64),
                  other=np.array([-1, 3, 2, 5], np.int64), w=rng.standard_normal((5, 4)).astype(np.float32),
                  b=rng.standard_normal(5).astype(np.float32))
    rewritten = gemm_over_last_axis(model)
    assert ops(rewritten).count("MatMul") == 1 and ops(rewritten).count("Gemm") == 1
    x = rng.standard_normal((3, 6, 4)).astype(np.float32)
    for a, b in zip(outputs(model, x), outputs(rewritten, x)):
        assert a.shape == b.shape and np.allclose(a, b, atol=1e-6)


def test_remove_unused_drops_dead_nodes_and_initializers():
    text = f'{HEADER} g (float[N] x) => (float[N] y) {{ dead = Neg(x) dead2 = Add(dead, c) y = Relu(x) }}'
    cleaned = remove_unused(parse(text, c=np.ones(1, np.float32)))
    assert ops(cleaned) == ["Relu"] and not cleaned.graph.initializer


def test_unshare_gives_every_reader_of_a_directly_shared_weight_its_own_copy_and_share_undoes_it():
    """onnxslim / onnx-simplifier / ORT deduplicate equal tensors: two Convs read one weight directly."""
    text = f'''{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 4, 6, 6] y) {{ h = Conv(x, w) y = Conv(h, w) }}'''
    model = parse(text, w=rng.standard_normal((4, 4, 1, 1)).astype(np.float32))
    unshared = unshare_constants(model)
    readers = [n.input[1] for n in unshared.graph.node]
    assert readers[0] == "w" and readers[1] != "w" and OnnxGraph(unshared).uses[readers[1]] == 1
    assert np.array_equal(outputs(model, X)[0], outputs(unshared, X)[0])
    assert [n.input[1] for n in model.graph.node] == ["w", "w"]  # the input proto is not changed
    shared = share_equal_copies(unshared)  # nothing sliced them apart: one tensor again
    assert [n.input[1] for n in shared.graph.node] == ["w", "w"] and len(shared.graph.initializer) == 1


def test_a_shared_weight_is_pruned_for_one_reader_without_changing_the_other():
    text = f'''{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 4, 6, 6] y) {{
        a = Conv(x, w) b = Conv(x, w) h = Add(a, b) r = Relu(h) y = Conv(r, w) }}'''
    w = rng.standard_normal((4, 4, 1, 1)).astype(np.float32)
    w[1] = 0  # the stream's channel 1 is made zero by both a and b; the last conv reads it with w[:, 1] live
    model = parse(text, w=w)
    result = prune_onnx(model, (1, 4, 6, 6), threshold=1e-6)
    kept = OnnxGraph(result.proto).constants
    last = kept[result.proto.graph.node[-1].input[1]]
    assert last.shape == (4, 3, 1, 1)  # channel 1 is dead at its producers: removed from the reader's copy
    assert np.allclose(outputs(model, X)[0], outputs(result.proto, X)[0], atol=1e-5)


def test_fused_conv_and_gemm_of_onnx_runtime_become_standard_ops():
    text = '''<ir_version: 8, opset_import: ["" : 17, "com.microsoft" : 1]> g (float[N, 4, 6, 6] x, float[N, 4, 6, 6] z)
        => (float[N, 4, 6, 6] y, float[N, 4, 6, 6] c, float[N, 3] g, float[N, 3] q, float[N, 3] e) {
        y = com.microsoft.FusedConv <activation = "Relu", pads = [1, 1, 1, 1]> (x, w, b, z)
        c = com.microsoft.FusedConv <activation = "Clip", activation_params = [0.0, 6.0], pads = [1, 1, 1, 1]> (x, w, b)
        f = Flatten(c) p = ReduceMean <axes = [1], keepdims = 0> (c)
        g = com.microsoft.FusedGemm <activation = "LeakyRelu", activation_alpha = 0.1, transB = 1> (f, m, mb)
        q = com.microsoft.BiasGelu (g, mb)
        e = com.microsoft.Gelu (q) }'''
    model = onnx.parser.parse_model(text)
    model.graph.initializer.extend(numpy_helper.from_array(v, k) for k, v in {
        "w": rng.standard_normal((4, 4, 3, 3)).astype(np.float32), "b": np.ones(4, np.float32),
        "m": rng.standard_normal((3, 144)).astype(np.float32), "mb": np.ones(3, np.float32)}.items())
    plain = plain_fused_ops(model)
    assert all(n.domain in ("", "ai.onnx") for n in plain.graph.node)
    assert {"Conv", "Gemm", "Add", "Relu", "Clip", "LeakyRelu", "Erf"} <= set(ops(plain))
    feeds = [X, rng.standard_normal(X.shape).astype(np.float32)]
    import onnxruntime

    def run(m):
        session = onnxruntime.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
        return session.run(None, {"x": feeds[0], "z": feeds[1]})
    for a, b in zip(run(model), run(plain)):
        assert np.allclose(a, b, atol=1e-5)


def test_a_model_exported_in_float16_prunes_in_float16(tmp_path):
    """The model itself in float16 through the exporter (what Ultralytics' export(half=True) writes), with a
    second output so small it is subnormal in float16: its one-step (6e-8) rounding differences are no
    change, measured against the smallest normal float16, not against its own largest value."""
    from lit.onnx.prune_file import worst_change

    class TwoHeads(nn.Module):
        def __init__(self):
            super().__init__()
            self.body, self.head = nn.Conv2d(3, 12, 3, padding=1), nn.Conv2d(12, 4, 1)

        def forward(self, x):
            y = self.head(torch.relu(self.body(x)))
            return y, y * 1e-7

    torch.manual_seed(0)
    model = TwoHeads().eval()
    with torch.no_grad():
        model.head.weight[:, :5] = 0
    x = torch.randn(1, 3, 8, 8)
    torch.onnx.export(model.half(), (x.half(),), str(tmp_path / "h.onnx"), dynamo=False, input_names=["x"])
    half = onnx.load(str(tmp_path / "h.onnx"))
    result = prune_onnx(half, None, threshold=1e-6)
    pruned = {k: v for k, v in OnnxGraph(result.proto).constants.items() if v.ndim == 4}
    assert sorted(v.shape[0] for v in pruned.values()) == [4, 7] and all(v.dtype == np.float16 for v in pruned.values())
    assert "float16" in result.result.proved_in
    step = np.float16(6e-8)
    assert worst_change([[np.array([step, 0], np.float16)]], [[np.array([0, step], np.float16)]]) < 1e-3
    assert worst_change([[np.array([1.0, 0], np.float32)]], [[np.array([0.5, 0], np.float32)]]) == 0.5


def test_a_float16_file_is_planned_in_float32_and_pruned_in_float16():
    from onnxconverter_common import float16

    model = _pieces_file("a, b = Split <axis = 1> (h, sizes)")
    half = float16.convert_float_to_float16(model, keep_io_types=True)
    assert low_precision(half) == "float16" and low_precision(model) is None
    twin = float32_twin(half)
    assert low_precision(twin) is None and len(twin.graph.node) == len(half.graph.node)
    assert np.allclose(outputs(twin, X)[0], outputs(half, X)[0], rtol=1e-2, atol=1e-2)
    result = prune_onnx(half, (1, 4, 6, 6), threshold=1e-6)
    pruned = OnnxGraph(result.proto).constants
    assert pruned["w0"].shape[0] == 5 and pruned["w0"].dtype == np.float16  # pruned, still float16
    assert "float16" in result.result.proved_in
    assert np.allclose(outputs(half, X)[0], outputs(result.proto, X)[0], atol=1e-2)


def test_nothing_to_remove_writes_the_file_as_given():
    model = _pieces_file("a, b = Split <axis = 1> (h, sizes)")
    for tensor in model.graph.initializer:  # revive the planted zeros
        if tensor.name in ("wa", "wb"):
            tensor.CopyFrom(numpy_helper.from_array(np.ones(numpy_helper.to_array(tensor).shape, np.float32), tensor.name))
    result = prune_onnx(model, (1, 4, 6, 6), threshold=1e-6)
    assert not result.result.plan.removes_anything
    assert result.proto.SerializeToString() == model.SerializeToString()


def _pieces_file(split_text: str) -> onnx.ModelProto:
    """Conv -> a split of its 8 channels -> a Conv on each piece; the second reader reads 2 of its columns
    as zero, the first reader 1."""
    text = f'''{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 3, 6, 6] y) {{
        h = Conv(x, w0) {split_text} ya = Conv(a, wa) yb = Conv(b, wb) y = Add(ya, yb) }}'''
    wa, wb = rng.standard_normal((3, 3, 1, 1)).astype(np.float32), rng.standard_normal((3, 5, 1, 1)).astype(np.float32)
    wa[:, 1] = 0
    wb[:, [0, 4]] = 0
    return parse(text, w0=rng.standard_normal((8, 4, 1, 1)).astype(np.float32), wa=wa, wb=wb,
                 sizes=np.array([3, 5], np.int64), starts=np.array([3], np.int64), ends=np.array([8], np.int64),
                 ends_a=np.array([3], np.int64), zero=np.array([0], np.int64), axis=np.array([1], np.int64))


@pytest.mark.parametrize("split_text", ["a, b = Split <axis = 1> (h, sizes)",
                                        "a = Slice(h, zero, ends_a, axis) b = Slice(h, starts, ends, axis)"])
def test_split_and_slice_along_channels_prune_each_piece(split_text):
    model = _pieces_file(split_text)
    result = prune_onnx(model, (1, 4, 6, 6), threshold=1e-6)
    pruned = OnnxGraph(result.proto)
    assert pruned.constants["w0"].shape[0] == 5  # 1 + 2 of the 8 channels removed, each from its own piece
    assert pruned.constants["wa"].shape[1] == 2 and pruned.constants["wb"].shape[1] == 3
    assert result.result.max_output_change < 1e-6
    assert np.allclose(outputs(model, X)[0], outputs(result.proto, X)[0], atol=1e-5)


class ParityNet(nn.Module):
    """What exporters write differently: a bias-less conv + BatchNorm, shared-looking zero biases, a
    chunk along the channels, a residual, x.view(x.size(0), -1) before a Linear."""

    def __init__(self):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1, bias=False), nn.BatchNorm2d(8), nn.ReLU())
        self.a = nn.Conv2d(4, 4, 3, padding=1)
        self.b = nn.Conv2d(4, 4, 3, padding=1)
        self.mix = nn.Conv2d(8, 8, 1)
        self.head = nn.Linear(8 * 4 * 4, 5)

    def forward(self, x):
        h = self.stem(x)
        left, right = h.chunk(2, 1)
        h = torch.cat([self.a(left), self.b(right)], 1) + h
        h = nn.functional.max_pool2d(self.mix(h), 2)
        return self.head(h.view(h.size(0), -1))


def parity_net() -> tuple[nn.Module, torch.Tensor]:
    torch.manual_seed(0)
    model = ParityNet().eval()
    with torch.no_grad():
        model.stem[1].running_mean.uniform_(-0.1, 0.1)
        model.mix.weight[:, [1, 6]] = 0  # two channels of the residual stream die in their one reader...
        model.head.weight.view(5, 8, 16)[:, 3] = 0  # ... and a filter of mix, read by the head only
        model.a.weight[:, 2] = 0  # a column of a piece of the chunk
    return model, torch.randn(1, 3, 8, 8)


def _export(model, x, path, how: str):
    names = dict(input_names=["input"], output_names=["output"])
    if how == "dynamo":
        torch.onnx.export(model, (torch.cat([x, x]),), str(path), dynamo=True, optimize=False, external_data=False,
                          dynamic_shapes=({0: torch.export.Dim("batch")},), **names)
    elif how == "dynamo-optimized":
        torch.onnx.export(model, (torch.cat([x, x]),), str(path), dynamo=True, external_data=False,
                          dynamic_shapes=({0: torch.export.Dim("batch")},), **names)
    else:
        torch.onnx.export(model, (x,), str(path), dynamo=False, do_constant_folding=how == "torchscript-folded",
                          opset_version=17, dynamic_axes={"input": {0: "batch"}, "output": {0: "batch"}}, **names)
    return onnx.load(str(path))


@pytest.mark.slow
@pytest.mark.parametrize("how", ["dynamo", "dynamo-optimized", "torchscript", "torchscript-folded"])
def test_onnx_prune_removes_what_the_torch_prune_removes_whichever_exporter(tmp_path, how):
    import lit

    model, x = parity_net()
    torch_result = lit.prune(model, x, threshold=1e-6, round_to=1)
    proto = _export(model, x, tmp_path / "net.onnx", how)
    onnx_result = prune_onnx(proto, None, threshold=1e-6)
    widths = lambda plan: sorted(len(k) for name, k in plan.keep_out.items() if plan.layers[name].kind.reads_channels)
    assert widths(onnx_result.result.plan) == widths(torch_result.plan)
    assert onnx_result.result.max_output_change < 1e-5
    before, after = (outputs(p, np.random.default_rng(3).standard_normal((3, 3, 8, 8)).astype(np.float32))[0]
                     for p in (proto, onnx_result.proto))
    assert np.abs(before - after).max() <= 1e-5 * np.abs(before).max()


def test_normalize_leaves_the_exported_file_equal(tmp_path):
    model, x = parity_net()
    proto = _export(model, x, tmp_path / "net.onnx", "dynamo")
    normal = normalize(proto, [(1, 3, 8, 8)])
    assert {"Shape", "Expand", "CastLike", "Constant", "SplitToSequence"}.isdisjoint(ops(normal))
    sample = np.random.default_rng(1).standard_normal((2, 3, 8, 8)).astype(np.float32)
    assert np.array_equal(outputs(proto, sample)[0], outputs(normal, sample)[0])


@pytest.mark.slow
def test_random_networks_exported_both_ways_prune_as_onnx_exactly_or_are_refused(tmp_path):
    """The ONNX side of the random-architecture property: each random network, written by both exporters
    (constant folding on and off), is pruned exactly (ONNX Runtime proof) or refused as bad input (exit 2)
    — never an internal error (exit 3)."""
    from lit.cli import main

    import random_nets

    codes, cases = [], 0
    for seed in range(6):
        model = random_nets.build(seed, 8)
        x = random_nets.example(seed)[:1]
        for how in ("dynamo", "torchscript", "torchscript-folded"):
            try:
                _export(model, x, tmp_path / f"{seed}-{how}.onnx", how)
            except Exception:  # the exporter's own refusal is not LIT's to test
                continue
            cases += 1
            code = main(["prune", str(tmp_path / f"{seed}-{how}.onnx"), "--thresh", "0.05",
                         "-o", str(tmp_path / f"{seed}-{how}.pruned.onnx")])
            codes.append(code)
    assert cases >= 12 and set(codes) <= {0, 2}, codes
    assert codes.count(0) >= cases // 2, codes


def _residual_branch(end: str, w2: np.ndarray, scale: np.ndarray | None = None):
    """x -> Conv (the skip); a branch Conv (w2, bias b2) -> Relu [-> Mul by ``scale``] -> ``end`` with the skip."""
    scaled = "r = Relu(c2) s = Mul(r, scale)" if scale is not None else "r = Relu(c2) s = Identity(r)"
    joined = {"add": "y = Add(skip, s)", "concat": "y = Concat <axis = 1> (skip, s)"}[end]
    text = (f"{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 4, 6, 6] y) {{ skip = Conv <pads = [1, 1, 1, 1]> "
            f"(x, w1, b1) c2 = Conv <pads = [1, 1, 1, 1]> (skip, w2, b2) {scaled} {joined} }}")
    if end == "concat":
        text = text.replace("=> (float[N, 4, 6, 6] y)", "=> (float[N, 8, 6, 6] y)")
    given = {"w1": rng.standard_normal((4, 4, 3, 3)).astype(np.float32), "b1": rng.standard_normal(4).astype(np.float32),
             "w2": w2, "b2": np.array([0.5, -1.0, 2.0, 0.0], np.float32)}
    if scale is not None:
        given["scale"] = scale
    return parse(text, **given)


@pytest.mark.parametrize("scale", [None, np.array([2.0, 1.0, 3.0, 1.0], np.float32).reshape(4, 1, 1)])
def test_a_branch_of_zero_weights_is_its_bias_added_to_the_skip(scale):
    """Pattern: a Conv whose weights are all zero (a silent stub's reader, BatchNorm folded), through a Relu (and a
    per-channel Mul), into an Add beside the skip. Rewrite: the Add reads the constant relu(b2) [* scale], shape
    (1, 4, 1, 1); the branch's Conv goes. Checked in ONNX Runtime at two batch sizes."""
    from lit.onnx.constant_branches import drop_constant_branches

    model = _residual_branch("add", np.zeros((4, 4, 3, 3), np.float32), scale)
    rewritten, count = drop_constant_branches(model)
    assert count == 1 and ops(rewritten) == ["Conv", "Add"]
    constant = OnnxGraph(rewritten).constants[rewritten.graph.node[1].input[1]]
    expected = np.maximum([0.5, -1.0, 2.0, 0.0], 0) * (1 if scale is None else scale.reshape(-1))
    assert constant.shape == (1, 4, 1, 1) and np.allclose(constant.reshape(-1), expected)
    for x in (X, X[:1]):
        assert np.allclose(outputs(model, x)[0], outputs(rewritten, x)[0], atol=1e-6)


def test_a_branch_is_kept_where_its_weights_are_not_zero_or_its_constant_is_concatenated():
    """Check: a live weight computes something; a constant that a Concat reads would need its full shape."""
    from lit.onnx.constant_branches import drop_constant_branches

    live = _residual_branch("add", rng.standard_normal((4, 4, 3, 3)).astype(np.float32))
    concatenated = _residual_branch("concat", np.zeros((4, 4, 3, 3), np.float32))
    spatial = _residual_branch("add", np.zeros((4, 4, 3, 3), np.float32),
                               rng.standard_normal((4, 6, 6)).astype(np.float32))  # varies along H, W too
    for model in (live, concatenated, spatial):
        assert drop_constant_branches(model) == (model, 0)


def _computed_view(sizes: str):
    """Reshape(x, Concat(...)) with x (N, S, 32), N and S dynamic, its sizes computed from Shape(x) as ``sizes``."""
    text = (f"{HEADER} g (float[N, S, 32] x) => (float[A, B, C, D] y) {{ s = Shape(x) "
            "n = Slice(s, zero, one) l = Slice(s, one, two) four = Constant <value_ints = [4]> () "
            f"eight = Constant <value_ints = [8]> () {sizes} y = Reshape(x, shape) }}")
    return parse(text, zero=np.array([0], np.int64), one=np.array([1], np.int64), two=np.array([2], np.int64))


def test_a_view_computed_from_the_dynamic_dims_becomes_constant_sizes():
    """Pattern: Reshape(x, Concat(Shape(x)[0], Shape(x)[1], 4, 8)), x's batch and length dynamic (an attention's
    view). Check: at the planned sizes and with each dynamic dim one larger, the sizes are x's own dims 0 and 1 and
    the literals. Rewrite: the constant [0, 0, 4, 8] (and the computing nodes go); the same outputs at other
    sizes. Two entries that follow neither (N*4, S*4) stay computed."""
    from lit.onnx.rewrites import computed_sizes_as_constants

    model = _computed_view("shape = Concat <axis = 0> (n, l, four, eight)")
    rewritten = computed_sizes_as_constants(model, [(1, 5, 32)])
    assert ops(rewritten) == ["Reshape"]
    assert OnnxGraph(rewritten).constants[rewritten.graph.node[0].input[1]].tolist() == [0, 0, 4, 8]
    for shape in ((1, 5, 32), (3, 7, 32)):
        x = rng.standard_normal(shape).astype(np.float32)
        assert np.array_equal(outputs(model, x)[0], outputs(rewritten, x)[0])
    both = _computed_view("n4 = Mul(n, four) l4 = Mul(l, four) unit = Constant <value_ints = [1]> () "
                          "pair = Constant <value_ints = [2]> () shape = Concat <axis = 0> (n4, l4, unit, pair)")
    x = rng.standard_normal((3, 7, 32)).astype(np.float32)
    assert outputs(both, x)[0].shape == (12, 28, 1, 2)  # a valid view, whose sizes follow neither dim
    assert computed_sizes_as_constants(both, [(1, 5, 32)]) is both


def test_a_per_channel_scale_after_a_layer_is_folded_into_it():
    """Pattern: Mul by a per-channel constant after a Conv, and after a channels-last MatMul, its bias Add and the
    Transpose back (ConvNeXt's layer scale). Rewrite: the layer's rows (columns) and bias scaled, the Mul gone.
    Check: a scale that varies along the spatial dims, or on an axis that is not the layer's channels, or a
    layer output read twice, is left as it is. Same outputs in ONNX Runtime."""
    from lit.onnx.fusion import fold_channel_scales

    w, b = rng.standard_normal((4, 4, 3, 3)).astype(np.float32), rng.standard_normal(4).astype(np.float32)
    conv = (f"{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 4, 6, 6] y) {{ c = Conv <pads = [1, 1, 1, 1]> (x, w, b) "
            "m = Mul(c, s) y = Relu(m) }")
    scaled = parse(conv, w=w, b=b, s=np.array([2.0, -1.0, 0.5, 3.0], np.float32).reshape(4, 1, 1))
    folded, count = fold_channel_scales(scaled)
    assert count == 1 and ops(folded) == ["Conv", "Relu"]
    assert np.allclose(outputs(scaled, X)[0], outputs(folded, X)[0], atol=1e-5)
    spatial = parse(conv, w=w, b=b, s=rng.standard_normal((4, 6, 6)).astype(np.float32))
    twice = parse(conv.replace("y = Relu(m) }", "y = Add(m, c) }"), w=w, b=b,
                  s=np.array([2.0, -1.0, 0.5, 3.0], np.float32).reshape(4, 1, 1))
    for model in (spatial, twice):
        assert fold_channel_scales(model) == (model, 0)
    linear = (f"{HEADER} g (float[N, 4, 6, 6] x) => (float[N, 5, 6, 6] y) {{ t = Transpose <perm = [0, 2, 3, 1]> (x) "
              "m = MatMul(t, w) a = Add(m, b) back = Transpose <perm = [0, 3, 1, 2]> (a) l = Mul(back, s) y = Relu(l) }")
    given = dict(w=rng.standard_normal((4, 5)).astype(np.float32), b=rng.standard_normal(5).astype(np.float32))
    layer_scale = parse(linear, **given, s=rng.standard_normal((5, 1, 1)).astype(np.float32))
    folded, count = fold_channel_scales(layer_scale)
    assert count == 1 and "Mul" not in ops(folded)
    assert np.allclose(outputs(layer_scale, X)[0], outputs(folded, X)[0], atol=1e-5)
    wrong_axis = parse(linear, **given, s=rng.standard_normal((6, 1)).astype(np.float32))  # along H
    assert fold_channel_scales(wrong_axis) == (wrong_axis, 0)


def test_a_bias_that_is_not_per_channel_keeps_the_scale_out_of_the_layer():
    """Check: Conv -> Add of a (1, 1, 4) constant (as many numbers as channels, but along W) -> Mul by a per-channel
    scale: folding would scale the wrong axis, so nothing is folded; a (4, 1, 1) bias folds with the scale."""
    from lit.onnx.fusion import fold_channel_scales

    text = (f"{HEADER} g (float[N, 4, 4, 4] x) => (float[N, 4, 4, 4] y) {{ c = Conv <pads = [1, 1, 1, 1]> (x, w) "
            "a = Add(c, b) m = Mul(a, s) y = Relu(m) }")
    given = dict(w=rng.standard_normal((4, 4, 3, 3)).astype(np.float32),
                 s=np.array([2.0, -1.0, 0.5, 3.0], np.float32).reshape(4, 1, 1))
    along_w = parse(text, **given, b=rng.standard_normal((1, 1, 4)).astype(np.float32))
    assert fold_channel_scales(along_w) == (along_w, 0)
    per_channel = parse(text, **given, b=rng.standard_normal((4, 1, 1)).astype(np.float32))
    folded, count = fold_channel_scales(per_channel)
    assert count == 1 and ops(folded) == ["Conv", "Add", "Relu"]
    x = rng.standard_normal((2, 4, 4, 4)).astype(np.float32)
    assert np.allclose(outputs(per_channel, x)[0], outputs(folded, x)[0], atol=1e-5)


def test_a_gemm_bias_that_varies_along_the_rows_is_neither_scaled_nor_taken_for_a_constant_branch():
    """Check: a Gemm's C of shape (4, 1) (or the output's full shape) is not one number per output channel: the
    scale after it stays a Mul, and a zero-weight Gemm with such a C is not read as a per-channel constant (it was
    an internal error in the export)."""
    from lit.onnx.constant_branches import drop_constant_branches
    from lit.onnx.fusion import fold_channel_scales

    text = (f"{HEADER} g (float[4, 4] x) => (float[4, 4] y) {{ m = Gemm(x, w, c) s = Mul(m, k) r = Relu(s) "
            "y = Add(r, x) }")
    scale = np.array([2.0, -1.0, 0.5, 3.0], np.float32)
    rows = parse(text, w=rng.standard_normal((4, 4)).astype(np.float32),
                 c=rng.standard_normal((4, 1)).astype(np.float32), k=scale)
    assert fold_channel_scales(rows) == (rows, 0)
    full = parse(text, w=np.zeros((4, 4), np.float32), c=rng.standard_normal((4, 4)).astype(np.float32), k=scale)
    assert drop_constant_branches(full) == (full, 0)
