"""Every model format through `lit inspect`, the JSON schema, and the pickle trust policy."""
import json

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper
from safetensors.torch import save_file
from torch import nn

from lit.cli import main
from lit.formats.registry import load

from helpers import Marker, run_lit

LAYER_KEYS = {"name", "type", "channels", "filters", "kernel", "groups", "params", "channel_significance",
              "filter_significance", "unused_channels", "unused_filters",
              "macs", "macs_share", "params_share", "activation_kb", "activation_share", "ort_ms", "ort_share",
              "prune_kept_inputs", "prune_kept_outputs", "prune_kept_why"}


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, padding=1)
        self.dw = nn.Conv2d(8, 8, 3, padding=1, groups=8)
        self.up = nn.ConvTranspose2d(8, 4, 2, stride=2)
        self.fc = nn.Linear(4, 5)
        with torch.no_grad():
            self.conv.weight[:, 1] = 0.0  # input channel 1 dead
            self.conv.weight[6] = 0.0  # filter 6 dead

    def forward(self, x):
        x = self.up(torch.relu(self.dw(self.conv(x))))
        return self.fc(x.mean(dim=(2, 3)))


def inspect_json(path, *extra, capsys):
    assert main(["inspect", str(path), "--json", "-", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def assert_schema(doc):
    assert set(doc) == {"model", "threshold", "cost", "layers", "produced_by"}
    for layer in doc["layers"]:
        assert set(layer) == LAYER_KEYS
        assert len(layer["channel_significance"]) == layer["channels"]
        assert len(layer["filter_significance"]) == layer["filters"]
        assert all(0.0 <= v <= 1.0 for v in layer["channel_significance"] + layer["filter_significance"])


def test_full_pickle_with_trust(tmp_path, capsys):
    path = tmp_path / "net.pt"
    torch.save(Net(), path)
    doc = inspect_json(path, "--trust-pickle", capsys=capsys)
    assert_schema(doc)
    by_name = {layer["name"]: layer for layer in doc["layers"]}
    assert list(by_name) == ["conv", "dw", "up", "fc"]
    assert by_name["conv"]["unused_channels"] == [1] and by_name["conv"]["unused_filters"] == [6]
    assert by_name["dw"]["groups"] == 8 and by_name["dw"]["channels"] == 8
    assert (by_name["up"]["channels"], by_name["up"]["filters"], by_name["up"]["type"]) == (8, 4, "ConvTranspose2d")
    assert by_name["fc"]["kernel"] == [1, 1] and by_name["fc"]["params"] == 25


def test_state_dict_and_safetensors_agree(tmp_path, capsys):
    net = Net()
    torch.save(net.state_dict(), tmp_path / "sd.pt")
    save_file(net.state_dict(), tmp_path / "sd.safetensors")
    a = inspect_json(tmp_path / "sd.pt", capsys=capsys)
    b = inspect_json(tmp_path / "sd.safetensors", capsys=capsys)
    assert_schema(a)
    by_name = lambda doc: {layer["name"]: layer["channel_significance"] for layer in doc["layers"]}
    assert by_name(a) == by_name(b) and len(by_name(a)) == 4
    assert a["layers"][0]["unused_channels"] == [1]


def test_lit_checkpoint_loads_safely(small_ckpt, small_shg, capsys):
    loaded = load(small_ckpt)
    assert loaded.kind == "checkpoint" and loaded.input_shape == (1, 2, 64, 64)
    x = torch.randn(1, 2, 64, 64)
    torch.testing.assert_close(loaded.module(x), small_shg(x))
    doc = inspect_json(small_ckpt, capsys=capsys)
    names = {name for name, m in small_shg.named_modules() if isinstance(m, (nn.Conv2d, nn.Linear))}
    assert {layer["name"] for layer in doc["layers"]} == names


@pytest.mark.parametrize("how", ["script", "trace"])
def test_torchscript(tmp_path, how, capsys):
    net = Net().eval()
    scripted = torch.jit.script(net) if how == "script" else torch.jit.trace(net, torch.randn(1, 3, 8, 8))
    path = tmp_path / "net.pt"
    scripted.save(str(path))
    doc = inspect_json(path, capsys=capsys)
    assert [layer["name"] for layer in doc["layers"]] == ["conv", "dw", "up", "fc"]
    assert doc["layers"][0]["unused_channels"] == [1]


def test_onnx_initializers(tmp_path, capsys):
    path = tmp_path / "net.onnx"
    torch.onnx.export(Net().eval(), (torch.randn(1, 3, 8, 8),), str(path), dynamo=False, do_constant_folding=False)
    doc = inspect_json(path, capsys=capsys)
    assert_schema(doc)
    conv = next(layer for layer in doc["layers"] if layer["name"] == "conv")  # module paths, as in PyTorch
    assert conv["type"] == "Conv" and conv["unused_channels"] == [1] and conv["unused_filters"] == [6]
    dw = next(layer for layer in doc["layers"] if layer["name"] == "dw")
    assert dw["groups"] == 8
    assert any(layer["type"] == "ConvTranspose" and layer["filters"] == 4 for layer in doc["layers"])


def test_onnx_constant_node_weights(tmp_path, capsys):
    w = np.ones((4, 2, 3, 3), dtype=np.float32)
    w[:, 1] = 0.0
    const = helper.make_node("Constant", [], ["w"], name="conv_w", value=numpy_helper.from_array(w))
    conv = helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1])
    graph = helper.make_graph([const, conv], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 5, 5])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 5, 5])])
    path = tmp_path / "const.onnx"
    onnx.save(helper.make_model(graph), str(path))
    doc = inspect_json(path, capsys=capsys)
    assert [(layer["name"], layer["unused_channels"]) for layer in doc["layers"]] == [("w", [1])]  # its weight's name


def test_layer_filter_and_json_file(tmp_path, capsys):
    path = tmp_path / "net.pt"
    torch.save(Net().state_dict(), path)
    out = tmp_path / "report.json"
    assert main(["inspect", str(path), "--layer", "up", "--json", str(out), "--thresh", "0.5"]) == 0
    doc = json.loads(out.read_text())
    assert doc["threshold"] == 0.5 and [layer["name"] for layer in doc["layers"]] == ["up"]
    assert "up" in capsys.readouterr().out
    assert main(["inspect", str(path), "--json", str(out)]) == 2  # exists: needs --force
    assert main(["inspect", str(path), "--layer", "nope"]) == 2


@pytest.mark.slow
def test_pickle_refused_without_trust_and_nothing_runs(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"state_dict": Marker(str(marker))}, evil)
    result = run_lit("inspect", evil)
    assert result.returncode == 2
    assert "--trust-pickle" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not marker.exists()
    # the same file with --trust-pickle does run its code: the refusal above is what protected us
    result = run_lit("inspect", evil, "--trust-pickle")
    assert marker.exists() and result.returncode == 2


def test_training_script_layouts(tmp_path, capsys):
    net = Net()
    nested = tmp_path / "nested.pt"
    torch.save({"epoch": 3, "model_state_dict": net.state_dict(), "optimizer": {"lr": 0.1}}, nested)
    doc = inspect_json(nested, capsys=capsys)
    assert [layer["name"] for layer in doc["layers"]] == ["conv", "dw", "up", "fc"]
    wrapped = tmp_path / "wrapped.pt"
    torch.save({"model": net, "epoch": 3}, wrapped)
    assert load(wrapped, trust_pickle=True).kind == "pickle"
