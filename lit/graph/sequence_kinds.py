"""The layer kinds of sequence models (``lit.graph.kinds`` registers them): ``recurrent`` (nn.LSTM / nn.GRU, stacked
and bidirectional too) and ``multihead`` (nn.MultiheadAttention's q, k, v projections, heads removed whole)."""
from __future__ import annotations

import torch

from lit.graph.kind_base import ChannelEntries, LayerKind, _long, _parameter
from lit.significance import patch_activation


class Recurrent(LayerKind):
    """nn.LSTM / nn.GRU (any layer count, either direction count, no projection). Positions: inputs are the
    ``input_size`` features, then each direction's hidden units (what the recurrent weights, and every layer
    after the first, read); outputs are each direction's hidden units. One position is unit j of its direction
    in *every* layer (a module has one ``hidden_size``), so a unit goes only when no layer reads it: the next
    layer's input columns, its own recurrent columns, and the module's readers for the last layer. Every
    direction keeps the same count (the channel graph says so)."""

    name = "recurrent"
    reads_channels = True
    conv_or_linear = False

    @staticmethod
    def _directions(module) -> list[str]:
        return ["", "_reverse"] if module.bidirectional else [""]

    @staticmethod
    def _gates(module) -> int:
        return module.weight_ih_l0.shape[0] // module.hidden_size

    def widths(self, module):
        hidden = module.hidden_size * len(self._directions(module))
        return module.input_size + hidden, hidden

    def _combined(self, module) -> torch.Tensor:
        """|weight| of every gate row (layer-major, then direction) against every input position: layer 0's input
        weights read the features, a later layer's read the units of every direction, the recurrent weights
        their own direction's units. Magnitudes, so two weights on one position (a later layer's input and
        recurrent columns of the same unit) never cancel."""
        size, directions = module.hidden_size, self._directions(module)
        blocks = []
        for layer in range(module.num_layers):
            for d, suffix in enumerate(directions):
                ih = getattr(module, f"weight_ih_l{layer}{suffix}").detach().abs()
                hh = getattr(module, f"weight_hh_l{layer}{suffix}").detach().abs()
                row = torch.zeros(ih.shape[0], module.input_size + size * len(directions))
                if layer == 0:
                    row[:, :module.input_size] = ih
                else:
                    row[:, module.input_size:] = ih
                own = module.input_size + d * size
                row[:, own:own + size] += hh
                blocks.append(row)
        return torch.cat(blocks)

    def slice(self, module, rows, cols):
        size, directions, gates = module.hidden_size, self._directions(module), self._gates(module)
        features = [c for c in cols if c < module.input_size]
        for layer in range(module.num_layers):
            for d, suffix in enumerate(directions):
                units = [r - d * size for r in rows if d * size <= r < (d + 1) * size]
                gate_rows = [g * size + u for g in range(gates) for u in units]
                for kind in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
                    tensor = getattr(module, f"{kind}_l{layer}{suffix}", None)
                    if tensor is None:
                        continue
                    index = [(0, gate_rows)]
                    if kind == "weight_ih":
                        index.append((1, features if layer == 0 else rows))  # a later layer reads every kept unit
                    elif kind == "weight_hh":
                        index.append((1, units))
                    setattr(module, f"{kind}_l{layer}{suffix}", _parameter(tensor, *index))
        module.hidden_size = len(rows) // len(directions)
        module.input_size = len(features)
        module._init_flat_weights()  # the parameter list the RNN kernel reads

    def zero_inputs(self, module, positions):
        size, directions = module.hidden_size, self._directions(module)
        features = [p for p in positions if p < module.input_size]
        units = [p - module.input_size for p in positions if p >= module.input_size]  # (direction, unit) positions
        with torch.no_grad():
            for layer in range(module.num_layers):
                for d, suffix in enumerate(directions):
                    ih = getattr(module, f"weight_ih_l{layer}{suffix}")
                    ih.index_fill_(1, _long(features if layer == 0 else units), 0.0)
                    own = [u - d * size for u in units if d * size <= u < (d + 1) * size]
                    getattr(module, f"weight_hh_l{layer}{suffix}").index_fill_(1, _long(own), 0.0)

    def patches(self, module):
        """A.4 per (unit, input position): the unit's gate rows in every layer are its patch, as a kernel is a
        filter's."""
        directions, gates, size = len(self._directions(module)), self._gates(module), module.hidden_size
        combined = self._combined(module)  # (layers * directions * gates * size, inputs)
        per_unit = combined.reshape(module.num_layers, directions, gates, size, -1).permute(1, 3, 4, 0, 2)
        return patch_activation(per_unit.reshape(directions * size, combined.shape[1], -1), "conv", 1)[0]

    def entries(self, module, producers):
        return []  # several tensors per position: sparsity training does not drive recurrent units


class MultiheadHeads(LayerKind):
    """nn.MultiheadAttention's packed q, k and v projections: its inputs are the ``embed_dim`` features (never
    removed: the rule keeps them), its outputs the heads' units, one position per unit of q (and the same unit of
    k and v), a head's units one class (the rule ties them). A removed head's q, k and v rows go, ``num_heads``
    follows and the module becomes ``lit.models.attention.HeadsMultiheadAttention`` (fewer heads than its
    ``embed_dim`` holds). The output projection is a dense layer of its own (``<module>.out_proj``)."""

    name = "multihead"
    conv_or_linear = False

    def widths(self, module):
        return module.embed_dim, module.in_proj_weight.shape[0] // 3

    def slice(self, module, rows, cols):
        from lit.models.attention import HeadsMultiheadAttention

        width = module.in_proj_weight.shape[0] // 3
        index = [block * width + r for block in range(3) for r in rows]
        module.in_proj_weight = _parameter(module.in_proj_weight, (0, index))
        if module.in_proj_bias is not None:
            module.in_proj_bias = _parameter(module.in_proj_bias, (0, index))
        module.num_heads = len(rows) // module.head_dim
        module.__class__ = HeadsMultiheadAttention

    def kept_share(self, kept_in, kept_out):
        return kept_out

    def entries(self, module, producers):
        if not producers:
            return []
        width = module.in_proj_weight.shape[0] // 3
        tensors = [module.in_proj_weight] + ([module.in_proj_bias] if module.in_proj_bias is not None else [])
        return [ChannelEntries(t[block * width:(block + 1) * width], 0, "out") for t in tensors for block in range(3)]
