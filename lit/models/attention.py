"""nn.MultiheadAttention with fewer heads than its ``embed_dim`` holds: what LIT writes where a prune removes heads
(issue 39). torch's module ties the heads' total width to its input width (``head_dim = embed_dim // num_heads``),
so a pruned one is this subclass: the same tensors and attributes (``embed_dim``, the input and output width, and
``head_dim`` stay; ``num_heads`` is the kept count; ``in_proj_weight`` holds each kept head's q, k and v rows,
``out_proj`` reads ``num_heads * head_dim`` columns), computed the way torch computes attention (scaled by
``head_dim ** -0.5``, softmax, dropout in training). It is still an ``nn.MultiheadAttention`` to ``isinstance``;
a model holding one loads with ``lit`` installed. The attention weights are not returned (None): LIT removes
heads only where the model reads the attention output alone.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class HeadsMultiheadAttention(nn.MultiheadAttention):
    """An ``nn.MultiheadAttention`` whose ``num_heads * head_dim`` is less than its ``embed_dim``."""

    def forward(self, query, key, value, key_padding_mask=None, need_weights=True, attn_mask=None,
                average_attn_weights=True, is_causal=False):
        if query.dim() == 2:  # unbatched (L, E): a batch of one where this module keeps its batch
            at = 0 if self.batch_first else 1
            out, _ = self.forward(query.unsqueeze(at), key.unsqueeze(at), value.unsqueeze(at),
                                  None if key_padding_mask is None else key_padding_mask.unsqueeze(0),
                                  need_weights, attn_mask, average_attn_weights, is_causal)
            return out.squeeze(at), None
        if not self.batch_first:  # (L, N, E) -> (N, L, E)
            query, key, value = (t.transpose(0, 1) for t in (query, key, value))
        batch, width = query.shape[0], self.num_heads * self.head_dim
        weights = self.in_proj_weight.split(width)
        biases = self.in_proj_bias.split(width) if self.in_proj_bias is not None else (None, None, None)
        q, k, v = (F.linear(t, w, b).view(batch, t.shape[1], self.num_heads, self.head_dim).transpose(1, 2)
                   for t, w, b in zip((query, key, value), weights, biases))
        mask = _additive_mask(attn_mask, key_padding_mask, q.dtype, batch, k.shape[2])
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0,
                                             is_causal=is_causal and mask is None)
        out = self.out_proj(out.transpose(1, 2).reshape(batch, -1, width))
        return (out if self.batch_first else out.transpose(0, 1)), None


def _additive_mask(attn_mask, key_padding_mask, dtype, batch: int, keys: int):
    """torch's masks (True or -inf: not attended) as one additive mask broadcast over the heads; a mask given
    per head ((N * heads, L, S)) would no longer fit the kept heads: refused."""
    mask = None
    if attn_mask is not None:
        if attn_mask.dim() != 2:
            raise ValueError("a pruned nn.MultiheadAttention takes a 2-D attn_mask (one for every head)")
        mask = torch.zeros(attn_mask.shape, dtype=dtype, device=attn_mask.device).masked_fill(attn_mask, float("-inf")) \
            if attn_mask.dtype == torch.bool else attn_mask.to(dtype)
    if key_padding_mask is not None:
        padding = key_padding_mask.view(batch, 1, 1, keys)
        padding = torch.zeros(padding.shape, dtype=dtype, device=padding.device).masked_fill(padding, float("-inf")) \
            if padding.dtype == torch.bool else padding.to(dtype)
        mask = padding if mask is None else mask + padding
    return mask
