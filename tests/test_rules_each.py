"""Every built-in channel rule on its own (issue 28): a small traced graph each, and what the rule made of
the channel ids (tied, moved, passed, recorded as a layer, or kept). End-to-end proofs are in
tests/test_prune.py; here a wrong rule shows up by name."""
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import lit

X = torch.randn(1, 3, 8, 8, generator=torch.Generator().manual_seed(0))


class Net(nn.Module):
    """conv a (3 -> 4) then ``op``; ``op(self, a)`` returns what the last conv b (4 channels in) reads,
    unless it returns a final tensor itself."""

    def __init__(self, op, b_in: int = 4):
        super().__init__()
        self.a, self.c = nn.Conv2d(3, 4, 1), nn.Conv2d(4, 4, 1)
        self.bn, self.gn = nn.BatchNorm2d(4), nn.GroupNorm(2, 4)
        self.b = nn.Conv2d(b_in, 2, 1)
        self.op = op

    def forward(self, x):
        return self.b(self.op(self, self.a(x)))


def walk(op, b_in: int = 4):
    explained = lit.explain(Net(op, b_in).eval(), X)
    return {r.node: r for r in explained.records}, explained.graph


def a_ids(graph):
    return graph.layers["a"].outputs


def b_reads(graph):
    return graph.layers["b"].inputs


def frozen(graph, ids) -> bool:
    roots = set(graph.frozen_classes())
    return all(graph.find(i) in roots for i in ids)


@pytest.mark.parametrize("op, rule", [
    (lambda m, a: torch.relu(a), "elementwise"),
    (lambda m, a: a.contiguous(), "first_operand"),
    (lambda m, a: F.max_pool2d(a, 2), "spatial"),
    (lambda m, a: m.bn(a), "per_channel_module"),
    (lambda m, a: F.pad(a, (1, 1, 1, 1)), "pad"),
    (lambda m, a: a.mean((2, 3), keepdim=True), "reduction"),
    (lambda m, a: torch.stack([a, m.c(a)], 1).sum(1), "stack"),  # SKNet's branches
    (lambda m, a: F.pixel_unshuffle(F.pixel_shuffle(a, 2), 2), "pixel_shuffle"),
])
def test_ops_that_keep_each_channel_pass_its_id(op, rule):
    records, graph = walk(op)
    assert any(r.rule == rule for r in records.values())
    assert [graph.find(i) for i in b_reads(graph)] == [graph.find(i) for i in a_ids(graph)]
    assert not frozen(graph, a_ids(graph))


def test_a_sum_ties_its_operands_position_by_position():
    records, graph = walk(lambda m, a: a + m.c(a))
    assert records["add"].rule == "elementwise"
    c_out = graph.layers["c"].outputs
    assert [graph.find(i) for i in c_out] == [graph.find(i) for i in a_ids(graph)]


def test_a_per_channel_constant_operand_keeps_the_channels():
    scale = torch.rand(4, 1, 1) + 0.5
    _, graph = walk(lambda m, a: a * scale)
    assert frozen(graph, a_ids(graph))


def test_metadata_reads_no_channels():
    records, graph = walk(lambda m, a: a.view(a.size(0), -1, 8, 8))
    assert records["size"].rule == "metadata" and not frozen(graph, a_ids(graph))


@pytest.mark.parametrize("dim, kept", [(1, True), (2, False)])
def test_softmax_over_the_channels_keeps_them(dim, kept):
    _, graph = walk(lambda m, a: F.softmax(a, dim=dim))
    assert frozen(graph, a_ids(graph)) is kept


def test_permute_moves_the_channel_dim():
    records, graph = walk(lambda m, a: a.permute(0, 2, 3, 1).permute(0, 3, 1, 2))
    assert records["permute"].channels.dim == 3 and records["permute_1"].channels.dim == 1
    assert not frozen(graph, a_ids(graph))


def test_flatten_maps_each_channel_to_its_positions_and_a_literal_count_keeps():
    class Flat(nn.Module):
        def __init__(self):
            super().__init__()
            self.a, self.fc = nn.Conv2d(3, 4, 1), nn.Linear(4 * 64, 2)

        def forward(self, x):
            return self.fc(self.a(x).flatten(1))

    explained = lit.explain(Flat().eval(), X)
    graph = explained.graph
    reads = graph.layers["fc"].inputs
    assert len(reads) == 256 and graph.find(reads[64]) == graph.find(graph.layers["a"].outputs[1])
    _, graph = walk(lambda m, a: a.reshape(1, 4, 64).reshape(1, 4, 8, 8))
    assert frozen(graph, a_ids(graph))  # view(n, 4, -1): a literal channel count


def test_a_reduction_over_the_channels_keeps_them():
    _, graph = walk(lambda m, a: a * a.mean(1, keepdim=True))
    assert frozen(graph, a_ids(graph))


def test_concat_along_channels_concatenates_the_ids():
    records, graph = walk(lambda m, a: torch.cat([a, m.bn(a)], 1), b_in=8)
    assert records["cat"].rule == "concat"
    assert [graph.find(i) for i in b_reads(graph)] == [graph.find(i) for i in a_ids(graph)] * 2


def test_equal_chunks_along_channels_are_parts_with_one_width_and_literal_splits_keep():
    def swapped(parts):
        first, second = parts
        return torch.cat([second, first], 1)

    _, graph = walk(lambda m, a: swapped(a.chunk(2, 1)))
    assert not frozen(graph, a_ids(graph)) and len(graph.equal) == 1
    assert [graph.find(i) for i in b_reads(graph)] == [graph.find(i) for i in a_ids(graph)[2:] + a_ids(graph)[:2]]
    _, graph = walk(lambda m, a: swapped(a.split((1, 3), 1)))
    assert frozen(graph, a_ids(graph))


@pytest.mark.parametrize("index, kept", [((slice(None), slice(None), slice(1, None)), False),
                                         ((slice(None), slice(0, 2)), True)])
def test_indexing_passes_other_dims_and_keeps_a_channel_slice(index, kept):
    _, graph = walk(lambda m, a: F.pad(a[index], (0, 0, 1, 0)) if not kept else torch.cat([a[index]] * 2, 1))
    assert frozen(graph, a_ids(graph)) is kept


def test_a_conv_records_its_columns_and_fresh_filters():
    records, graph = walk(lambda m, a: a)
    use = graph.layers["b"]
    assert records["b"].rule == "dense_module" and use.kind.name == "dense"
    assert len(use.inputs) == 4 and len(use.outputs) == 2 and not set(use.outputs) & set(use.inputs)


def test_functional_conv_and_batch_norm_on_a_module_s_own_tensors_are_layers():
    def op(m, a):
        y = F.batch_norm(a, m.bn.running_mean, m.bn.running_var, m.bn.weight, m.bn.bias, False)
        return F.conv2d(y, m.c.weight, m.c.bias)

    records, graph = walk(op)
    assert records["batch_norm"].rule == "batch_norm_function" and "bn" in graph.layers
    assert records["conv2d"].rule == "layer_function" and graph.layers["c"].kind.name == "dense"
    assert not frozen(graph, a_ids(graph))


def test_a_norm_across_channels_keeps_them():
    records, graph = walk(lambda m, a: F.layer_norm(a, a.shape[1:]))
    assert records["layer_norm"].rule == "keep_norm" and frozen(graph, a_ids(graph))


@pytest.mark.parametrize("op", [lambda m, a: m.gn(a),
                                lambda m, a: F.group_norm(a, m.gn.num_groups, m.gn.weight, m.gn.bias)])
def test_group_norm_ties_each_group_into_one_class_and_keeps_groups_apart(op):
    records, graph = walk(op)
    assert graph.layers["gn"].kind.name == "group_norm" and not frozen(graph, a_ids(graph))
    roots = [graph.find(i) for i in a_ids(graph)]
    assert roots[0] == roots[1] and roots[2] == roots[3] and roots[0] != roots[2]  # GroupNorm(2, 4)
    assert [graph.find(i) for i in b_reads(graph)] == roots


def test_group_norm_on_other_tensors_keeps_its_channels():
    records, graph = walk(lambda m, a: F.group_norm(a, 2, m.bn.weight, m.bn.bias))
    assert records["group_norm"].rule == "group_norm" and frozen(graph, a_ids(graph))


def test_the_default_table_maps_each_op_to_its_rule_module():
    """The default table (lit.rules.table.RuleTable) hands ops to the rules of lit.rules.pointwise, .shapes,
    .reshape and .weighted; a class it does not know (a subclass) gets no rule, so its channels are kept."""
    from lit.rules import RULES
    from lit.rules.base import Rule
    from lit.rules.pointwise import elementwise, pointwise_module
    from lit.rules.reshape import reshape
    from lit.rules.shapes import concat, permute
    from lit.rules.table import RuleTable
    from lit.rules.weighted import dense_module

    assert isinstance(RULES, RuleTable) and RULES.frozen
    assert RULES.modules[nn.Conv2d] is dense_module and RULES.modules[nn.ReLU] is pointwise_module
    assert RULES.functions[torch.cat] is concat and RULES.methods["permute"] is permute
    assert RULES.methods["add"] is elementwise and callable(Rule)
    assert RULES.methods["view"] is reshape and RULES.functions[torch.reshape] is reshape
    assert RULES.functions[torch.where] is elementwise

    class MyConv(nn.Conv2d):
        pass

    assert MyConv not in RULES.modules


def test_products_tie_heads_pass_rows_and_keep_what_they_sum_over():
    """lit.rules.attention: a matmul over a batch of heads ties them; the contracted dim is kept."""
    from lit.rules.attention import matmul, scaled_dot_product_attention

    assert matmul.__module__ == scaled_dot_product_attention.__module__ == "lit.rules.attention"

    def per_channel_matrices(m, a):  # (1, 4, 8, 8) @ (8, 8): one product per channel (a batch dim): they pass
        return a @ torch.ones(8, 8)

    records, graph = walk(per_channel_matrices)
    assert records["matmul"].rule == "matmul" and not frozen(graph, a_ids(graph))
    assert [graph.find(i) for i in b_reads(graph)] == [graph.find(i) for i in a_ids(graph)]

    def contracted(m, a):  # channels-last (1, 8, 8, 4) @ (4, 4): summed over the channels: keep
        return (a.permute(0, 2, 3, 1) @ torch.ones(4, 4)).permute(0, 3, 1, 2)

    records, graph = walk(contracted)
    assert records["matmul"].rule == "matmul" and frozen(graph, a_ids(graph))
