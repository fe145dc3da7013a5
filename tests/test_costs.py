"""Issue 22: the cost of each layer (lit.cost.counting, lit.cost.ort_profile), in the viewer's Overview, `lit inspect` and the report."""
import json
import sys
from pathlib import Path

import pytest
import torch
from streamlit.testing.v1 import AppTest
from torch import nn

from lit.cli import main
from lit.cost.ceiling import CEILING_ROUNDINGS, narrowest, narrowing_ceiling
from lit.cost.counting import layer_costs, planned_costs
from lit.cost.inspection import cost_rows
from lit.cost.ort_profile import measure_time
from lit.graph.channel_graph import trace_for_channels
from lit.plan.macs import plan_macs
from lit.plan.planner import Planner

APP = str(Path(__file__).resolve().parent.parent / "lit_app" / "app.py")
SHAPE = (1, 3, 10, 10)


class CostNet(nn.Module):
    """Small enough to count by hand: conv 3->8 (3x3, same), conv 8->4 (1x1, stride 2), linear 100->6."""

    def __init__(self):
        super().__init__()
        self.a = nn.Conv2d(3, 8, 3, padding=1)
        self.b = nn.Conv2d(8, 4, 1, stride=2)
        self.fc = nn.Linear(4 * 5 * 5, 6)

    def forward(self, x):
        return self.fc(torch.flatten(torch.relu(self.b(torch.relu(self.a(x)))), 1))


# by hand: MACs = outputs x inputs per output; bytes = float32 outputs at the example input (N=1)
HAND = {"a": (8 * 10 * 10 * (3 * 3 * 3), 8 * 3 * 9 + 8, 8 * 10 * 10 * 4),
        "b": (4 * 5 * 5 * 8, 4 * 8 + 4, 4 * 5 * 5 * 4),
        "fc": (6 * 100, 6 * 100 + 6, 6 * 4)}


def test_layer_costs_match_a_count_by_hand():
    costs = layer_costs(CostNet().eval(), torch.randn(SHAPE))
    assert [(c.name, c.macs, c.params, c.activation_bytes) for c in costs] == [(n, *v) for n, v in HAND.items()]
    rows = cost_rows(costs, model_params=sum(v[1] for v in HAND.values()))
    total_macs = sum(v[0] for v in HAND.values())
    assert [r["MACs %"] for r in rows] == [round(100 * v[0] / total_macs, 2) for v in HAND.values()]


def test_planned_costs_agree_with_the_plan_macs():
    torch.manual_seed(0)
    model = CostNet().eval()
    with torch.no_grad():
        model.b.weight[:, :3] = 0.0  # three of a's filters are read by nobody
    x = torch.randn(SHAPE)
    gm = trace_for_channels(model, x)
    the_plan = Planner(gm).plan(1e-6, 1)
    after = planned_costs(layer_costs(model, x, gm), the_plan)
    assert sum(c.macs for c in after) == plan_macs(gm, the_plan)
    assert [c.macs for c in after] == [5 * 10 * 10 * 27, 4 * 5 * 5 * 5, 600]


def test_time_is_attributed_to_every_layer():
    profile = measure_time(CostNet().eval(), torch.randn(SHAPE), threads=1, runs=5)
    assert set(profile.per_layer) == set(HAND) and not profile.unmapped
    assert all(ms > 0 for ms in profile.per_layer.values()) and profile.kernels_ms >= sum(profile.per_layer.values())
    assert profile.threads == 1 and "ONNX Runtime" in profile.machine and profile.deployed_ms > 0
    assert profile.deployed_nospin_ms > 0 and "1 thread(s), batch 1, median of" in profile.timing


def test_the_narrowest_network_keeps_every_operator_at_the_rounded_width():
    model, x = CostNet().eval(), torch.randn(SHAPE)
    thin = narrowest(model, x, round_to=1)
    assert (thin.a.out_channels, thin.b.in_channels) == (1, 1) and thin(x).shape == model(x).shape
    assert thin.fc.out_features == 6  # the output is frozen
    assert model.a.out_channels == 8  # the caller's model is as it was
    assert narrowest(model, x, round_to=8).a.out_channels == 8  # rounded up: nothing of a to take


def test_the_narrowing_ceiling_times_the_model_against_its_narrowest_networks():
    ceiling = narrowing_ceiling(CostNet().eval(), torch.randn(SHAPE), threads=1, repeats=5)
    assert ceiling.model_ms > 0 and ceiling.narrowest_ms > 0 and ceiling.round_to in CEILING_ROUNDINGS
    assert 0 < ceiling.macs_share <= 1 and ceiling.speedup == ceiling.model_ms / ceiling.narrowest_ms


@pytest.fixture()
def costnet_pickle(tmp_path) -> Path:
    path = tmp_path / "costnet.pt"
    torch.save(CostNet().eval(), path)
    return path


def test_inspect_json_carries_the_costs(costnet_pickle, capsys):
    args = ["inspect", str(costnet_pickle), "--trust-pickle", "--input-shape", "1,3,10,10", "--json", "-", "--time"]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    by_name = {layer["name"]: layer for layer in doc["layers"]}
    for name, (macs, _params, size) in HAND.items():
        assert by_name[name]["macs"] == macs and by_name[name]["activation_kb"] == round(size / 1024, 1)
        assert by_name[name]["ort_ms"] > 0 and 0 < by_name[name]["ort_share"] < 100
    assert doc["cost"]["macs"] == sum(v[0] for v in HAND.values()) and doc["cost"]["ort"]["threads"] >= 1
    assert doc["cost"]["ort"]["level"] == "extended" and doc["cost"]["ort"]["deployed_run_ms"] > 0
    ceiling = doc["cost"]["narrowing_ceiling"]
    assert ceiling["narrowest_ms"] > 0 and ceiling["round_to"] in CEILING_ROUNDINGS and 0 < ceiling["macs_share"] <= 1
    assert main(["inspect", str(costnet_pickle), "--trust-pickle"]) == 0  # no input shape: no cost, no error
    assert "MACs" not in capsys.readouterr().out


def test_inspect_time_without_an_architecture_is_exit_2(tmp_path, capsys):
    path = tmp_path / "weights.pt"
    torch.save(CostNet().state_dict(), path)
    assert main(["inspect", str(path), "--time"]) == 2
    assert "--time needs the architecture" in capsys.readouterr().err


def _overview(monkeypatch, path: Path) -> AppTest:
    monkeypatch.setattr(sys, "argv", [APP, str(path), "--trust-pickle", "--input-shape", "1,3,10,10"])
    app = AppTest.from_file(APP, default_timeout=120)
    app.run()
    app.session_state["view"] = "Overview"
    app.run()
    assert not app.exception, app.exception
    return app


def test_overview_shows_each_layers_cost_and_time_on_demand(monkeypatch, costnet_pickle):
    app = _overview(monkeypatch, costnet_pickle)
    table = app.dataframe[0].value
    assert list(table["layer"]) == list(HAND)
    assert list(table["MACs"]) == [v[0] for v in HAND.values()]
    assert list(table["activation KB"]) == [round(v[2] / 1024, 1) for v in HAND.values()]
    assert list(table["params %"]) == [round(100 * v[1] / sum(p[1] for p in HAND.values()), 2) for v in HAND.values()]
    assert "ORT ms" not in table.columns  # time is measured only when asked for
    app.button(key="measure_time_button_Measure ONNX Runtime time per layer").click().run()
    table = app.dataframe[0].value
    assert (table["ORT ms"] > 0).all() and table["ORT %"].sum() < 100
    assert any("ONNX Runtime time of this model" in c.value and "thread" in c.value for c in app.caption)
    app.session_state["view"] = "Report"
    app.run()
    page = app.get("html")[0].proto.body
    assert all(f"<th>{column}</th>" in page for column in ("MACs", "MACs %", "activation KB", "ORT ms", "ORT %"))
    assert f"<td>{HAND['a'][0]}</td>" in page  # layer a's MACs, in the self-contained report


def test_prune_preview_shows_cost_before_and_after(monkeypatch, costnet_pickle):
    model = CostNet().eval()
    with torch.no_grad():
        model.b.weight[:, :3] = 0.0
    torch.save(model, costnet_pickle)
    app = _overview(monkeypatch, costnet_pickle)
    app.number_input(key="round_to").set_value(1).run()
    app.session_state["view"] = "Prune preview"
    app.run()
    table = next(frame.value for frame in app.dataframe if "MACs before" in frame.value.columns)
    assert list(table["MACs after"]) == [5 * 10 * 10 * 27, 4 * 5 * 5 * 5, 600]
    assert list(table["MACs saved %"]) == [37.5, 37.5, 0.0]


def test_timing_sessions_run_in_the_regime_they_name(tmp_path):
    """hot keeps ORT's default thread spinning (back-to-back inference), nospin turns it off (requests with gaps);
    neither stops the spinning after a run (that third regime read the bundled pipeline 3.0x where hot said 4.5x)."""
    from lit.onnx.io import export_deployed
    from lit.onnx.runtime import HOT, NOSPIN, ort_session

    x = torch.randn(1, 3, 8, 8)
    path = tmp_path / "m.onnx"
    export_deployed(nn.Sequential(nn.Conv2d(3, 4, 3), nn.ReLU()).eval(), x, path)
    hot = ort_session(path, optimize=True, threads=2, regime=HOT).get_session_options()
    assert hot.intra_op_num_threads == 2
    for options in (hot, ort_session(path, optimize=True, threads=2, regime=NOSPIN).get_session_options()):
        with pytest.raises(RuntimeError, match="force_spinning_stop"):
            options.get_session_config_entry("session.force_spinning_stop")
    with pytest.raises(RuntimeError, match="allow_spinning"):  # not set: ORT's default, spinning on
        hot.get_session_config_entry("session.intra_op.allow_spinning")
    nospin = ort_session(path, optimize=True, threads=2, regime=NOSPIN).get_session_options()
    assert nospin.get_session_config_entry("session.intra_op.allow_spinning") == "0"
