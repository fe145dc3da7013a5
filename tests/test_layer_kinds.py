"""Beyond convolution bodies, end to end: GroupNorm in whole groups, a Linear after flatten, Hugging Face
transformers' MLPs. Each prunes what is planted (provably unread) and is exact."""
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import lit

from layer_kind_models import (
    HeadsAttention,
    LeNet,
    MultiheadAttentionNet,
    Recurrent,
    plant_dead_mlp_units,
    plant_recurrent,
    tiny_transformer,
    transformers_module,
)


class TimmStyleGroupNorm(nn.GroupNorm):
    """A library's GroupNorm subclass whose forward torch.fx traces into (F.group_norm on its own tensors)."""

    def forward(self, x):
        return F.group_norm(x, self.num_groups, self.weight, self.bias, self.eps)


class GroupNormNet(nn.Module):
    def __init__(self, norm=nn.GroupNorm):
        super().__init__()
        self.a, self.gn, self.b = nn.Conv2d(3, 16, 3, padding=1), norm(4, 16), nn.Conv2d(16, 8, 3, padding=1)

    def forward(self, x):
        return self.b(torch.relu(self.gn(self.a(x))))


def _plain_group_norm(groups, channels):
    return nn.GroupNorm(groups, channels, affine=False)  # no tensors: only num_groups follows


@pytest.mark.parametrize("norm", [nn.GroupNorm, TimmStyleGroupNorm, _plain_group_norm])
def test_group_norm_loses_whole_groups_only(norm):
    torch.manual_seed(0)
    model = GroupNormNet(norm).eval()
    with torch.no_grad():
        model.b.weight[:, 4:8] = 0  # group 1 unread
        model.b.weight[:, 9] = 0  # one channel of group 2: its group still reads it through the statistics
    x = torch.randn(2, 3, 8, 8)
    result = lit.prune(model, x, threshold=1e-6)
    assert (result.model.gn.num_groups, result.model.gn.num_channels, result.model.a.out_channels) == (3, 12, 12)
    with torch.no_grad():
        assert torch.allclose(result.model(x), model(x), atol=1e-5)
    rounded = lit.prune(model, x, threshold=1e-6, round_to=8)  # 12 rounds up to 16: the group comes back whole
    assert rounded.model.gn.num_groups * 4 == rounded.model.gn.num_channels == rounded.model.a.out_channels


def test_a_dead_conv_channel_before_flatten_takes_its_columns_of_the_linear():
    torch.manual_seed(0)
    model = LeNet().eval()
    with torch.no_grad():
        model.f1.weight[:, :16 * 3] = 0  # the 4x4 columns of c2's channels 0, 1, 2
    x = torch.randn(1, 1, 28, 28)
    result = lit.prune(model, x, threshold=1e-6)
    assert result.model.c2.out_channels == 13 and result.model.f1.in_features == 13 * 16
    with torch.no_grad():
        assert torch.allclose(result.model(x), model(x), atol=1e-5)


def _transformers():
    transformers = transformers_module()
    if transformers is None:
        pytest.skip("transformers is not installed")
    return transformers


@pytest.mark.parametrize("arch", ["bert", "vit", "gpt2"])
def test_hugging_face_models_lose_their_unread_mlp_units(arch):
    """GPT-2's MLP is two HF Conv1D (torch.addmm on an (in, out) weight, the output width read from ``self.nf``):
    a dense_in_out layer whose ``nf`` the plan rewrites, so the pruned model runs at any sequence length and a
    fresh model reshaped by the plan loads the pruned weights."""
    transformers = _transformers()
    torch.manual_seed(0)
    model, example = tiny_transformer(arch)
    units = plant_dead_mlp_units(model, 16)
    result = lit.prune(model, example, threshold=1e-6)
    assert result.params_before - result.params_after == units * (2 * 32 + 1)  # a row + bias in, a column out
    assert result.self_check_error < 1e-5
    with torch.no_grad():
        args = example if isinstance(example, dict) else {"pixel_values": example}
        before, after = model(**args)[0], result.model(**args)[0]
    assert torch.allclose(before, after, atol=1e-5)
    if arch == "gpt2":
        assert result.plan.attributes == {f"h.{i}.mlp.c_fc": {"nf": 48} for i in range(2)}
        longer = {"input_ids": torch.randint(0, 100, (2, 13))}
        fresh = lit.apply_plan(transformers.GPT2Model(model.config), result.plan.to_json())
        fresh.load_state_dict(result.model.state_dict())
        with torch.no_grad():
            assert torch.allclose(model(**longer)[0], fresh.eval()(**longer)[0], atol=1e-5)


def test_gpt2_heads_go_whole_with_the_split_size_its_forward_reads():
    """GPT-2 splits c_attn's output with ``split(self.split_size)``, and ``split_size`` equals ``embed_dim``: the
    tracer notes that forward() read ``split_size`` (ExampleTracer.attribute_reads), so the plan sets that one to the
    kept width and leaves ``embed_dim``, the residual width, as it is. A head whose c_proj rows are zero goes whole
    (its query, key and value columns), the pruned model runs at another sequence length, and a fresh GPT2Model
    reshaped by the plan loads the pruned weights."""
    transformers = _transformers()
    torch.manual_seed(0)
    model, example = tiny_transformer("gpt2")
    with torch.no_grad():
        model.h[0].attn.c_proj.weight[8:16] = 0  # head 1 of layer 0 writes nothing (Conv1D stores (in, out))
        model.h[1].attn.c_proj.weight[:8] = 0
        model.h[1].attn.c_proj.weight[20] = 0  # one unit of head 2: a part of a head is never removed
    result = lit.prune(model, example, threshold=1e-6)
    assert [block.attn.c_attn.nf for block in result.model.h] == [72, 72]
    assert [block.attn.split_size for block in result.model.h] == [24, 24]
    assert [block.attn.embed_dim for block in result.model.h] == [32, 32]
    assert result.plan.attributes["h.0.attn"] == {"split_size": 24}
    longer = {"input_ids": torch.randint(0, 100, (2, 13))}
    fresh = lit.apply_plan(transformers.GPT2Model(model.config), result.plan.to_json())
    fresh.load_state_dict(result.model.state_dict())
    with torch.no_grad():
        assert torch.allclose(model(**longer)[0], result.model(**longer)[0], atol=1e-5)
        assert torch.allclose(model(**longer)[0], fresh.eval()(**longer)[0], atol=1e-5)


def test_the_tracer_notes_attribute_reads_and_leaves_the_classes_as_they_were():
    from lit.graph.tracing import attributes_read, trace

    class Sized(nn.Module):
        def __init__(self):
            super().__init__()
            self.width, self.same, self.unread = 4, 4, 4
            self.conv = nn.Conv2d(8, 8, 1)

        def forward(self, x):
            a, b = self.conv(x).split(self.width, 1)
            return a * b

    gm = trace(Sized().eval(), torch.randn(1, 8, 4, 4))
    assert attributes_read(gm, "") >= {"width"} and not attributes_read(gm, "") & {"same", "unread"}
    assert "__getattribute__" not in Sized.__dict__ and "__getattribute__" not in nn.Module.__dict__


@pytest.mark.parametrize("fused", [False, True])
def test_an_attention_head_goes_whole_when_its_output_columns_are_zero(fused):
    torch.manual_seed(0)
    model = HeadsAttention(fused=fused).eval()
    with torch.no_grad():
        model.o.weight[:, 8:16] = 0  # head 1 contributes nothing
        model.o.weight[:, 20] = 0  # one column of head 2: a part of a head is never removed
    x = torch.randn(2, 5, 32)
    result = lit.prune(model, x, threshold=1e-6)
    assert [result.model.q.out_features, result.model.v.out_features, result.model.o.in_features] == [24, 24, 24]
    with torch.no_grad():
        assert torch.allclose(result.model(x), model(x), atol=1e-5)


@pytest.mark.parametrize("heads", [4, 3])
def test_timm_attention_heads_go_with_num_heads_rewritten(heads):
    """timm's qkv.reshape(B, N, 3, self.num_heads, self.head_dim): with 3 heads the literal 3 and num_heads are
    equal; the tracer's ReadInt says which size was the attribute, so the heads still go."""
    from model_zoo import import_vision

    timm = import_vision("timm")
    if timm is None:
        pytest.skip("timm is not installed")
    torch.manual_seed(0)
    model = timm.create_model("vit_small_patch16_224", pretrained=False, img_size=32, patch_size=8, depth=1,
                              embed_dim=16 * heads, num_heads=heads, num_classes=3).eval()
    attention = model.blocks[0].attn  # qkv.reshape(B, N, 3, self.num_heads, self.head_dim), reshape(.., self.attn_dim)
    with torch.no_grad():
        attention.proj.weight[:, 16:32] = 0  # head 1 (head_dim 16)
    x = torch.randn(1, 3, 32, 32)
    result = lit.prune(model, x, threshold=1e-6)
    pruned, kept = result.model.blocks[0].attn, 16 * (heads - 1)
    assert (pruned.num_heads, pruned.attn_dim, pruned.qkv.out_features, pruned.proj.in_features) == (
        heads - 1, kept, 3 * kept, kept)
    assert result.plan.attributes["blocks.0.attn"] == {"num_heads": heads - 1, "attn_dim": kept}
    assert attention.num_heads == heads  # the caller's model as it was
    assert type(attention.num_heads) is int and type(result.model.blocks[0].attn.num_heads) is int
    with torch.no_grad():
        assert torch.allclose(result.model(x), model(x), atol=1e-5)


class FoldedHeadsAttention(nn.Module):
    """Attention computed with bmm over a batch of B * heads products: the heads folded into the batch dim by
    ``reshape(-1, N, head_dim)`` (or by ``reshape(B * self.num_heads, ...)``, a size that does not follow)."""

    def __init__(self, written_batch: bool):
        super().__init__()
        self.num_heads, self.head_dim, self.written_batch = 4, 8, written_batch
        self.qkv, self.proj = nn.Linear(32, 96), nn.Linear(32, 32)

    def forward(self, x):
        B, N, _ = x.shape
        folded = B * self.num_heads if self.written_batch else -1

        def heads(t):
            return t.reshape(B, N, self.num_heads, self.head_dim).permute(0, 2, 1, 3).reshape(folded, N, self.head_dim)

        q, k, v = (heads(t) for t in self.qkv(x).chunk(3, dim=-1))
        out = torch.bmm(torch.bmm(q, k.transpose(1, 2)).softmax(-1), v)
        return self.proj(out.reshape(B, self.num_heads, N, self.head_dim).permute(0, 2, 1, 3).reshape(B, N, -1))


@pytest.mark.parametrize("written_batch, batch", [(False, 1), (False, 2), (True, 1)])
def test_heads_folded_into_the_batch_dim_go_whole_where_the_folded_size_follows(written_batch, batch):
    """(B, heads, N, d) -> (B*heads, N, d), one bmm per head: the heads land on dim 0, once per sample, and follow
    when the folded size is -1 (a product of the input's own dims would do too); written as B * self.num_heads it
    would not follow once heads go, and the heads are kept."""
    torch.manual_seed(0)
    model = nn.Sequential(FoldedHeadsAttention(written_batch)).eval()  # a block of a model, as attention is
    with torch.no_grad():
        model[0].proj.weight[:, 8:16] = 0  # head 1 writes nothing
    x = torch.randn(batch, 5, 32)
    result = lit.prune(model, x, threshold=1e-6)
    pruned = result.model[0]
    if written_batch:
        assert (pruned.num_heads, pruned.qkv.out_features) == (4, 96)
        return
    assert (pruned.num_heads, pruned.qkv.out_features, pruned.proj.in_features) == (3, 72, 24)
    longer = torch.randn(3, 7, 32)  # another batch and length: the folded size follows
    with torch.no_grad():
        assert torch.allclose(result.model(longer), model(longer), atol=1e-5)


@pytest.mark.parametrize("arch", ["bert", "vit"])
def test_hugging_face_attention_heads_go_whole(arch):
    _transformers()
    torch.manual_seed(0)
    model, example = tiny_transformer(arch)
    outputs = [m for n, m in model.named_modules() if n.endswith(("attention.output.dense", "attention.o_proj"))]
    with torch.no_grad():
        for projection in outputs:
            projection.weight[:, :16] = 0  # heads 0 and 1 of 4 (head size 8) in every layer
    result = lit.prune(model, example, threshold=1e-6)
    assert result.params_before - result.params_after == len(outputs) * 16 * (3 * 33 + 32)  # q, k, v rows; o columns
    reloaded = lit.apply_plan(type(model)(model.config), result.plan.to_json())  # how docs/layer-kinds.md reloads it
    reloaded.load_state_dict(result.model.state_dict(), strict=True)
    with torch.no_grad():
        assert torch.allclose(result.model(**example)[0], model(**example)[0], atol=1e-5)
        assert torch.allclose(reloaded.eval()(**example)[0], model(**example)[0], atol=1e-5)


@pytest.mark.parametrize("cls, bidirectional", [(nn.LSTM, False), (nn.GRU, False), (nn.LSTM, True)])
def test_recurrent_units_go_when_neither_the_next_layer_nor_their_own_gates_read_them(cls, bidirectional):
    torch.manual_seed(0)
    model = plant_recurrent(Recurrent(cls, bidirectional).eval())  # units 0-3 unread; 4 and 5 read by the recurrence
    directions = 2 if bidirectional else 1
    x = torch.randn(2, 6, 8)
    result = lit.prune(model, x, threshold=1e-6)
    assert result.model.rnn.hidden_size == 12 and result.model.out.in_features == 12 * directions
    with torch.no_grad():
        assert torch.allclose(result.model(x), model(x), atol=1e-5)


@pytest.mark.parametrize("cls, bidirectional", [(nn.LSTM, False), (nn.GRU, True)])
def test_a_stacked_recurrent_unit_goes_when_no_layer_reads_it(cls, bidirectional):
    """Three layers share one hidden_size: unit j goes only when it is unread in every layer (the next layer's input
    columns, its own recurrent columns, the readers of the last layer). Units 0-3 are; unit 4 is still read by
    layer 1's input weights, so it stays."""
    torch.manual_seed(0)
    model = Recurrent(cls, bidirectional, num_layers=3).eval()
    directions = 2 if bidirectional else 1
    with torch.no_grad():
        for d in range(directions):
            model.out.weight[:, d * 16:d * 16 + 5] = 0
        for name, weight in model.rnn.named_parameters():
            if name.startswith("weight_hh"):
                weight[:, :5] = 0
            if name.startswith("weight_ih_l1") or name.startswith("weight_ih_l2"):
                for d in range(directions):
                    weight[:, d * 16:d * 16 + 4] = 0  # unit 4's column left: layer 1 and 2 read it
    x = torch.randn(2, 6, 8)
    result = lit.prune(model, x, threshold=1e-6)
    assert result.model.rnn.hidden_size == 12 and result.model.out.in_features == 12 * directions
    assert result.model.rnn.weight_ih_l1.shape[1] == 12 * directions
    with torch.no_grad():
        assert torch.allclose(result.model(x), model(x), atol=1e-5)


def test_a_recurrent_unit_read_through_the_final_state_is_kept():
    class FinalState(Recurrent):
        def forward(self, x):
            output, (state, _) = self.rnn(x)
            return self.out(output) + state[-1].unsqueeze(1).sum(-1, keepdim=True)

    torch.manual_seed(0)
    model = FinalState().eval()
    with torch.no_grad():
        model.out.weight[:, :4] = 0
        model.rnn.weight_hh_l0[:, :4] = 0
    result = lit.prune(model, torch.randn(2, 6, 8), threshold=1e-6)
    assert result.model.rnn.hidden_size == 16


@pytest.mark.parametrize("batch_first", [True, False])
def test_multihead_attention_heads_go_whole_and_the_module_runs_with_fewer(tmp_path, batch_first):
    """nn.MultiheadAttention (torchvision's ViT attention): a head whose output-projection columns are zero goes
    with its q, k and v rows; the module becomes a HeadsMultiheadAttention (fewer heads than embed_dim holds),
    computes what the original does at any sequence length, and survives torch.save / torch.load."""
    from lit.models.attention import HeadsMultiheadAttention

    torch.manual_seed(0)
    model = MultiheadAttentionNet(batch_first=batch_first).eval()
    with torch.no_grad():
        model.attn.out_proj.weight[:, 8:16] = 0  # head 1 of 4 contributes nothing
        model.attn.out_proj.weight[:, 20] = 0  # one column of head 2: a part of a head never goes
    x = torch.randn(2, 5, 32) if batch_first else torch.randn(5, 2, 32)
    result = lit.prune(model, x, threshold=1e-6)
    attn = result.model.attn
    assert type(attn) is HeadsMultiheadAttention and isinstance(attn, nn.MultiheadAttention)
    assert (attn.num_heads, attn.embed_dim, attn.in_proj_weight.shape, attn.out_proj.in_features) == (3, 32, (72, 32), 24)
    assert result.plan.removes_anything  # the heads are a group of the report (`lit prune` writes the pruned model)
    assert [g.width_after for g in result.plan.groups if "attn" in g.members] == [24]
    positions = 5 if batch_first else 2  # a Linear on (L, N, E) counts its dims after the first, as it does here
    head = 4 * positions * 32  # the out Linear's MACs are the same before and after
    assert (result.macs_before, result.macs_after) == (positions * 32 * (3 * 32 + 32) + head,
                                                        positions * 32 * (3 * 24 + 24) + head)
    again = lit.inspect(result.model, x, threshold=1e-6)  # the written module is one call, read as it was written
    assert [r.layer.name for r in again.reports][0] == "attn.out_proj"
    assert lit.prune(result.model, x, threshold=1e-6).params_after == result.params_after
    longer = torch.randn(2, 9, 32) if batch_first else torch.randn(9, 2, 32)
    torch.save(result.model, tmp_path / "pruned.pt")
    loaded = torch.load(tmp_path / "pruned.pt", weights_only=False)
    with torch.no_grad():
        assert torch.allclose(loaded(longer), model(longer), atol=1e-5)


def test_multihead_attention_read_for_its_weights_or_given_a_mask_is_kept_with_its_reason():
    class Reads(nn.Module):
        def __init__(self, masked):
            super().__init__()
            self.masked, self.attn = masked, nn.MultiheadAttention(32, 4, batch_first=True)
            self.register_buffer("causal", torch.ones(5, 5, dtype=torch.bool).triu(1))

        def forward(self, x):
            if self.masked:
                return self.attn(x, x, x, attn_mask=self.causal)[0]
            out, weights = self.attn(x, x, x)
            return out.sum(-1) + weights.sum(-1)

    x = torch.randn(2, 5, 32)
    for masked, why in ((False, "its attention weights are read"), (True, "masks")):
        torch.manual_seed(0)
        model = Reads(masked).eval()
        with torch.no_grad():
            model.attn.out_proj.weight[:, 8:16] = 0
        assert not lit.prune(model, x, threshold=1e-6).plan.removes_anything
        reasons = set(lit.explain(model, x).graph.frozen_classes().values())
        assert any(why in reason for reason in reasons), reasons
