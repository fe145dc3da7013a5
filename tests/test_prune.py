"""The pruner on LIT's SHG and on models written independently: exactness when the removed
channels are exactly unused, residual groups, concat, depthwise, round-to, the CLI."""
import json

import pytest
import torch
from torch import nn

from lit.apply.pruning import prune
from lit.cli import main
from lit.formats.checkpoint import save_model_checkpoint
from lit.formats.registry import load
from lit.models.hourglass import Residual, StackedHourglass

import zoo
from helpers import SMALL_SHAPE, SMALL_SHG, run_lit


def zero_columns(conv: nn.Module, channels) -> None:
    """Make input channels exactly unused by this layer (all-zero consumer slices)."""
    with torch.no_grad():
        if isinstance(conv, nn.ConvTranspose2d):
            conv.weight[list(channels)] = 0.0
        else:
            conv.weight[:, list(channels)] = 0.0


def randomize_bn(model):
    torch.manual_seed(5)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.2)
            m.running_var.uniform_(0.5, 1.5)
            m.bias.data.normal_(0, 0.2)
    return model.eval()


def stream_consumers(model: StackedHourglass):
    """Every layer that reads the hourglass' residual stream (identity residuals and the head conv)."""
    readers = [m.conv1 for name, m in model.named_modules()
               if isinstance(m, Residual) and m.skip is None and not name.startswith("stem")]
    return readers + [lin.conv for lin in model.lins]


def assert_same_output(original, pruned, x):
    with torch.no_grad():
        a, b = original(x), pruned(x)
    torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5 * a.abs().max().item())


@pytest.fixture()
def planted_shg():
    torch.manual_seed(0)
    model = randomize_bn(StackedHourglass(**SMALL_SHG))
    for m in model.modules():
        if isinstance(m, Residual):
            zero_columns(m.conv2, range(0, m.conv2.in_channels, 2))  # half of mid1 dead
            zero_columns(m.conv3, range(1, m.conv3.in_channels, 2))  # half of mid2 dead
    for conv in stream_consumers(model):
        zero_columns(conv, [0, 1, 2, 3, 4])  # stream channels 0-4 dead in every reader
    for conv in stream_consumers(model)[:-1]:
        zero_columns(conv, [5])  # channel 5 dead in all readers but the last: must be kept
    return model


def test_planted_shg_exact_and_partial_dead_kept(planted_shg):
    x = torch.randn(2, *SMALL_SHAPE[1:])
    result = prune(planted_shg, x[:1], 0.05, round_to=1)
    assert_same_output(planted_shg, result.model, x)
    stream = next(g for g in result.plan.groups if "stem_res3.conv3" in g.members)
    assert stream.width_before == SMALL_SHG["features"]
    assert stream.width_after == SMALL_SHG["features"] - 5
    assert 5 in stream.kept["stem_res3.conv3"] and 4 not in stream.kept["stem_res3.conv3"]
    res = result.model.stem_res2
    assert res.conv1.out_channels == planted_shg.stem_res2.conv1.out_channels // 2
    assert result.params_after < 0.7 * result.params_before and result.macs_after < result.macs_before


def test_backtrace_cascades_through_removed_filters():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 6, 3), nn.ReLU(), nn.Conv2d(6, 4, 3), nn.ReLU(), nn.Conv2d(4, 2, 3)).eval()
    zero_columns(model[4], [2, 3])  # filters 2, 3 of the middle conv feed nobody
    with torch.no_grad():
        model[2].weight[:2, 5] = 0.0  # channel 5 only read by filters 2, 3
        model[2].weight[2:, 5] = 10.0  # ... strongly, so it looks used until they go
    x = torch.randn(2, 3, 12, 12)
    result = prune(model, x[:1], 0.05)
    assert result.model[2].out_channels == 2 and result.model[0].out_channels == 5
    assert_same_output(model, result.model, x)


def test_round_to_keeps_multiples_and_stays_exact(planted_shg):
    x = torch.randn(2, *SMALL_SHAPE[1:])
    result = prune(planted_shg, x[:1], 0.05, round_to=8)
    for g in result.plan.groups:
        assert g.width_after % 8 == 0 or g.width_after == g.width_before, g
    assert_same_output(planted_shg, result.model, x)
    stream = next(g for g in result.plan.groups if "stem_res3.conv3" in g.members)
    assert stream.width_after == 32  # 27 used, rounded up to 32 = all


@pytest.mark.slow
def test_independent_shg_full_pickle_through_cli(tmp_path):
    torch.manual_seed(0)
    model = randomize_bn(zoo.IndependentSHG())
    for m in model.modules():
        if isinstance(m, zoo.Bottleneck):
            zero_columns(m.conv_c, range(0, m.conv_c.in_channels, 2))
    src = tmp_path / "indep.pt"
    torch.save(model, src)
    plan_path = tmp_path / "plan.json"
    result = run_lit("prune", src, "--trust-pickle", "--input-shape", "1,2,64,64", "--round-to", "1",
                     "--plan", plan_path)
    assert result.returncode == 0, result.stderr
    assert "parameters" in result.stdout and "% removed" in result.stdout
    pruned = torch.load(tmp_path / "indep.pruned.pt", weights_only=False)
    assert type(pruned).__name__ == "IndependentSHG"
    x = torch.randn(2, 2, 64, 64)
    assert_same_output(model, pruned, x)
    doc = json.loads(plan_path.read_text())
    assert doc["params_after"] < doc["params_before"]
    assert all(len(next(iter(g["kept"].values()))) == g["width_after"] for g in doc["groups"])
    heatmaps = next(g for g in doc["groups"] if "outs.1" in g["members"])
    assert heatmaps["frozen"] and heatmaps["width_after"] == heatmaps["width_before"] == 8  # torch.stack: kept


def test_unet_concat_segments():
    torch.manual_seed(0)
    model = randomize_bn(zoo.TinyUNet())
    zero_columns(model.dec1[0], [8 + 1, 8 + 2, 16 + 3])  # dec2 filters 1, 2 and enc1 filter 3, via the concat
    zero_columns(model.dec2[0], [16 + 0])  # e2's filter 0 (second half of the first concat)
    zero_columns(model.enc2[0], [3])  # ... and their other readers
    zero_columns(model.mid[0], [0])
    zero_columns(model.dec2[0], [0, 1])  # the transposed conv's filters 0, 1
    zero_columns(model.up, [5])  # ConvTranspose weight (C, F, k): mid's filter 5 is read by nobody else
    x = torch.randn(2, 3, 16, 16)
    result = prune(model, x[:1], 0.05)
    pruned = result.model
    assert pruned.dec2[0].out_channels == 14 and pruned.enc1[0].out_channels == 7
    assert pruned.enc2[0].out_channels == 15 and pruned.dec1[0].in_channels == 14 + 7
    assert (pruned.up.in_channels, pruned.up.out_channels) == (15, 14) and pruned.mid[0].out_channels == 15
    assert pruned.dec2[0].in_channels == 14 + 15
    assert_same_output(model, pruned, x)


def test_mobilenet_depthwise_and_inverted_residuals():
    torch.manual_seed(0)
    model = randomize_bn(zoo.TinyMobileNetV2())
    for block in model.blocks:
        zero_columns(block.block[6], range(0, block.block[6].in_channels, 3))  # a third of the expansion
    with torch.no_grad():
        model.classifier[1].weight[:, 10:20] = 0.0  # Linear after avgpool+flatten
    x = torch.randn(2, 3, 32, 32)
    result = prune(model, x[:1], 0.05)
    pruned = result.model
    dw = pruned.blocks[0].block[3]
    assert dw.groups == dw.in_channels == dw.out_channels == pruned.blocks[0].block[0].out_channels < 64
    assert pruned.last[0].out_channels == 54 and pruned.classifier[1].in_features == 54
    assert_same_output(model, pruned, x)


@pytest.mark.parametrize("spelling,prunable", [("flatten", True), ("view_computed", True), ("view_literal", False)])
def test_flatten_of_a_spatial_map_maps_channels_unless_the_size_is_literal(spelling, prunable):
    class Flat(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv, self.fc = nn.Conv2d(3, 4, 3), nn.Linear(4 * 4 * 4, 2)

        def forward(self, x):
            y = self.conv(x)
            if spelling == "flatten":
                flat = y.flatten(1)
            elif spelling == "view_computed":
                flat = y.view(y.size(0), -1)
            else:
                flat = y.view(-1, 64)  # a literal: would not fit 3 channels
            return self.fc(flat)

    model = Flat().eval()
    with torch.no_grad():
        model.fc.weight[:, :16] = 0.0  # conv filter 0 (channel-major: columns 0-15) is unused
    result = prune(model, torch.randn(1, 3, 6, 6), 0.05)
    conv_group = next(g for g in result.plan.groups if g.members == ["conv"])
    assert (conv_group.width_after == 3) == prunable, conv_group
    if prunable:
        assert result.model.fc.in_features == 48
        assert_same_output(model, result.model, torch.randn(3, 3, 6, 6))
    else:
        assert "literal" in conv_group.frozen


def test_channels_last_linear_mlp_prunes_its_hidden_width():
    class Block(nn.Module):  # ConvNeXt-style: dwconv, permute, LayerNorm, Linear-GELU-Linear, permute back
        def __init__(self, c=8):
            super().__init__()
            self.dw, self.norm = nn.Conv2d(c, c, 3, padding=1, groups=c), nn.LayerNorm(c)
            self.fc1, self.fc2 = nn.Linear(c, 4 * c), nn.Linear(4 * c, c)

        def forward(self, x):
            y = self.norm(self.dw(x).permute(0, 2, 3, 1))
            return x + self.fc2(torch.nn.functional.gelu(self.fc1(y))).permute(0, 3, 1, 2)

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.stem, self.block, self.head = nn.Conv2d(3, 8, 1), Block(), nn.Conv2d(8, 2, 1)

        def forward(self, x):
            return self.head(self.block(self.stem(x)))

    model = Net().eval()
    with torch.no_grad():
        model.block.fc2.weight[:, ::2] = 0.0  # half of the hidden width is dead
    result = prune(model, torch.randn(1, 3, 6, 6), 0.05, round_to=1)
    assert result.model.block.fc1.out_features == 16 and result.model.block.fc2.in_features == 16
    assert result.model.stem.out_channels == 8  # the stream feeds a LayerNorm: kept
    assert_same_output(model, result.model, torch.randn(2, 3, 6, 6))


def test_lit_checkpoint_prune_records_slim_architecture(planted_shg, tmp_path):
    src = tmp_path / "shg.pt"
    save_model_checkpoint(planted_shg, src, SMALL_SHAPE)
    assert main(["prune", str(src), "--round-to", "1"]) == 0
    pruned = load(tmp_path / "shg.pruned.pt")
    assert pruned.kind == "checkpoint"
    widths = pruned.config["widths"]
    assert widths["stem_res3"][0] == SMALL_SHG["features"] - 5
    rebuilt = StackedHourglass(**pruned.config)  # trainable from scratch with the slim widths
    assert sum(p.numel() for p in rebuilt.parameters()) == sum(p.numel() for p in pruned.module.parameters())
    assert_same_output(planted_shg, pruned.module, torch.randn(2, *SMALL_SHAPE[1:]))


@pytest.mark.slow
def test_cli_dry_run_nothing_unused_and_bad_arguments(tmp_path, small_ckpt):
    assert main(["prune", str(small_ckpt), "--dry-run"]) == 0
    assert not (tmp_path / "shg.pruned.pt").exists()
    result = run_lit("prune", small_ckpt)  # nothing to remove: the output is still written, unchanged
    assert result.returncode == 0 and "nothing removed: " in result.stdout and "the input, unchanged" in result.stdout
    assert "kept whole" in result.stdout  # and why: the groups kept whole, with their reasons
    assert load(tmp_path / "shg.pruned.pt").kind == "checkpoint"
    for bad in (["--thresh", "-0.1"], ["--round-to", "0"], ["--input-shape", "1,2,x"], ["-o", str(small_ckpt)]):
        assert main(["prune", str(small_ckpt), *bad]) == 2, bad
    pickle_path = tmp_path / "mb.pt"
    torch.save(zoo.TinyMobileNetV2(), pickle_path)
    result = run_lit("prune", pickle_path, "--trust-pickle")
    assert result.returncode == 2 and "--input-shape" in result.stderr


@pytest.mark.slow
def test_untraceable_model_is_exit_2(tmp_path):
    src = tmp_path / "dd.pt"
    torch.save(zoo.DataDependent(), src)
    result = run_lit("prune", src, "--trust-pickle", "--input-shape", "1,3,8,8")
    assert result.returncode == 2 and "trace" in result.stderr and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("dim,prunable", [(-3, False), (1, False), (None, False), (-1, True)])
def test_softmax_over_channels_freezes(dim, prunable):
    class Attn(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv, self.soft, self.head = nn.Conv2d(3, 6, 1), nn.Softmax(dim=dim), nn.Conv2d(6, 2, 1)

        def forward(self, x):
            return self.head(self.soft(self.conv(x)))

    model = Attn().eval()
    zero_columns(model.head, [0, 1])
    result = prune(model, torch.randn(1, 3, 4, 4), 0.05, 1)
    group = next(g for g in result.plan.groups if g.members == ["conv"])
    assert (group.width_after < 6) == prunable, group
    if prunable:
        assert_same_output(model, result.model, torch.randn(2, 3, 4, 4))


def test_untraceable_submodule_is_kept_and_the_rest_prunes():
    torch.manual_seed(0)
    model = randomize_bn(zoo.PartlyTraceable())
    zero_columns(model.head, range(6))  # conv2's filters 0-5: behind the untraceable gate, still prunable
    zero_columns(model.conv2, range(4))  # conv1's filters 0-3: they feed the gate, which is kept whole
    x = torch.randn(2, 3, 8, 8)
    result = prune(model, x[:1], 0.05, round_to=1)
    assert result.model.conv2.out_channels == 10 and result.model.bn2.num_features == 10
    assert result.model.conv1.out_channels == 16
    gate_group = next(g for g in result.plan.groups if g.members == ["conv1"])
    assert "could not be traced" in gate_group.frozen
    assert_same_output(model, result.model, x)
