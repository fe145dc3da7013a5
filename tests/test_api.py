"""Issue 12: LIT from Python and from the workflows people have — the README's Python blocks run,
state_dicts prune with --arch (no pickle), pruned state_dicts reload into a fresh model, --json."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import lit

import zoo
from helpers import TESTS, run_lit

ROOT = Path(__file__).resolve().parent.parent


def python_blocks(markdown: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", markdown, flags=re.S)


@pytest.mark.parametrize("page", ["README.md", "docs/python-api.md", "docs/sparsity.md"])
def test_the_python_blocks_of_the_docs_run(tmp_path, monkeypatch, page):
    blocks = python_blocks((ROOT / page).read_text())
    assert blocks, f"{page} has Python blocks"
    monkeypatch.chdir(tmp_path)
    for block in blocks:  # each on its own: a reader copies one block, not the page
        exec(compile(block, page, "exec"), {})


def test_public_api_is_one_import_away():
    assert set(lit.__all__) <= set(dir(lit))
    for name in lit.__all__:
        value = getattr(lit, name)
        if callable(value):  # every function and class of the public API says what it does
            assert (value.__doc__ or "").strip(), f"lit.{name} has no docstring"
    assert callable(lit.prune) and callable(lit.merge) and callable(lit.load) and callable(lit.explain)
    assert lit.EXAMPLE_MODEL.is_file() and lit.__version__.count(".") == 2


def planted_unet(seed: int = 0):
    torch.manual_seed(seed)
    model = zoo.TinyUNet().eval()
    with torch.no_grad():
        model.dec1[0].weight[:, [9, 10, 19]] = 0.0
        model.enc2[0].weight[:, 3] = 0.0
        model.mid[0].weight[:, 0] = 0.0
    return model


def test_pruned_state_dict_reloads_into_a_fresh_model_with_apply_plan(tmp_path):
    model = planted_unet()
    x = torch.randn(2, 3, 16, 16)
    result = lit.prune(model, x[:1], 0.05, round_to=1)
    assert result.plan.removes_anything
    torch.save(result.model.state_dict(), tmp_path / "slim.pt")
    plan = json.loads(json.dumps(result.plan.to_json()))  # as `lit prune --plan` writes it
    fresh = lit.apply_plan(zoo.TinyUNet(), plan)  # a new MyNet(), reshaped from the JSON plan
    fresh.load_state_dict(torch.load(tmp_path / "slim.pt", weights_only=True), strict=True)
    with torch.no_grad():
        torch.testing.assert_close(fresh.eval()(x), result.model(x))
    with pytest.raises(lit.LitError, match="does not (fit|have)"):
        lit.apply_plan(zoo.TinyMobileNetV2(), plan)


@pytest.mark.slow
def test_arch_state_dict_through_prune_merge_export_check(tmp_path):
    model = planted_unet()
    torch.save({"state_dict": {f"model.{k}": v for k, v in model.state_dict().items()}}, tmp_path / "unet.ckpt")
    arch = ["--arch", "zoo:TinyUNet", "--input-shape", "1,3,16,16"]
    result = run_lit("prune", tmp_path / "unet.ckpt", *arch, "--round-to", "1", "-o", tmp_path / "slim.pt",
                     "--json", "-")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)  # --json -: only the JSON on stdout
    assert doc["params_after"] < doc["params_before"] and (tmp_path / "slim.pt.plan.json").exists()
    pruned_arch = [*arch, "--arch-plan", tmp_path / "slim.pt.plan.json"]
    for command in (["merge", tmp_path / "slim.pt", *pruned_arch, "-o", tmp_path / "merged.pt"],
                    ["export", tmp_path / "slim.pt", *pruned_arch, "-o", tmp_path / "slim.onnx"],
                    ["check", tmp_path / "slim.pt", tmp_path / "slim.onnx", *pruned_arch, "--json",
                     tmp_path / "check.json"]):
        result = run_lit(*command)
        assert result.returncode == 0, (command, result.stderr)
    assert json.loads((tmp_path / "check.json").read_text())["passed"] is True
    state = torch.load(tmp_path / "merged.pt", weights_only=True)
    assert isinstance(state, dict) and all(isinstance(v, torch.Tensor) for v in state.values())


@pytest.mark.slow
def test_arch_errors_are_one_line(tmp_path):
    torch.save(zoo.TinyUNet().state_dict(), tmp_path / "unet.pt")
    for arch, message in (("zoo:TinyMobileNetV2", "missing keys"), ("nosuchmodule:Net", "no module named nosuchmodule (searched the current folder"),
                          ("zoo", "MODULE:CALLABLE")):
        result = run_lit("prune", tmp_path / "unet.pt", "--arch", arch, "--input-shape", "1,3,16,16")
        assert result.returncode == 2 and message in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_torchvision_state_dict_with_arch(tmp_path):
    """`lit prune resnet.pth --arch torchvision.models:resnet18`: no --trust-pickle, nothing unpickled."""
    import model_zoo

    if not model_zoo.available():
        pytest.skip("torchvision not installed")
    tv = model_zoo.import_vision("torchvision")
    torch.save(tv.models.resnet18(weights=None).state_dict(), tmp_path / "resnet.pth")
    # this machine's torchvision needs the test-only import shim in the lit process too
    (tmp_path / "sitecustomize.py").write_text("import model_zoo\nmodel_zoo.import_vision('torchvision')\n")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{TESTS}", "PYTHONWARNINGS": "ignore"}
    result = subprocess.run([sys.executable, "-m", "lit", "prune", str(tmp_path / "resnet.pth"), "--arch",
                             "torchvision.models:resnet18", "--input-shape", "1,3,64,64", "--dry-run"],
                            capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "self-check" in result.stdout


def test_arch_imports_from_the_current_folder_and_from_a_file_path(tmp_path):
    """issue 38: `--arch mynets:build` run where mynets.py is, and `--arch path/to/mynets.py:build`, as uvicorn does."""
    (tmp_path / "nets").mkdir()
    (tmp_path / "nets" / "mynets.py").write_text(
        "from torch import nn\ndef build():\n    return nn.Sequential(nn.Conv2d(3, 8, 3), nn.ReLU(), nn.Conv2d(8, 4, 1))\n")
    torch.manual_seed(0)
    torch.save(nn_build(tmp_path / "nets" / "mynets.py").state_dict(), tmp_path / "nets" / "w.pt")
    script = Path(sys.executable).parent / "lit"  # the console script: `python -m` would put the folder on the path itself
    if not script.exists():
        pytest.skip("lit's console script is not installed beside this interpreter")
    here = subprocess.run([str(script), "inspect", "w.pt", "--arch", "mynets:build", "--input-shape", "1,3,16,16"],
                          capture_output=True, text=True, cwd=tmp_path / "nets", timeout=300,
                          env={k: v for k, v in os.environ.items() if k != "COLUMNS"})
    assert here.returncode == 0 and "total (2 layers)" in here.stdout, here.stderr
    by_path = run_lit("inspect", "nets/w.pt", "--arch", "nets/mynets.py:build", "--input-shape", "1,3,16,16",
                      cwd=tmp_path)
    assert by_path.returncode == 0, by_path.stderr
    missing = run_lit("inspect", "nets/w.pt", "--arch", "nomodule:build", cwd=tmp_path)
    assert missing.returncode == 2 and "searched the current folder" in missing.stderr


def nn_build(path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("mynets_for_the_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.build()
