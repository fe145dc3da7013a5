"""Issue 20: the public rule API (lit.register_rule, lit.explain), rules tested in isolation, layer kinds."""
import operator

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import lit
from lit import rules
from lit.graph.kinds import KINDS, PER_CHANNEL
from lit.rules import RULES


class SameConv(nn.Conv2d):
    """A "same padding" conv as users write it: an nn.Conv2d subclass whose forward is functional."""

    def forward(self, x):
        pad = [(k - 1) // 2 for k in self.kernel_size for _ in (0, 1)]
        return F.conv2d(F.pad(x, pad), self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


class SameConvNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.a = SameConv(3, 16, 3)
        self.bn = nn.BatchNorm2d(16)
        self.b = SameConv(16, 8, 3)
        self.head = nn.Conv2d(8, 2, 1)

    def forward(self, x):
        return self.head(torch.relu(self.b(torch.relu(self.bn(self.a(x))))))


def _zero_columns(conv: nn.Conv2d, channels: list[int]) -> None:
    with torch.no_grad():
        conv.weight[:, channels] = 0.0


def test_conv_subclass_with_functional_forward_prunes_exactly():
    torch.manual_seed(0)
    model = SameConvNet().eval()
    _zero_columns(model.b, [1, 4, 9, 15])
    _zero_columns(model.head, [0, 5])
    x = torch.randn(2, 3, 16, 16)
    result = lit.prune(model, x[:1], threshold=1e-6, round_to=1)
    assert result.model.a.out_channels == 12 and result.model.b.in_channels == 12
    assert result.model.b.out_channels == 6 and result.model.head.in_channels == 6
    with torch.no_grad():
        assert float((result.model(x) - model(x)).abs().max() / model(x).abs().max()) < 1e-5


class LayerScale(nn.Module):
    """A learned per-channel scale, as ConvNeXt-style blocks hold it: one entry per channel."""

    def __init__(self, channels: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.rand(channels, 1, 1) + 0.5)

    def forward(self, x):
        return x * self.gamma


class Swish2(nn.Module):
    def forward(self, x):
        return x * torch.sigmoid(2 * x)


class ScaledNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.a = nn.Conv2d(3, 12, 3, padding=1)
        self.scale = LayerScale(12)
        self.act = Swish2()
        self.b = nn.Conv2d(12, 4, 1)

    def forward(self, x):
        return self.b(self.act(self.scale(self.a(x))))


def test_a_registered_per_channel_module_is_sliced_and_the_prune_is_exact():
    torch.manual_seed(0)
    model = ScaledNet().eval()
    _zero_columns(model.b, [2, 3, 7])
    x = torch.randn(2, 3, 8, 8)
    before = lit.explain(model, x[:1])  # traced through: gamma is a constant tensor, the channels are kept
    assert before.kept("scale_gamma") and lit.prune(model, x[:1], 1e-6, 1).model.a.out_channels == 12

    table = lit.register_rule(LayerScale, lit.rules.per_channel_module)
    table = lit.register_rule(Swish2, lit.rules.pointwise_module, table)
    after = lit.explain(model, x[:1], rules=table)
    assert after.rule("scale") == "per_channel_module" and after.rule("act") == "pointwise_module"
    assert after.classes("scale") == after.classes("a") == after.classes("act") and not after.kept("scale")
    assert lit.explain(model, x[:1]).kept("scale_gamma")  # the default table did not change
    result = lit.prune(model, x[:1], 1e-6, 1, rules=table)
    assert result.model.a.out_channels == 9 and tuple(result.model.scale.gamma.shape) == (9, 1, 1)
    with torch.no_grad():
        assert float((result.model(x) - model(x)).abs().max() / model(x).abs().max()) < 1e-5


def test_a_rule_table_as_a_value_reaches_explain_prune_and_sparsity_and_leaves_the_default_alone():
    torch.manual_seed(0)
    model = ScaledNet().eval()
    _zero_columns(model.b, [2, 3, 7])
    x = torch.randn(2, 3, 8, 8)
    table = RULES.copy()
    table.register(LayerScale, lit.rules.per_channel_module)
    table.register(Swish2, lit.rules.pointwise_module)
    assert lit.explain(model, x[:1], rules=table).rule("scale") == "per_channel_module"
    assert lit.prune(model, x[:1], 1e-6, 1, rules=table).model.a.out_channels == 9
    assert lit.prune(model, x[:1], 1e-6, 1).model.a.out_channels == 12  # RULES itself was not changed
    assert lit.ChannelSparsity(model, x[:1], target_macs=0.5, total_steps=10, rules=table).summary().classes == 12
    with pytest.raises(lit.LitError, match="100% of the macs are left"):  # by default the scale keeps them all
        lit.ChannelSparsity(model, x[:1], target_macs=0.5, total_steps=10)


def test_the_default_rule_table_is_read_only():
    with pytest.raises(TypeError, match="read-only"):
        RULES.register(LayerScale, lit.rules.per_channel_module)
    with pytest.raises(TypeError):
        RULES.modules[LayerScale] = lit.rules.per_channel_module
    assert LayerScale not in RULES.modules


def test_a_wrong_registered_rule_is_caught_by_the_self_check_and_named():
    def forgets_the_scale(b, node):  # claims the module passes channels but never slices gamma
        return b.chans[node.args[0]]

    torch.manual_seed(0)
    model = ScaledNet().eval()
    _zero_columns(model.b, [2, 3, 7])
    table = lit.register_rule(LayerScale, forgets_the_scale)
    with pytest.raises(lit.LitBug, match="lit.register_rule may be wrong: LayerScale"):
        lit.prune(model, torch.randn(1, 3, 8, 8), 1e-6, 1, rules=table)


def test_register_rule_refuses_what_is_not_an_op():
    with pytest.raises(TypeError, match="not an nn.Module subclass"):
        RULES.copy().register(int, rules.keep)
    with pytest.raises(TypeError, match="a rule is a function"):
        RULES.copy().register(torch.relu, "elementwise")


def test_a_table_of_your_own_leaves_the_default_alone():
    table = RULES.copy()
    table.register(operator.add, rules.keep)
    model = ResidualNet().eval()
    x = torch.randn(1, 4, 8, 8)
    assert lit.explain(model, x, table).rule("add") == "keep" and lit.explain(model, x).rule("add") == "elementwise"


class ResidualNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b, self.c = nn.Conv2d(4, 6, 1), nn.Conv2d(4, 6, 3, padding=1), nn.Conv2d(6, 2, 1)

    def forward(self, x):
        return self.c(self.a(x) + self.b(x))


class CatNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b, self.c = nn.Conv2d(3, 4, 1), nn.Conv2d(3, 5, 1), nn.Conv2d(9, 2, 1)

    def forward(self, x):
        y = torch.cat([self.a(x), self.b(x)], dim=1)
        return self.c(y), y.mean(dim=(2, 3))


def test_rules_in_isolation_add_ties_cat_concatenates_mean_keeps_channels_apart():
    x = torch.randn(1, 4, 8, 8)
    residual = lit.explain(ResidualNet().eval(), x)
    assert residual.classes("add") == residual.classes("a") == residual.classes("b")
    assert len(set(residual.classes("add"))) == 6 and not residual.kept("add")

    cat = lit.explain(CatNet().eval(), torch.randn(1, 3, 8, 8))
    assert cat.classes("cat") == cat.classes("a") + cat.classes("b")
    assert cat.classes("mean") == cat.classes("cat")
    assert set(cat.kept("mean").values()) == {"model output"}  # y is an output: every class of it is kept
    assert "model output" in str(cat) and "concat" in str(cat)


def test_an_unknown_op_keeps_every_channel_it_touches():
    class Odd(nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.b = nn.Conv2d(3, 6, 1), nn.Conv2d(6, 2, 1)

        def forward(self, x):
            return self.b(torch.cumsum(self.a(x), dim=1))

    explained = lit.explain(Odd().eval(), torch.randn(1, 3, 4, 4))
    assert explained.rule("cumsum") == "keep"
    assert len(explained.kept("a")) == 6 and "cumsum is not understood" in next(iter(explained.kept("a").values()))


def test_every_kind_is_named_in_plans_and_found_again():
    assert set(KINDS) == {"dense", "dense_in_out", "grouped", "depthwise", "per_channel", "group_norm", "recurrent",
                          "multihead", "pieces"}
    bn = nn.BatchNorm2d(8)
    PER_CHANNEL.slice(bn, [0, 3, 5], [0, 3, 5])
    assert bn.num_features == 3 and tuple(bn.running_var.shape) == (3,) and tuple(bn.weight.shape) == (3,)
    assert PER_CHANNEL.widths(LayerScale(7)) == (7, 7)
    gn = nn.GroupNorm(4, 8)  # groups of 2: the plan keeps whole groups, and num_groups follows
    KINDS["group_norm"].slice(gn, [2, 3, 6, 7], [2, 3, 6, 7])
    assert (gn.num_groups, gn.num_channels, tuple(gn.weight.shape)) == (2, 4, (4,))
    in_out = nn.Module()  # a weight stored (in, out), applied by torch.addmm (HF Conv1D)
    in_out.weight, in_out.bias = nn.Parameter(torch.arange(12.0).view(3, 4)), nn.Parameter(torch.arange(4.0))
    KINDS["dense_in_out"].slice(in_out, [1, 3], [0, 2])  # outputs are columns, inputs rows
    assert in_out.weight.tolist() == [[1.0, 3.0], [9.0, 11.0]] and in_out.bias.tolist() == [1.0, 3.0]
    assert KINDS["dense_in_out"].widths(in_out) == (2, 2)


def test_pieces_kind_recomputes_each_piece_from_the_channels_it_keeps():
    from lit.graph.kinds import PIECES
    from lit.onnx.ops import ChannelPieces

    split = ChannelPieces(8, [(0, 3), (3, 8)], single=False)
    PIECES.slice(split, [0, 2, 3, 5, 6], [0, 2, 3, 5, 6])  # piece 1 keeps 0 and 2, piece 2 keeps 3, 5, 6
    assert split.pieces == [(0, 2), (2, 5)] and PIECES.widths(split) == (5, 5)
    part = ChannelPieces(8, [(4, 8)], single=True)
    PIECES.slice(part, [1, 6], [1, 6, 7])
    assert part.pieces == [(1, 3)] and part.width == 3
    assert torch.equal(part(torch.arange(3.0).view(1, 3, 1, 1)).flatten(), torch.tensor([1.0, 2.0]))


class Gate(nn.Module):
    """Two inputs: ``a`` scaled by the mean over ``b``'s channels (every channel of ``b`` is used)."""

    def forward(self, a, b):
        return a * torch.sigmoid(b.mean(1, keepdim=True))


class GatedNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.g, self.gate, self.d = nn.Conv2d(3, 6, 1), nn.Conv2d(3, 6, 1), Gate(), nn.Conv2d(6, 2, 1)

    def forward(self, x):
        return self.d(self.gate(self.a(x), self.g(x)))


def test_an_operand_a_registered_rule_forgets_is_kept_not_pruned():
    """issue 28: the builder checks the rule contract (every tensor operand accounted for) for rules that
    are not LIT's own; what a rule leaves alone is kept, so the prune stays exact instead of failing."""
    def passes_the_first(b, node):  # forgets that g's channels all feed the gate
        return b.chans[node.args[0]]

    torch.manual_seed(0)
    model = GatedNet().eval()
    _zero_columns(model.d, [1, 2])
    table = lit.register_rule(Gate, passes_the_first)
    x = torch.randn(1, 3, 8, 8)
    explained = lit.explain(model, x, rules=table)
    assert any("did not account for operand" in why for why in explained.kept("g").values())
    result = lit.prune(model, x, 1e-6, 1, rules=table)
    assert result.model.a.out_channels == 4 and result.model.g.out_channels == 6
    assert result.max_output_change < 1e-5
