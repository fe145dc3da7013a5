"""Issue 39 through the ONNX door: the layer kinds LIT prunes in torch (GroupNorm in whole groups, InstanceNorm,
pixel_shuffle, a Linear after a flatten) prune the same from either exporter's file and from its onnxslim and ONNX
Runtime rewrites, proved in ONNX Runtime on the files themselves."""
from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
from torch import nn

import lit
from lit.onnx.prune_file import prune_onnx
from lit.onnx.runtime import run_values

from layer_kind_models import LeNet, plant_dead_heads, plant_dead_mlp_units, tiny_transformer, transformers_module


class NormNet(nn.Module):
    def __init__(self, norm: nn.Module):
        super().__init__()
        self.a, self.norm, self.b = nn.Conv2d(3, 16, 3, padding=1), norm, nn.Conv2d(16, 8, 1)

    def forward(self, x):
        return self.b(torch.relu(self.norm(self.a(x))))


class ShuffleNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Conv2d(3, 16, 1), nn.Conv2d(4, 2, 1)

    def forward(self, x):
        return self.b(torch.pixel_shuffle(self.a(x), 2))


def _case(kind: str):
    """(model, example, a layer whose output width the prune changes) with unread channels planted."""
    torch.manual_seed(0)
    if kind == "lenet":
        model = LeNet().eval()
        with torch.no_grad():
            model.f1.weight[:, :16 * 3] = 0  # the 4x4 columns of c2's channels 0, 1, 2
        return model, torch.randn(1, 1, 28, 28), "c2"
    if kind == "pixel_shuffle":
        model = ShuffleNet().eval()
        with torch.no_grad():
            model.b.weight[:, 1] = 0  # shuffled channel 1: conv channels 4..7
        return model, torch.randn(1, 3, 6, 6), "a"
    norm = nn.GroupNorm(4, 16) if kind.startswith("group_norm") else nn.InstanceNorm2d(16, affine=True)
    model = NormNet(norm).eval()
    with torch.no_grad():
        if kind != "group_norm_as_initialized":  # weight 1, bias 0: onnxslim drops GroupNorm's Mul and Add
            model.norm.weight.uniform_(0.5, 1.5)
            model.norm.bias.uniform_(-0.5, 0.5)
        model.b.weight[:, 4:8] = 0  # group 1 unread
        model.b.weight[:, 9] = 0  # one channel of group 2 (InstanceNorm: it goes too)
    return model, torch.randn(1, 3, 8, 8), "a"


def _forms(plain, path):
    import onnxruntime
    import onnxslim

    def ort(level):
        options = onnxruntime.SessionOptions()
        options.graph_optimization_level = level
        options.optimized_model_filepath = str(path)
        onnxruntime.InferenceSession(plain.SerializeToString(), options, providers=["CPUExecutionProvider"])
        return onnx.load(str(path))

    return {"plain": plain, "onnxslim": onnxslim.slim(plain),
            "ort-extended": ort(onnxruntime.GraphOptimizationLevel.ORT_ENABLE_EXTENDED)}


@pytest.mark.parametrize("kind", ["group_norm", "group_norm_as_initialized", "instance_norm", "pixel_shuffle", "lenet"])
@pytest.mark.parametrize("dynamo", [False, True])
def test_a_layer_kind_prunes_from_every_onnx_form_as_from_torch(tmp_path, kind, dynamo):
    pytest.importorskip("onnxslim")
    model, x, layer = _case(kind)
    from_torch = lit.prune(model, x, threshold=1e-6)
    assert getattr(from_torch.model, layer).out_channels < getattr(model, layer).out_channels
    kept = sorted(m.weight.shape[0] for m in from_torch.model.modules() if isinstance(m, nn.Conv2d))
    path = tmp_path / "model.onnx"
    torch.onnx.export(model, (x,), str(path), dynamo=dynamo, opset_version=18 if dynamo else 17)
    sample = np.random.default_rng(1).standard_normal(tuple(x.shape)).astype(np.float32)
    for name, form in _forms(onnx.load(str(path)), tmp_path / "optimized.onnx").items():
        result = prune_onnx(form, None, threshold=1e-6)
        widths = sorted(t.dims[0] for t in result.proto.graph.initializer if len(t.dims) == 4)
        assert widths == kept, (name, widths)  # every conv keeps as many filters as torch's prune keeps
        before, after = (run_values(p, [sample], [p.graph.output[0].name])[0][0] for p in (form, result.proto))
        assert np.abs(before - after).max() <= 1e-4 * max(1.0, np.abs(before).max()), name


def _matrix_shapes(proto) -> list[tuple[int, ...]]:
    """The file's constant matrices (q, k, v and the output projection), each shape sorted: a MatMul's (in, out)
    and a Gemm's (out, in) read alike."""
    return sorted(tuple(sorted(t.dims)) for t in proto.graph.initializer if len(t.dims) == 2)


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("dynamo", [False, True])
def test_attention_heads_go_whole_from_the_onnx_file(tmp_path, fused, dynamo):
    """Heads split by a Reshape with literal sizes, attention's MatMuls and Softmax: a head whose output-projection
    columns are zero goes with its q, k and v rows, the Reshapes' literals written anew (ONNX Runtime's FusedMatMul
    too). The dynamo exporter's SDPA folds the heads into the batch dim for k ((N, heads, ..) -> (N*heads, ..) and
    back, here at batch 2): the heads follow there too, once per sample."""
    from layer_kind_models import HeadsAttention

    torch.manual_seed(0)
    model = HeadsAttention(fused=fused).eval()
    with torch.no_grad():
        model.o.weight[:, 8:16] = 0  # head 1 of 4 contributes nothing
        model.o.weight[:, 20] = 0  # one column of head 2: a part of a head never goes
    x = torch.randn(2, 5, 32)
    path = tmp_path / "attention.onnx"
    torch.onnx.export(model, (x,), str(path), dynamo=dynamo, opset_version=18 if dynamo else 17)
    sample = np.random.default_rng(1).standard_normal(tuple(x.shape)).astype(np.float32)
    for name, form in _forms(onnx.load(str(path)), tmp_path / "optimized.onnx").items():
        result = prune_onnx(form, None, threshold=1e-6)
        before, after = (run_values(p, [sample], [p.graph.output[0].name])[0][0] for p in (form, result.proto))
        assert np.abs(before - after).max() <= 1e-4 * max(1.0, np.abs(before).max()), name
        expected = [(24, 32)] * 4  # q, k, v rows and o columns of head 1
        assert _matrix_shapes(result.proto) == expected, (name, _matrix_shapes(result.proto))


@pytest.mark.parametrize("cls, bidirectional, layers", [(nn.LSTM, False, 1), (nn.GRU, True, 1), (nn.LSTM, True, 2)])
@pytest.mark.parametrize("dynamo", [False, True])
def test_recurrent_hidden_units_go_from_the_onnx_file(tmp_path, cls, bidirectional, layers, dynamo):
    """ONNX LSTM / GRU nodes (gates in ONNX's order, the TorchScript exporter's zero state expanded to the batch):
    a hidden unit neither the next layer nor its own recurrence reads goes, W, R, B and hidden_size written anew,
    as many as the torch prune removes; units still read by the recurrence stay."""
    from layer_kind_models import Recurrent, plant_recurrent

    torch.manual_seed(0)
    model = plant_recurrent(Recurrent(cls, bidirectional, layers).eval())
    x = torch.randn(2, 6, 8)
    assert lit.prune(model, x, threshold=1e-6).model.rnn.hidden_size == 12
    path = tmp_path / "recurrent.onnx"
    torch.onnx.export(model, (x,), str(path), dynamo=dynamo, opset_version=18 if dynamo else 17)
    plain = onnx.load(str(path))
    assert sum(n.op_type == cls.__name__ for n in plain.graph.node) == layers
    result = prune_onnx(plain, None, threshold=1e-6)
    hidden = [a.i for n in result.proto.graph.node if n.op_type == cls.__name__ for a in n.attribute
              if a.name == "hidden_size"]
    assert hidden == [12] * layers
    sample = np.random.default_rng(1).standard_normal(tuple(x.shape)).astype(np.float32)
    before, after = (run_values(p, [sample], [p.graph.output[0].name])[0][0] for p in (plain, result.proto))
    assert np.abs(before - after).max() <= 1e-4 * max(1.0, np.abs(before).max())


def test_writing_back_an_unpruned_import_gives_the_file_its_own_numbers(tmp_path):
    """write_back with the imported layers as they are: every tensor and every size it writes (the GroupNorm's
    reshapes and norm, the LSTM's gates in ONNX's order) comes out as the file had it, input by input (a zero
    initial state as the op's default), so what changes in a pruned file is the prune alone."""
    from lit.onnx.access import OnnxGraph
    from lit.onnx.prune_file import open_onnx
    from lit.onnx.write_back import write_back

    from layer_kind_models import Recurrent

    cases = (("group_norm", *_case("group_norm")[:2]), ("lstm", Recurrent(nn.LSTM, True).eval(), torch.randn(2, 6, 8)))
    for name, model, x in cases:
        path = tmp_path / f"{name}.onnx"
        torch.onnx.export(model, (x,), str(path), dynamo=True, opset_version=18)
        opened = open_onnx(onnx.load(str(path)), None)
        written = write_back(opened.work, opened.imported, opened.imported.module, opened.example)
        before, after = OnnxGraph(opened.work).constants, OnnxGraph(written).constants
        old_nodes, new_nodes = list(opened.work.graph.node), list(written.graph.node)
        assert [n.op_type for n in old_nodes] == [n.op_type for n in new_nodes]
        for old, new in zip(old_nodes, new_nodes):
            for a, b in zip(old.input, new.input):
                if a in before and b == "" and old.op_type in ("LSTM", "GRU"):
                    assert not before[a].any()  # a zero initial state is left to the op's default (zeros)
                elif a in before:
                    np.testing.assert_allclose(after[b], before[a], rtol=1e-6, atol=1e-7, err_msg=f"{name} {old.op_type}")


@pytest.mark.parametrize("simplify", [False, True])
def test_heads_go_from_a_dynamic_batch_file_whose_sizes_read_the_batch(tmp_path, simplify):
    """The TorchScript exporter with a dynamic batch writes each view's sizes as Concat(Shape(x)[0], constants):
    the constants are rewritten (the batch stays computed), so heads go as from a static file, and from the file
    onnxslim makes of it."""
    from layer_kind_models import HeadsAttention

    torch.manual_seed(0)
    model = HeadsAttention().eval()
    with torch.no_grad():
        model.o.weight[:, 8:16] = 0  # head 1 of 4 contributes nothing
    x = torch.randn(2, 5, 32)
    path = tmp_path / "attention.onnx"
    torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17, input_names=["input"],
                      dynamic_axes={"input": {0: "batch"}})
    form = onnx.load(str(path))
    if simplify:
        import onnxslim

        form = onnxslim.slim(form)
    result = prune_onnx(form, (2, 5, 32), threshold=1e-6)
    for batch in (1, 3):  # the written file still takes any batch
        sample = np.random.default_rng(batch).standard_normal((batch, 5, 32)).astype(np.float32)
        before, after = (run_values(p, [sample], [p.graph.output[0].name])[0][0] for p in (form, result.proto))
        assert np.abs(before - after).max() <= 1e-4 * max(1.0, np.abs(before).max())
    assert _matrix_shapes(result.proto) == [(24, 32)] * 4


def test_two_linears_sharing_one_bias_tensor_after_ort_prune_from_its_rewrite(tmp_path):
    """ONNX Runtime's BASIC rewrite shares equal initializers (two MLPs' zero biases, timm's init) and writes each
    channels-last Linear as Reshape -> Gemm -> Reshape; LIT reads that back as MatMul + Add with one bias row for
    both (it wrote the row twice under one name, and the pruned file failed ORT's load: an internal error)."""
    import onnxruntime

    class TwoMlps(nn.Module):
        def __init__(self):
            super().__init__()
            self.f1, self.f2, self.g1, self.g2 = nn.Linear(8, 16), nn.Linear(16, 8), nn.Linear(8, 16), nn.Linear(16, 8)

        def forward(self, x):
            x = x + self.f2(torch.relu(self.f1(x)))
            return x + self.g2(torch.relu(self.g1(x)))

    torch.manual_seed(0)
    model = TwoMlps().eval()
    with torch.no_grad():
        for layer in (model.f1, model.g1):
            layer.bias.zero_()  # equal: ORT keeps one of them
        model.f2.weight[:, :4] = 0  # 4 hidden units of the first MLP read by nobody
        model.g2.weight[:, 4:8] = 0
    x = torch.randn(1, 5, 8)
    path, optimized = tmp_path / "mlps.onnx", tmp_path / "basic.onnx"
    torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17)
    options = onnxruntime.SessionOptions()
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_BASIC
    options.optimized_model_filepath = str(optimized)
    onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    form = onnx.load(str(optimized))
    result = prune_onnx(form, None, threshold=1e-6)
    assert _matrix_shapes(result.proto) == [(8, 12)] * 4  # each MLP keeps 12 of its 16 hidden units
    sample = np.random.default_rng(1).standard_normal((1, 5, 8)).astype(np.float32)
    before, after = (run_values(p, [sample], [p.graph.output[0].name])[0][0] for p in (form, result.proto))
    assert np.abs(before - after).max() <= 1e-4 * max(1.0, np.abs(before).max())


class _Positional(nn.Module):
    """A Hugging Face model called with its inputs by position, as torch.onnx.export calls it; its first output."""

    def __init__(self, model: nn.Module, names: list[str]):
        super().__init__()
        self.model, self.names = model, names

    def forward(self, *inputs):
        return self.model(**dict(zip(self.names, inputs)))[0]


@pytest.mark.parametrize("arch, dynamo, dynamic", [("bert", False, False), ("bert", False, True), ("gpt2", True, False),
                                                   ("vit", True, False)])
def test_a_hugging_face_file_loses_the_heads_and_units_its_torch_model_loses(tmp_path, arch, dynamo, dynamic):
    """BERT's file takes two integer inputs (token ids, a 0/1 mask; the proofs draw ids below the embedding's size)
    and masks its scores with Where; exported with a dynamic batch and length its views are computed from the
    inputs' shapes (read as constant sizes that copy those dims) and its position ids' length is left open by ONNX
    shape inference (completed by one ONNX Runtime run). The dynamo exporter's attention folds the heads into the
    batch dim ((N, heads, ..) -> (N*heads, ..) and back), GPT-2's adds a constant causal mask and splits q, k, v on
    the last dim. Each file's layers lose the parameters the torch prune removes (two dead heads and 16 MLP units per layer),
    exact."""
    if transformers_module() is None:
        pytest.skip("transformers is not installed")
    torch.manual_seed(0)
    model, example = tiny_transformer(arch)
    with torch.no_grad():  # HF's zero biases would be shared (TorchScript) or dropped (dynamo) by the exporters
        for name, value in model.named_parameters():
            if name.endswith("bias"):
                value.uniform_(-0.5, 0.5)
    plant_dead_mlp_units(model, 16)
    plant_dead_heads(model)
    removed_in_torch = (lambda r: r.params_before - r.params_after)(lit.prune(model, example, threshold=1e-6))
    path = tmp_path / f"{arch}.onnx"
    axes = {name: {0: "batch", 1: "length"} for name in example} if dynamic else None
    torch.onnx.export(_Positional(model, list(example)).eval(), tuple(example.values()), str(path),
                      input_names=list(example), dynamo=dynamo, dynamic_axes=axes)
    given = onnx.load(str(path))
    done = prune_onnx(given, [tuple(v.shape) for v in example.values()] if dynamic else None, threshold=1e-6)
    assert done.result.params_before - done.result.params_after == removed_in_torch
    assert done.result.self_check_error < 1e-5
    assert [i.type.tensor_type.elem_type for i in done.proto.graph.input] == \
        [i.type.tensor_type.elem_type for i in given.graph.input]
    shape = (3, 11) if dynamic else None  # another batch and length where the file takes them
    fresh = [(v.to(torch.long) if not v.is_floating_point() else torch.randn_like(v)) for v in example.values()]
    fresh = [torch.randint(0, 100, shape or v.shape) if name == "input_ids" else
             (torch.ones(shape, dtype=v.dtype) if shape else v) for name, v in zip(example, fresh)]
    feed = [v.numpy() for v in fresh]
    names = [o.name for o in given.graph.output]
    before, after = (run_values(p, [feed], names)[0][0] for p in (given, done.proto))
    assert np.abs(before - after).max() <= 1e-4 * max(1.0, np.abs(before).max())


def test_an_integer_input_is_drawn_within_the_table_it_indexes():
    """The proofs' draws (lit.onnx.file_inputs.feeds): token ids read by a Gather on a 50-row table, through a
    Cast, stay below 50; an integer input no Gather reads (a mask) is 0/1; a float input is a normal draw."""
    from onnx import TensorProto, helper, numpy_helper

    from lit.onnx.access import OnnxGraph
    from lit.onnx.file_inputs import feeds, index_bound

    table = numpy_helper.from_array(np.ones((50, 4), np.float32), "table")
    nodes = [helper.make_node("Cast", ["ids"], ["ids64"], to=TensorProto.INT64),
             helper.make_node("Gather", ["table", "ids64"], ["emb"]),
             helper.make_node("Cast", ["mask"], ["maskf"], to=TensorProto.FLOAT),
             helper.make_node("Unsqueeze", ["maskf", "axes"], ["mask3"]),
             helper.make_node("Mul", ["emb", "mask3"], ["masked"]),
             helper.make_node("Add", ["masked", "x"], ["y"])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("ids", TensorProto.INT32, [2, 7]),
                                           helper.make_tensor_value_info("mask", TensorProto.INT64, [2, 7]),
                                           helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 7, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
                              [table, numpy_helper.from_array(np.array([2], np.int64), "axes")])
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    assert index_bound(OnnxGraph(proto), "ids") == 50 and index_bound(OnnxGraph(proto), "mask") is None
    for ids, mask, x in feeds(proto, [(2, 7), (2, 7), (2, 7, 4)]):
        assert ids.dtype == np.int32 and 0 <= ids.min() and ids.max() < 50 and len(np.unique(ids)) > 2
        assert mask.dtype == np.int64 and set(np.unique(mask)) <= {0, 1}
        assert x.dtype == np.float32 and x.std() > 0.5


@pytest.mark.parametrize("batch_first", [True, False])
@pytest.mark.parametrize("dynamo", [False, True])
def test_multihead_attention_exported_at_batch_one_loses_a_dead_head(tmp_path, batch_first, dynamo):
    """nn.MultiheadAttention's exports split the packed projection into (3, E) and pick q, k and v from it, then
    split each into (heads, head size): the parts are tied position by position (the head a part's units fall in
    is the same in q, k and v), the heads follow, and the written file's sizes are computed anew. Exported at
    batch 1, as a model is deployed; at a larger fixed batch the exports merge the batch with the heads in one
    reshape, and the heads are kept (docs/layer-kinds.md). With a dynamic batch (the TorchScript exporter's file,
    batch-first) the views' computed sizes become constant ones that copy the batch or hold -1."""
    from layer_kind_models import MultiheadAttentionNet

    torch.manual_seed(0)
    model = MultiheadAttentionNet(batch_first=batch_first).eval()
    with torch.no_grad():
        model.attn.out_proj.weight[:, 8:16] = 0  # head 1 of 4 writes nothing
    x = torch.randn(1, 5, 32) if batch_first else torch.randn(5, 1, 32)
    path = tmp_path / "mha.onnx"
    torch.onnx.export(model, (x,), str(path), dynamo=dynamo, input_names=["x"],
                      dynamic_axes=None if dynamo or not batch_first else {"x": {0: "batch"}})
    given = onnx.load(str(path))
    done = prune_onnx(given, None, threshold=1e-6)
    assert [g.width_after for g in done.result.plan.groups if g.width_before == 96] == [72]
    sample = np.random.default_rng(1).standard_normal(tuple(x.shape)).astype(np.float32)
    before, after = (run_values(p, [sample], [p.graph.output[0].name])[0][0] for p in (given, done.proto))
    assert np.abs(before - after).max() <= 1e-4 * max(1.0, np.abs(before).max())
