"""Small random networks from the op vocabulary the channel graph knows (and some it deliberately
does not), for the pruner's property-based self-check test.

A network is a program: a list of steps, each reading earlier values by index and appending one
value. Spatial size stays SIZE x SIZE so that any two values with equal channels can be added.
"""
from __future__ import annotations

import random

import torch
import torch.nn.functional as F
from torch import nn

SIZE = 8
KINDS = ("conv", "conv", "conv", "conv", "conv", "bn", "bn", "act", "act", "add", "cat", "gconv", "dwconv", "bn", "act", "add", "mul", "cat", "split", "chunk",
         "pool_up", "avgpool", "permute_linear", "layernorm_cl", "groupnorm", "clamp", "clamp_method",
         "clamp_broadcast", "se", "channel_max", "softmax", "reshape", "scale_param", "transposed", "maximum")


class RandomNet(nn.Module):
    def __init__(self, steps: list[tuple], layers: nn.ModuleDict, params: nn.ParameterDict, outputs: list[int],
                 as_dict: bool):
        super().__init__()
        self.steps, self.layers, self.params, self.outputs, self.as_dict = steps, layers, params, outputs, as_dict

    def forward(self, x):
        values = [x]
        for kind, name, args in self.steps:
            values.append(self.apply_step(kind, name, args, values))
        if self.as_dict:
            return {f"head{i}": self.layers[f"head{i}"](values[v]) for i, v in enumerate(self.outputs)}
        return self.layers["head0"](values[self.outputs[0]])

    def apply_step(self, kind, name, args, values):
        v = values[args[0]]
        layer = self.layers[name] if name in self.layers else None
        if kind in ("conv", "gconv", "dwconv", "bn", "avgpool", "groupnorm", "transposed"):
            return layer(v)
        if kind == "act":
            return [F.relu, torch.sigmoid, F.gelu, F.silu][args[1]](v)
        if kind == "add":
            return v + values[args[1]]
        if kind == "mul":
            return v * values[args[1]]
        if kind == "maximum":
            return torch.maximum(v, values[args[1]])
        if kind == "cat":
            return torch.cat([v, values[args[1]]], dim=1)
        if kind == "split":
            return torch.split(v, [args[1], v.shape[1] - args[1]], dim=1)[0]
        if kind == "chunk":
            return v.chunk(2, dim=1)[1]
        if kind == "pool_up":
            return F.interpolate(F.max_pool2d(v, 2), scale_factor=2.0, mode="nearest")
        if kind in ("permute_linear", "layernorm_cl"):
            return layer(v.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        if kind == "clamp":
            return torch.clamp(v, min=values[args[1]])
        if kind == "clamp_method":
            return v.clamp(None, values[args[1]])
        if kind == "clamp_broadcast":
            return torch.clamp(v, values[args[1]][:, :1])
        if kind == "se":
            return v * torch.sigmoid(v.mean((2, 3), keepdim=True))
        if kind == "channel_max":
            return v * v.amax(1, keepdim=True)
        if kind == "softmax":
            return F.softmax(v, dim=1)
        if kind == "reshape":
            return v.reshape(v.shape[0], v.shape[1] // 2, -1).reshape(v.shape)
        if kind == "scale_param":
            return v * self.params[name]
        raise ValueError(kind)


def build(seed: int, length: int) -> RandomNet:
    """A random network, with dead and nearly dead input columns planted in its dense layers."""
    rng = random.Random(seed)
    torch.manual_seed(seed)
    channels = [3]
    steps, layers, params = [], nn.ModuleDict(), nn.ParameterDict()
    for index in range(length):
        kind, name = rng.choice(KINDS), f"s{index}"
        i = rng.randrange(len(channels)) if rng.random() < 0.3 else len(channels) - 1
        c = channels[i]
        same = [j for j, cj in enumerate(channels) if cj == c]
        if kind == "conv":
            out, k = rng.choice([4, 6, 8, 12]), rng.choice([1, 3])
            layers[name] = nn.Conv2d(c, out, k, padding=k // 2)
            steps.append((kind, name, (i,)))
        elif kind == "gconv" and c % 2 == 0:
            layers[name] = nn.Conv2d(c, 2 * c, 3, padding=1, groups=2)
            steps.append((kind, name, (i,))), channels.append(2 * c)
            continue
        elif kind == "dwconv":
            layers[name] = nn.Conv2d(c, c, 3, padding=1, groups=c)
            steps.append((kind, name, (i,)))
            out = c
        elif kind == "transposed":
            out = rng.choice([4, 8])
            layers[name] = nn.ConvTranspose2d(c, out, 3, padding=1)
            steps.append((kind, name, (i,)))
        elif kind == "bn":
            bn = nn.BatchNorm2d(c)
            bn.running_mean.normal_(0, 0.3), bn.running_var.uniform_(0.5, 1.5), bn.bias.data.normal_(0, 0.3)
            layers[name] = bn
            steps.append((kind, name, (i,)))
            out = c
        elif kind == "avgpool":
            layers[name] = nn.AvgPool2d(3, 1, 1)
            steps.append((kind, name, (i,)))
            out = c
        elif kind == "groupnorm":
            layers[name] = nn.GroupNorm(1, c)
            steps.append((kind, name, (i,)))
            out = c
        elif kind == "permute_linear":
            out = rng.choice([4, 8])
            layers[name] = nn.Linear(c, out)
            steps.append((kind, name, (i,)))
        elif kind == "layernorm_cl":
            layers[name] = nn.LayerNorm(c)
            steps.append((kind, name, (i,)))
            out = c
        elif kind == "act":
            steps.append((kind, name, (i, rng.randrange(4))))
            out = c
        elif kind in ("add", "mul", "maximum", "clamp", "clamp_method") and len(same) > 1:
            steps.append((kind, name, (i, rng.choice([j for j in same if j != i]))))
            out = c
        elif kind == "clamp_broadcast":
            steps.append((kind, name, (i, rng.randrange(len(channels)))))
            out = c
        elif kind == "cat":
            j = rng.randrange(len(channels))
            steps.append((kind, name, (i, j)))
            out = c + channels[j]
        elif kind == "split" and c >= 2:
            a = rng.randrange(1, c)
            steps.append((kind, name, (i, a)))
            out = a
        elif kind == "chunk" and c % 2 == 0:
            steps.append((kind, name, (i,)))
            out = c // 2
        elif kind == "reshape" and c % 2 == 0:
            steps.append((kind, name, (i,)))
            out = c
        elif kind == "scale_param":
            params[name] = nn.Parameter(torch.rand(c, 1, 1) + 0.5)
            steps.append((kind, name, (i,)))
            out = c
        elif kind in ("pool_up", "se", "channel_max", "softmax"):
            steps.append((kind, name, (i,)))
            out = c
        else:
            continue
        channels.append(out)
    outputs = [len(channels) - 1]
    as_dict = rng.random() < 0.3
    if as_dict:
        outputs.append(rng.randrange(1, len(channels)) if len(channels) > 1 else 0)
    for h, v in enumerate(outputs):
        layers[f"head{h}"] = nn.Conv2d(channels[v], 4, 1)
    model = RandomNet(steps, layers, params, outputs, as_dict).eval()
    plant_dead_columns(model, rng)
    return model


def plant_dead_columns(model: nn.Module, rng: random.Random) -> None:
    """Zero some input columns of every dense layer, and shrink others to 1e-3 of their size."""
    with torch.no_grad():
        for module in model.modules():
            if not isinstance(module, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
                continue
            columns = module.weight.shape[0] if isinstance(module, nn.ConvTranspose2d) else module.weight.shape[1]
            for col in range(columns):
                roll = rng.random()
                factor = 0.0 if roll < 0.3 else 1e-3 if roll < 0.4 else None
                if factor is None:
                    continue
                if isinstance(module, nn.ConvTranspose2d):
                    module.weight[col] *= factor
                else:
                    module.weight[:, col] *= factor


def example(seed: int = 0) -> torch.Tensor:
    return torch.randn(2, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(seed))
