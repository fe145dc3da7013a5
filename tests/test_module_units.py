"""Issue 37: every module has a test of its own behaviour. These are the modules the end-to-end tests reached
only through others: each test here calls the module directly and asserts what it promises."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from torch import nn

from lit.apply.pruning import prune
from lit.apply.surgery import apply_plan
from lit.cost.timing import blocked, in_blocks
from lit.errors import LitError
from lit.families import BATCH_NORMS, CONVS, DENSE_LAYERS
from lit.formats.atomic import atomic_write, atomic_write_text, check_output, derived_path
from lit.formats.loaded import LoadedModel, refuse_nonfinite, require_module
from lit.formats.onnx_files import external_locations
from lit.formats.torch_files import is_torchscript, load_torch
from lit.formats.user_code import attach_architecture
from lit.graph.channels import UnionFind
from lit.graph.example_tracer import ExampleTracer
from lit.models import build
from lit.modes import attributes_restored, evaluating
from lit.plan.prune_plan import PrunePlan
from lit.presentation import kept_lines, members_text, summary_lines
from lit.sparsity.class_costs import ClassCosts
from lit.sparsity.classes import ClassParts

from zoo import TinyUNet


def planted_unet():
    torch.manual_seed(0)
    model = TinyUNet().eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.Conv2d) and m.in_channels > 3:
                m.weight[:, : m.in_channels // 4] = 0
    return model, torch.randn(1, 3, 32, 32)


def test_atomic_writes_leave_the_old_file_whole_when_writing_fails(tmp_path):
    target = tmp_path / "out.txt"
    atomic_write_text(target, "first")

    def fails(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(target, fails)
    assert target.read_text() == "first" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]
    assert derived_path(tmp_path / "m.pt", "pruned") == tmp_path / "m.pruned.pt"
    with pytest.raises(LitError, match="exists"):
        check_output(target, [tmp_path / "m.pt"], force=False)
    (tmp_path / "m.pt").write_bytes(b"model")
    with pytest.raises(LitError, match="is the input file"):
        check_output(tmp_path / "m.pt", [tmp_path / "m.pt"], force=True)  # never the input


def test_evaluating_and_attributes_restored_give_the_callers_model_back():
    model = nn.Sequential(nn.Conv2d(1, 2, 1), nn.Dropout())
    model.train()
    model[1].eval()
    with evaluating(model):
        assert not model.training and not model[0].training
    assert model.training and model[0].training and not model[1].training
    model.cache = None
    with attributes_restored(model):
        model.cache = "set by forward"
    assert model.cache is None


def test_a_plan_round_trips_through_json_and_reshapes_a_fresh_model():
    model, x = planted_unet()
    result = prune(model, x, 1e-6, 1)
    plan = PrunePlan.from_json(json.loads(json.dumps(result.plan.to_json())))
    assert plan.keep == result.plan.keep and plan.keep_out == result.plan.keep_out
    torch.manual_seed(1)
    fresh = apply_plan(TinyUNet().eval(), plan)
    fresh.load_state_dict(result.model.state_dict())
    assert torch.allclose(fresh(x), result.model(x))
    with pytest.raises(LitError, match="not a LIT prune plan"):
        PrunePlan.from_json({"layers": {"a": {}}})


def test_a_prune_summary_and_the_reasons_nothing_was_removed():
    model, x = planted_unet()
    result = prune(model, x, 1e-6, 1)
    lines = summary_lines(result)
    assert any("% removed" in line for line in lines) and "exact" in lines[-1]
    kept = kept_lines(result.plan, 1e-6)
    assert kept[0].startswith("nothing removed: ") and any("kept whole" in line for line in kept)
    assert members_text(["a", "b", "c", "d"], 2) == "a, b +2 more"


def test_paired_timing_runs_each_candidate_and_gives_each_a_time():
    calls = {"fast": 0, "slow": 0}

    def run(name, n):
        def work():
            calls[name] += 1
            sum(range(n))
        return work

    times = blocked({"fast": run("fast", 10), "slow": run("slow", 200_000)}, repeats=5)
    assert set(times) == {"fast", "slow"} and times["slow"] > times["fast"] > 0
    assert calls["fast"] == calls["slow"] >= 5


def test_blocks_open_their_candidate_afresh_and_one_is_alive_at_a_time():
    """file_latencies' sessions: each block opens its own and drops it before the next block opens another (two
    ORT sessions alive at once disturb each other's times)."""
    alive, most, opened = [0], [0], {"a": 0, "b": 0}

    class Session:
        def __init__(self, name):
            opened[name] += 1
            alive[0] += 1
            most[0] = max(most[0], alive[0])

        def __del__(self):
            alive[0] -= 1

    def opener(name):
        def open_block():
            session = Session(name)
            return lambda: session
        return open_block

    times = in_blocks({"a": opener("a"), "b": opener("b")}, repeats=6, block=2)
    assert set(times) == {"a", "b"} and opened == {"a": 3, "b": 3} and most[0] == 1 and alive[0] == 0


def test_the_layer_families_hold_torch_layers_of_their_kind():
    assert nn.Conv2d in CONVS and nn.Linear in DENSE_LAYERS and nn.BatchNorm2d in BATCH_NORMS
    assert not set(CONVS) & set(BATCH_NORMS)


def test_the_union_find_joins_classes_transitively():
    classes = UnionFind()
    ids = classes.add(5)
    classes.union(ids[0], ids[1])
    classes.union(ids[1], ids[3])
    assert classes.find(ids[0]) == classes.find(ids[3]) != classes.find(ids[2])


class ShapeGuarded(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Conv2d(3, 4, 1), nn.Conv2d(3, 4, 3, padding=1)

    def forward(self, x, *args, scale: float = 1.0):
        branch = self.a if x.shape[1] == 3 else self.b  # a condition on the shape: answered from the example
        return branch(x) * scale


def test_the_example_tracer_answers_shape_conditions_and_leaves_defaults_out_of_the_graph():
    x = torch.randn(1, 3, 8, 8)
    graph = ExampleTracer(x, set()).trace(ShapeGuarded())
    calls = [n.target for n in graph.nodes if n.op == "call_module"]
    inputs = [n.target for n in graph.nodes if n.op == "placeholder"]
    assert calls == ["a"] and inputs == ["x"]


def test_loaded_models_say_what_they_lack(tmp_path):
    weights = LoadedModel(tmp_path / "w.pt", "state_dict", state={"w": torch.zeros(1)})
    with pytest.raises(LitError, match="no architecture to prune; pass --arch"):
        require_module(weights, "prune")
    broken = nn.Linear(2, 2)
    with torch.no_grad():
        broken.weight[0, 0] = float("nan")
    with pytest.raises(LitError, match="weight holds 1 NaN/Inf"):
        refuse_nonfinite(broken, tmp_path / "m.pt")


def test_torch_files_are_read_without_unpickling_code(tmp_path):
    torch.save({"conv.weight": torch.ones(2, 1, 1, 1)}, tmp_path / "w.pt")
    assert load_torch(tmp_path / "w.pt", trust_pickle=False).kind == "state_dict"
    torch.jit.save(torch.jit.script(nn.Conv2d(1, 2, 1)), tmp_path / "s.pt")
    assert is_torchscript(tmp_path / "s.pt") and not is_torchscript(tmp_path / "w.pt")
    torch.save(nn.Conv2d(1, 2, 1), tmp_path / "full.pt")
    with pytest.raises(LitError, match="full pickle"):
        load_torch(tmp_path / "full.pt", trust_pickle=False)


def test_onnx_external_data_locations_are_listed():
    import onnx
    from onnx import helper, numpy_helper

    tensor = numpy_helper.from_array(np.ones(4, np.float32), "w")
    tensor.data_location = onnx.TensorProto.EXTERNAL
    tensor.external_data.add(key="location", value="weights.bin")
    graph = helper.make_graph([], "g", [], [], [tensor])
    assert external_locations(helper.make_model(graph)) == ["weights.bin"]


def test_user_code_builds_the_model_a_state_dict_fills(tmp_path):
    model = nn.Sequential(nn.Conv2d(3, 4, 1))
    torch.save(model.state_dict(), tmp_path / "w.pt")
    loaded = load_torch(tmp_path / "w.pt", trust_pickle=False)
    attached = attach_architecture(loaded, "torch.nn:Conv2d", {"in_channels": 3, "out_channels": 4,
                                                               "kernel_size": 1}, None)
    assert attached.prunable and isinstance(attached.module, nn.Conv2d)
    with pytest.raises(LitError):
        attach_architecture(loaded, "no_such_module_here:build", None, None)


def test_lits_own_architectures_are_built_by_name():
    model = build("StackedHourglass", {})
    assert sum(p.numel() for p in model.parameters()) > 0
    with pytest.raises(LitError):
        build("NoSuchNet", {})


def test_class_costs_and_parts_see_every_prunable_class():
    from lit.graph.channel_graph import build_channel_graph, trace_for_channels

    model, x = planted_unet()
    gm = trace_for_channels(model, x)
    graph = build_channel_graph(gm)
    roots = graph.prunable_classes()
    costs = ClassCosts(gm, graph, roots)
    assert costs.share_left(set()) == pytest.approx(1.0) and costs.share_left(set(roots)) < 1.0
    assert len(costs.saving) == len(roots) and bool((costs.saving >= 0).all())
    parts = ClassParts(gm, graph, {root: k for k, root in enumerate(roots)}, False)
    assert len(parts.norms()) == len(roots)


def test_the_backtrace_removes_a_chain_that_only_a_removed_filter_read():
    """conv a -> conv b -> conv c: c reads b's filter 0 with zero weight, b's filter 0 alone reads a's channel 0.
    Round one removes b's filter 0; only then is a's channel 0 unread (the fixed point finds it)."""
    from lit.graph.channel_graph import build_channel_graph, trace_for_channels
    from lit.plan.backtrace import Usage, backtrace

    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 4, 1), nn.Conv2d(4, 4, 1), nn.Conv2d(4, 2, 1)).eval()
    with torch.no_grad():
        model[2].weight[:, 0] = 0
        model[1].weight[1:, 0] = 0
    gm = trace_for_channels(model, torch.randn(1, 3, 4, 4))
    graph = build_channel_graph(gm)
    removed, scores = backtrace(Usage(gm, graph), graph, 1e-6)
    first, second = (graph.layers[name].outputs for name in ("0", "1"))
    assert {graph.find(first[0]), graph.find(second[0])} <= removed
    assert not {graph.find(i) for i in first[1:]} & removed


def test_onnx_merge_folds_batchnormalization_into_the_conv_before_it(tmp_path):
    import onnx

    import lit
    from lit.onnx.merge_file import merge_onnx
    from lit.onnx.runtime import run_values

    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU()).eval()
    with torch.no_grad():
        model[1].running_mean.uniform_(-1, 1)
    lit.export_onnx(model, torch.randn(1, 3, 8, 8), tmp_path / "m.onnx")
    proto = onnx.load(str(tmp_path / "m.onnx"))
    result = merge_onnx(proto, (1, 3, 8, 8))
    assert len(result.folded) == 1 and "BatchNormalization" not in [n.op_type for n in result.model.graph.node]
    x = np.random.default_rng(0).standard_normal((2, 3, 8, 8)).astype(np.float32)
    names = [o.name for o in proto.graph.output]
    assert np.allclose(run_values(proto, [x], names)[0][0], run_values(result.model, [x], names)[0][0], atol=1e-5)


@pytest.mark.parametrize("batch_first", [True, False])
def test_heads_multihead_attention_computes_what_the_original_computes_with_masks_too(batch_first):
    """lit.models.attention: an nn.MultiheadAttention cut to 3 of its 4 heads by its layer kind (q, k, v rows and
    the output projection's columns of head 1) computes what the original computes with head 1's output columns
    zero: batched or not, with a 2-D attention mask (bool or additive) and a key padding mask."""
    from lit.graph.kind_base import LayerKind
    from lit.graph.kinds import DENSE, KINDS, MULTIHEAD
    from lit.graph.sequence_kinds import MultiheadHeads
    from lit.models.attention import HeadsMultiheadAttention

    assert isinstance(MULTIHEAD, MultiheadHeads) and isinstance(MULTIHEAD, LayerKind) and KINDS["multihead"] is MULTIHEAD

    torch.manual_seed(0)
    original = nn.MultiheadAttention(16, 4, batch_first=batch_first).eval()
    with torch.no_grad():
        original.out_proj.weight[:, 4:8] = 0
    pruned = copy.deepcopy(original)
    kept = [u for u in range(16) if not 4 <= u < 8]
    MULTIHEAD.slice(pruned, kept, list(range(16)))
    DENSE.slice(pruned.out_proj, list(range(16)), kept)
    assert type(pruned) is HeadsMultiheadAttention and pruned.num_heads == 3
    x = torch.randn(2, 6, 16) if batch_first else torch.randn(6, 2, 16)
    causal = torch.ones(6, 6, dtype=torch.bool).triu(1)
    padding = torch.tensor([[False] * 5 + [True], [False] * 6])
    calls = [dict(), dict(attn_mask=causal), dict(attn_mask=causal.float() * -1e4), dict(key_padding_mask=padding),
             dict(attn_mask=causal, key_padding_mask=padding)]
    with torch.no_grad():
        for kwargs in calls:
            assert torch.allclose(pruned(x, x, x, **kwargs)[0], original(x, x, x, **kwargs)[0], atol=1e-5), kwargs
        alone = x[0] if batch_first else x[:, 0]
        assert torch.allclose(pruned(alone, alone, alone)[0], original(alone, alone, alone)[0], atol=1e-5)
