"""Issue 36: one model, one answer, whichever ONNX form it comes in. Random networks (tests/random_nets.py)
are exported, then rewritten the ways users' files are: onnxslim (what Ultralytics' export(simplify=True)
runs), onnx-simplifier, ONNX Runtime's offline optimization at BASIC and EXTENDED, and float16
(onnxconverter-common, keep_io_types). Each form prunes exactly (ONNX Runtime proof) and removes what the
plain export removes, or is refused as bad input; never an internal error."""
from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
from torch import nn

from lit.errors import LitBug, LitError
from lit.onnx.prune_file import prune_onnx
from lit.onnx.runtime import run_values

import random_nets

onnxslim = pytest.importorskip("onnxslim")
onnxsim = pytest.importorskip("onnxsim")
float16 = pytest.importorskip("onnxconverter_common.float16")


def _slim(proto, path):
    return onnxslim.slim(proto)


def _simplify(proto, path):
    simplified, ok = onnxsim.simplify(proto)
    assert ok
    return simplified


def _ort(level):
    def optimize(proto, path):
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.graph_optimization_level = level
        options.optimized_model_filepath = str(path)
        onnxruntime.InferenceSession(proto.SerializeToString(), options, providers=["CPUExecutionProvider"])
        return onnx.load(str(path))
    return optimize


def _half(proto, path):
    return float16.convert_float_to_float16(proto, keep_io_types=True)


def _forms():
    import onnxruntime

    levels = onnxruntime.GraphOptimizationLevel
    return {"onnxslim": _slim, "onnxsim": _simplify, "ort-basic": _ort(levels.ORT_ENABLE_BASIC),
            "ort-extended": _ort(levels.ORT_ENABLE_EXTENDED), "float16": _half}


def _plain(seed: int, path, half: bool = False):
    """The random network's export; ``half``: the model itself in float16 (Ultralytics' export(half=True) form)."""
    model = random_nets.build(seed, 8)
    x = random_nets.example(seed)[:1]
    if half:
        model, x = model.half(), x.half()
    torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17, input_names=["input"],
                      dynamic_axes={"input": {0: "batch"}})
    return onnx.load(str(path))


def _removed(result) -> float:
    return 1 - result.weights_after / result.weights_before


def _outcome(proto):
    try:
        return prune_onnx(proto, None, threshold=1e-6)
    except LitBug as exc:  # an internal error: the test's failure
        pytest.fail(f"internal error: {exc}")
    except LitError:  # refused as bad input, with its reason: allowed
        return None


@pytest.mark.parametrize("seed", [1, 3, 5])  # seeds whose plain export loses 6-50% of its weights
def test_every_form_of_a_random_network_prunes_like_the_plain_export(tmp_path, seed):
    plain = _plain(seed, tmp_path / "plain.onnx")
    reference = _outcome(plain)
    assert reference is not None and _removed(reference) > 0.05
    sample = np.random.default_rng(seed).standard_normal((2, 3, random_nets.SIZE, random_nets.SIZE)).astype(np.float32)
    pruned_forms = 0
    forms = {**_forms(), "half-export": lambda proto, path: _plain(seed, path, half=True)}
    for name, rewrite in forms.items():
        form = rewrite(plain, tmp_path / f"{name}.onnx")
        result = _outcome(form)
        if result is None:  # refused with a reason (onnxconverter-common writes some files ORT cannot load)
            continue
        pruned_forms += 1
        tolerance = 2e-2 if name in ("float16", "half-export") else 1e-4
        feed = sample.astype(np.float16) if name == "half-export" else sample
        before, after = (run_values(p, [feed], [o.name for o in p.graph.output])[0][0].astype(np.float32)
                         for p in (form, result.proto))
        assert np.abs(before - after).max() <= tolerance * max(1.0, np.abs(before).max()), name
        assert abs(_removed(result) - _removed(reference)) <= 0.02, (name, _removed(result), _removed(reference))
    assert pruned_forms >= 5


class ChannelsLastBlock(torch.nn.Module):
    """ConvNeXt's block: depthwise conv, permute to channels-last, LayerNorm, Linear -> GELU -> Linear (MatMul +
    Add in ONNX), permute back, a layer scale, the residual."""

    def __init__(self, dim: int = 8, hidden: int = 32):
        super().__init__()
        self.stem = torch.nn.Conv2d(3, dim, 3, padding=1)
        self.dw = torch.nn.Conv2d(dim, dim, 7, padding=3, groups=dim)
        self.norm = torch.nn.LayerNorm(dim)
        self.fc1, self.fc2 = torch.nn.Linear(dim, hidden), torch.nn.Linear(hidden, dim)
        self.scale = torch.nn.Parameter(torch.rand(dim, 1, 1) + 0.5)
        self.head = torch.nn.Conv2d(dim, 2, 1)

    def forward(self, x):
        x = self.stem(x)
        h = self.norm(self.dw(x).permute(0, 2, 3, 1))
        h = self.fc2(torch.nn.functional.gelu(self.fc1(h))).permute(0, 3, 1, 2)
        return self.head(x + self.scale * h)


@pytest.mark.parametrize("form", ["torchscript", "dynamo", "onnxsim"])
def test_a_channels_last_mlp_prunes_from_onnx_as_from_torch(tmp_path, form):
    """ConvNeXt's MLP, as either exporter writes it and as onnx-simplifier rewrites it (Reshape to rows, Gemm,
    Reshape back, with literal channel counts: read as the MatMul it is)."""
    import lit

    torch.manual_seed(0)
    model = ChannelsLastBlock().eval()
    with torch.no_grad():
        model.fc2.weight[:, ::3] = 0  # a third of the hidden units are read by nobody
    x = torch.randn(1, 3, 8, 8)
    from_torch = lit.prune(model, x, 1e-6, 1)
    path = tmp_path / "block.onnx"
    if form == "dynamo":
        lit.export_onnx(model, x, path)
    else:
        torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17, input_names=["input"],
                          dynamic_axes={"input": {0: "n"}})
    proto = onnx.load(str(path))
    if form == "onnxsim":
        proto = _simplify(proto, path)
        assert "Gemm" in [n.op_type for n in proto.graph.node]
    from_onnx = prune_onnx(proto, None, threshold=1e-6)
    assert from_torch.model.fc1.out_features == 21
    hidden = [use for name, use in from_onnx.result.plan.layers.items() if len(use.outputs) == 32]
    assert [len(from_onnx.result.plan.keep_out[use.name]) for use in hidden] == [21]
    assert from_onnx.result.max_output_change < 1e-5


class ProducerDead(torch.nn.Module):
    """BatchNorm weight and bias zero on some channels (network slimming's result), then ops that keep a zero
    channel zero: SiLU written as x * sigmoid(x), a squeeze-excitation gate, a global mean, a Linear."""

    def __init__(self):
        super().__init__()
        self.conv, self.bn = torch.nn.Conv2d(3, 16, 3, padding=1), torch.nn.BatchNorm2d(16)
        self.se = torch.nn.Conv2d(16, 16, 1)
        self.head = torch.nn.Linear(16, 4)

    def forward(self, x):
        h = self.bn(self.conv(x))
        h = h * torch.sigmoid(h)
        h = h * torch.sigmoid(self.se(h.mean((2, 3), keepdim=True)))
        return self.head(h.mean((2, 3)))


@pytest.mark.parametrize("door", ["torch", "onnx"])
def test_channels_dead_at_their_producer_are_removed_whichever_door(tmp_path, door):
    import lit

    torch.manual_seed(0)
    model = ProducerDead().eval()
    with torch.no_grad():
        model.bn.weight[:6], model.bn.bias[:6] = 0.0, 0.0  # the readers' weights on them stay
        model.bn.running_mean.uniform_(-1, 1)
    x = torch.randn(1, 3, 8, 8)
    if door == "torch":
        result = lit.prune(model, x, 1e-6, 1)
        assert result.model.conv.out_channels == 10 and result.model.head.in_features == 10
    else:
        torch.onnx.export(model, (x,), str(tmp_path / "m.onnx"), dynamo=False, opset_version=17, input_names=["input"])
        result = prune_onnx(onnx.load(str(tmp_path / "m.onnx")), None, threshold=1e-6).result
        assert max(len(k) for k in result.plan.keep_out.values()) == 10
    assert result.max_output_change < 1e-5


class ConstantChannels(nn.Module):
    """BatchNorm weight 0 with a non-zero bias (what network slimming leaves) on three producers: read by a 1x1
    conv without a bias (folded: it gains one), by a zero-padded 3x3 conv (not foldable: kept), and through a
    global mean by a Linear without a bias (folded; a MatMul in the ONNX file, which gains an Add)."""

    def __init__(self):
        super().__init__()
        blocks = [nn.Sequential(nn.Conv2d(3, 8, 3, padding=1, bias=False), nn.BatchNorm2d(8), nn.ReLU())
                  for _ in range(3)]
        self.a, self.b, self.c = blocks
        self.a_reader = nn.Conv2d(8, 8, 1, bias=False)
        self.b_reader = nn.Conv2d(8, 8, 3, padding=1)
        self.fc = nn.Linear(16, 4, bias=False)

    def forward(self, x):
        y = self.a_reader(self.a(x)) + self.b_reader(self.b(x))
        return self.fc(torch.cat([torch.relu(y).mean((2, 3)), self.c(x).mean((2, 3))], 1))


def constant_channels_model() -> ConstantChannels:
    torch.manual_seed(0)
    model = ConstantChannels().eval()
    with torch.no_grad():
        for block, channels, value in ((model.a, [0, 1, 2], 0.7), (model.b, [0, 1], 0.4), (model.c, [5, 6], 0.25)):
            block[1].running_mean.uniform_(-1, 1)
            block[1].running_var.uniform_(0.5, 2)
            block[1].weight[channels], block[1].bias[channels] = 0.0, value
    return model


@pytest.mark.parametrize("door", ["torch", "onnx", "onnxslim"])
def test_constant_channels_fold_into_their_readers_biases_whichever_door(tmp_path, door):
    """issue 36: a constant non-zero channel is removed where every reader folds it exactly into its bias; a
    reader that pads with zeros cannot (the constant is not constant at its borders), and keeps it."""
    import lit

    model, x = constant_channels_model(), torch.randn(1, 3, 8, 8)
    if door == "torch":
        result = lit.prune(model, x, threshold=1e-6, round_to=1)
        assert (result.model.a[0].out_channels, result.model.b[0].out_channels, result.model.c[0].out_channels) == (5, 8, 6)
        assert result.model.a_reader.bias is not None and result.model.fc.in_features == 14
        assert set(result.plan.folds) == {"a_reader", "fc"}
    else:
        path = tmp_path / "m.onnx"
        torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17, input_names=["input"])
        proto = onnx.load(str(path))
        proto = onnxslim.slim(proto) if door == "onnxslim" else proto
        assert "MatMul" in [n.op_type for n in proto.graph.node]  # the Linear without a bias
        done = prune_onnx(proto, None, threshold=1e-6)
        result = done.result
        widths = sorted(len(k) for name, k in result.plan.keep_out.items() if len(result.plan.layers[name].outputs) == 8)
        assert widths == [5, 6, 8, 8, 8]  # a, c, then b and the two readers
        assert len(result.plan.folds) == 2
        feeds = np.random.default_rng(1).standard_normal((1, 3, 8, 8)).astype(np.float32)
        expected = model(torch.from_numpy(feeds)).detach().numpy()
        got = run_values(done.proto, [feeds], [done.proto.graph.output[0].name])[0][0]
        assert np.abs(got - expected).max() < 1e-4 * np.abs(expected).max()
    assert result.max_output_change < 1e-5  # the fold's float rounding, nothing more


def test_a_constant_channel_through_a_depthwise_conv_goes_with_its_output():
    """A depthwise conv's input channel goes with its output channel: nothing is left to fold it into (a
    depthwise reader of a constant channel was an internal error)."""
    import lit

    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.BatchNorm2d(8), nn.ReLU(),
                          nn.Conv2d(8, 8, 3, groups=8), nn.Conv2d(8, 4, 1)).eval()
    with torch.no_grad():
        model[1].weight[:3], model[1].bias[:3] = 0.0, 0.5
        model[4].weight[:, :3] = 0  # the depthwise outputs of the constant channels are read by nobody
    result = lit.prune(model, torch.randn(1, 3, 8, 8), threshold=1e-6, round_to=1)
    assert result.model[3].in_channels == result.model[3].out_channels == 5 and not result.plan.folds
    assert result.max_output_change < 1e-6


def test_a_bfloat16_file_prunes_in_bfloat16_proved_on_its_float32_twin(tmp_path):
    """issue 36: ONNX Runtime has no bfloat16 CPU kernels, so a bfloat16 file is proved on its float32 twin
    (widening is exact); the pruned file stays bfloat16, and the proof says where it ran and to what tolerance."""
    model, x = constant_channels_model().to(torch.bfloat16), torch.randn(1, 3, 8, 8)
    path = tmp_path / "bf16.onnx"
    torch.onnx.export(model, (x.to(torch.bfloat16),), str(path), dynamo=False, opset_version=17, input_names=["input"])
    done = prune_onnx(onnx.load(str(path)), None, threshold=1e-6)
    assert {t.data_type for t in done.proto.graph.initializer} == {onnx.TensorProto.BFLOAT16}
    assert "float32 twin" in done.result.proved_in and "1e-02" in done.result.proved_in
    assert 0 < done.weights_after < done.weights_before
    assert done.result.self_check_error <= 1e-2 and len(done.result.plan.folds) == 2
    from lit.cost.ort_profile import measure_file_time

    with pytest.raises(LitError, match="cannot be timed here"):  # the file as given: ORT cannot run it, one line
        measure_file_time(onnx.load(str(path)))


def test_a_plan_with_folds_reshapes_a_fresh_model_so_the_pruned_weights_load():
    """`lit prune --plan` then `lit.apply_plan(MyNet(), plan)`: the fold gave a bias-less reader a bias, and the
    fresh model gets one too, so the pruned state_dict loads with strict=True."""
    import json

    import lit
    from lit.plan.prune_plan import PrunePlan

    model, x = constant_channels_model(), torch.randn(2, 3, 8, 8)
    result = lit.prune(model, x[:1], threshold=1e-6, round_to=1)
    plan = PrunePlan.from_json(json.loads(json.dumps(result.plan.to_json())))
    assert plan.folds == result.plan.folds
    fresh = lit.apply_plan(ConstantChannels(), plan).eval()
    fresh.load_state_dict(result.model.state_dict(), strict=True)
    torch.testing.assert_close(fresh(x), model(x), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("door", ["checkpoint", "onnx"])
def test_inspect_shows_what_prune_keeps_whichever_door(tmp_path, capsys, door):
    """issue 36: `lit inspect`'s 'prune keeps' per layer is the plan `lit prune` writes, from the checkpoint and
    from its ONNX export alike."""
    import json

    import lit
    from lit.cli import main

    torch.manual_seed(0)
    model = ChannelsLastBlock().eval()
    with torch.no_grad():
        model.fc2.weight[:, ::3] = 0
        model.head.weight[:, 5:] = 0
    x = torch.randn(1, 3, 8, 8)
    path = tmp_path / "m.onnx"
    if door == "onnx":
        torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17, input_names=["input"])
    else:
        path = tmp_path / "m.pt"
        torch.save(model, path)
    shape = ["--input-shape", "1,3,8,8"] + (["--trust-pickle"] if door == "checkpoint" else [])
    assert main(["inspect", str(path), "--json", "-", "--round-to", "1", "--thresh", "1e-6", *shape]) == 0
    inspected = json.loads(capsys.readouterr().out)
    assert main(["prune", str(path), "--dry-run", "--json", "-", "--round-to", "1", "--thresh", "1e-6", *shape]) == 0
    pruned = json.loads(capsys.readouterr().out)
    kept_by_prune = sorted(len(entry["keep_out"]) for entry in pruned["layers"].values()
                           if entry["role"] in ("dense", "grouped", "depthwise"))
    kept_by_inspect = sorted(layer["prune_kept_outputs"] for layer in inspected["layers"])
    assert None not in kept_by_inspect and kept_by_inspect == kept_by_prune
    assert 21 in kept_by_inspect and lit.prune(model, x, 1e-6, 1).model.fc1.out_features == 21
    from lit.cost.removable import removable_in_module

    per_layer, _ = removable_in_module(model, x, 1e-6, 1)
    assert per_layer["fc1"].kept_outputs == 21 and per_layer["head"].why_kept == "model output"


def test_one_call_whichever_door(tmp_path):
    """issue 36: lit.prune takes a module, a ModelProto or a path of any format and gives a PruneResult each."""
    import lit
    from lit.apply.pruning import PruneResult

    torch.manual_seed(0)
    model = ChannelsLastBlock().eval()
    with torch.no_grad():
        model.fc2.weight[:, ::3] = 0
    x = torch.randn(1, 3, 8, 8)
    torch.onnx.export(model, (x,), str(tmp_path / "m.onnx"), dynamo=False, opset_version=17, input_names=["input"])
    torch.save(model, tmp_path / "m.pt")
    doors = {"module": lit.prune(model, x, 1e-6, 1), "proto": lit.prune(onnx.load(str(tmp_path / "m.onnx")), x, 1e-6, 1),
             "onnx path": lit.prune(tmp_path / "m.onnx", threshold=1e-6), "pickle path":
             lit.prune(tmp_path / "m.pt", x, 1e-6, 1, trust_pickle=True)}
    assert all(isinstance(r, PruneResult) for r in doors.values())
    hidden = {door: sorted(len(k) for k in r.plan.keep_out.values()) for door, r in doors.items()}
    assert 21 in hidden["module"] and hidden["module"] == hidden["pickle path"]
    assert 21 in hidden["proto"] and hidden["proto"] == hidden["onnx path"]
    assert isinstance(doors["proto"].model, onnx.ModelProto) and isinstance(doors["module"].model, torch.nn.Module)


def test_inspect_and_merge_whichever_door(tmp_path):
    """issue 36: lit.inspect and lit.merge take the same doors as lit.prune and give one result type each;
    inspect's per-layer 'prune keeps' is what lit.prune keeps, and a module without an example says why it
    has no plan instead of guessing one."""
    import lit

    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 8, 3), nn.BatchNorm2d(8), nn.ReLU(), nn.Conv2d(8, 6, 3), nn.ReLU(),
                          nn.Conv2d(6, 4, 1)).eval()
    with torch.no_grad():
        model[1].running_mean.uniform_(-1, 1)
        model[3].weight[:, :3] = 0  # conv 0's first three filters: nothing reads them
        model[5].weight[:, 4:] = 0
    x = torch.randn(1, 3, 12, 12)
    lit.export_onnx(model, x, tmp_path / "m.onnx")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    doors = {"module": lit.inspect(model, x, 1e-6), "proto": lit.inspect(onnx.load(str(tmp_path / "m.onnx")), None, 1e-6),
             "onnx path": lit.inspect(tmp_path / "m.onnx", threshold=1e-6)}
    assert all(isinstance(seen, lit.Inspection) and seen.not_planned is None for seen in doors.values())
    kept = {door: sorted(r.kept_outputs for name, r in seen.removable.items()
                         if name in {rep.layer.name for rep in seen.reports}) for door, seen in doors.items()}
    assert kept["module"] == kept["proto"] == kept["onnx path"] == [4, 4, 5]
    assert doors["module"].kept_outputs() == sum(len(lit.prune(model, x, 1e-6).plan.keep_out[name])
                                                 for name in ("0", "3", "5"))
    assert doors["module"].to_json()["layers"][0]["prune_kept_outputs"] == 5
    assert "prune keeps" in doors["onnx path"].table()
    unplanned = lit.inspect(model)
    assert unplanned.removable == {} and "example" in unplanned.not_planned and len(unplanned.reports) == 3

    merged = {"module": lit.merge(model, x), "proto": lit.merge(onnx.load(str(tmp_path / "m.onnx"))),
              "onnx path": lit.merge(tmp_path / "m.onnx")}
    assert all(isinstance(m, lit.MergeResult) and len(m.folded) == 1 and m.max_output_change < 1e-5
               for m in merged.values())
    assert isinstance(merged["module"].model, nn.Module) and isinstance(merged["proto"].model, onnx.ModelProto)
    assert "BatchNormalization" not in [n.op_type for n in merged["onnx path"].model.graph.node]
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    with pytest.raises(lit.LitError, match="nn.Module, an onnx.ModelProto"):
        lit.merge([model])


class TwoLinearsInOneModule(nn.Module):
    """torchvision Swin's attention: two weights applied with F.linear inside one module, a bias Add beside them."""

    def __init__(self):
        super().__init__()
        self.stem = nn.Conv2d(3, 8, 1)
        self.w1, self.w2 = nn.Parameter(torch.randn(16, 8)), nn.Parameter(torch.randn(8, 16))
        self.shift = nn.Parameter(torch.randn(16))

    def forward(self, x):
        h = self.stem(x).permute(0, 2, 3, 1)
        h = torch.relu(nn.functional.linear(h, self.w1) + self.shift)
        return nn.functional.linear(h, self.w2)


def test_layers_sharing_one_module_path_get_distinct_names_and_their_own_figures(tmp_path):
    """issue 36: the file's layer names are unique (``path``, ``path#2``), so inspect's row of each layer shows that
    layer's own 'prune keeps', which is what the pruned file has."""
    import lit
    from lit.formats.weighted_layers import layers_of_onnx

    torch.manual_seed(0)
    model = nn.Sequential(TwoLinearsInOneModule()).eval()  # the scope "0" then names both linears
    with torch.no_grad():
        model[0].w2[:, :6] = 0  # six hidden units nobody reads
    x = torch.randn(1, 3, 4, 4)
    torch.onnx.export(model, (x,), str(tmp_path / "m.onnx"), dynamo=False, opset_version=17, input_names=["input"])
    seen = lit.inspect(tmp_path / "m.onnx", threshold=1e-6)
    names = [r.layer.name for r in seen.reports]
    assert len(set(names)) == len(names) == 3 and any(name.endswith("#2") for name in names)
    pruned = {layer.name: layer.filters for layer in layers_of_onnx(lit.prune(tmp_path / "m.onnx", threshold=1e-6).model)}
    assert {name: seen.removable[name].kept_outputs for name in names} == pruned
    assert sorted(pruned.values()) == [8, 8, 10]


def test_inspect_counts_an_onnx_file_as_its_torch_model(tmp_path, capsys):
    """issue 36: `lit inspect FILE.onnx` has the cost columns a torch model has (MACs, activations per layer,
    under the file's layer names), counted on the graph the ONNX prune plans on: the same numbers."""
    import json

    from lit.cli import main
    from lit.cost.counting import model_costs

    torch.manual_seed(0)
    model = ChannelsLastBlock().eval()
    x = torch.randn(1, 3, 8, 8)
    path = tmp_path / "m.onnx"
    torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=17, input_names=["input"])
    assert main(["inspect", str(path), "--json", "-"]) == 0
    layers = {layer["name"]: layer for layer in json.loads(capsys.readouterr().out)["layers"]}
    expected = {c.name: c for c in model_costs(model, x)[0]}
    assert {name: layer["macs"] for name, layer in layers.items()} == {name: expected[name].macs for name in layers}
    assert all(layer["activation_kb"] is not None for layer in layers.values())
    assert main(["inspect", str(path)]) == 0
    assert "MACs" in capsys.readouterr().out
