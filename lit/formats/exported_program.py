"""torch.export's ExportedProgram files (``.pt2``, ``torch.export.save``): read as a torch.fx GraphModule LIT
prunes like any model, written back with ``torch.export.export`` + ``torch.export.save``.

An ExportedProgram's graph calls ATen operators (``torch.ops.aten.conv2d.default``) on parameters kept in
plain submodules named like the original's (``layer1.0.conv1.weight``). ``as_modules`` turns it back into a
model LIT reads like any other, in two rewrites:
- a convolution, linear or batch norm call whose tensors are all the parameters and buffers of one
  submodule, read by that call alone, becomes a call of a real ``nn.Conv2d`` / ``nn.Linear`` /
  ``nn.BatchNorm2d`` (...) holding those tensors, under the same name (``LAYER_TWINS``);
- every other ATen call with a ``torch.nn.functional`` / ``torch`` twin calls the twin (``ATEN_TWINS``:
  the overload and the argument order its twin takes), so the rules LIT has for functional code apply.
Every other ATen call stays as it is and, having no rule, keeps its channels. Both rewrites are exact:
each twin is the operator the ATen overload implements.
"""
from __future__ import annotations

import copy
import io
import operator
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import fx, nn

from lit.errors import LitError, first_line

aten = torch.ops.aten


def _same(target):
    return lambda args, kwargs: (target, args, kwargs)


def _batch_norm(args, kwargs):
    x, weight, bias, mean, var, training, momentum, eps = (list(args) + [None] * 9)[:8]
    return F.batch_norm, (x, mean, var, weight, bias, bool(training), momentum, eps), {}


def _convolution(args, kwargs):
    x, weight, bias, stride, padding, dilation, transposed, output_padding, groups = args
    dims = len(stride)
    if transposed:
        twin = (F.conv_transpose1d, F.conv_transpose2d, F.conv_transpose3d)[dims - 1]
        return twin, (x, weight, bias, stride, padding, output_padding, groups, dilation), {}
    return (F.conv1d, F.conv2d, F.conv3d)[dims - 1], (x, weight, bias, stride, padding, dilation, groups), {}


def _binary(target):
    def twin(args, kwargs):
        return None if kwargs.get("alpha", 1) != 1 else (target, args, {})  # a scaled operand has no twin
    return twin


ATEN_TWINS = {
    aten.conv1d.default: _same(F.conv1d), aten.conv2d.default: _same(F.conv2d), aten.conv3d.default: _same(F.conv3d),
    aten.conv_transpose2d.input: _same(F.conv_transpose2d), aten.convolution.default: _convolution,
    aten.linear.default: _same(F.linear), aten.batch_norm.default: _batch_norm,
    aten.relu.default: _same(F.relu), aten.relu_.default: _same(F.relu), aten.silu.default: _same(F.silu),
    aten.silu_.default: _same(F.silu), aten.hardtanh.default: _same(F.hardtanh), aten.hardtanh_.default: _same(F.hardtanh),
    aten.hardswish.default: _same(F.hardswish), aten.gelu.default: _same(F.gelu), aten.sigmoid.default: _same(torch.sigmoid),
    aten.tanh.default: _same(torch.tanh), aten.leaky_relu.default: _same(F.leaky_relu),
    aten.add.Tensor: _binary(operator.add), aten.sub.Tensor: _binary(operator.sub), aten.mul.Tensor: _same(operator.mul),
    # in-place forms (``out += identity``): their twin is the pure op, used only where nothing else reads the
    # overwritten input (``_mutates_unread``), so no reader could have seen the change
    aten.add_.Tensor: _binary(operator.add), aten.sub_.Tensor: _binary(operator.sub), aten.mul_.Tensor: _same(operator.mul),
    aten.dropout_.default: _same(F.dropout), aten.sigmoid_.default: _same(torch.sigmoid),
    aten.hardswish_.default: _same(F.hardswish),
    aten.div.Tensor: _same(operator.truediv), aten.cat.default: _same(torch.cat), aten.flatten.using_ints: _same(torch.flatten),
    aten.max_pool2d.default: _same(F.max_pool2d), aten.avg_pool2d.default: _same(F.avg_pool2d),
    aten.adaptive_avg_pool2d.default: _same(F.adaptive_avg_pool2d), aten.mean.dim: _same(torch.mean),
    aten.dropout.default: _same(F.dropout), aten.clone.default: _same(torch.clone),
}


def _owner(gm: fx.GraphModule, nodes) -> str | None:
    """The one submodule whose every parameter and buffer the get_attr ``nodes`` read, each read once."""
    targets = [n.target for n in nodes if n is not None]
    if any(not isinstance(n, fx.Node) or n.op != "get_attr" or len(n.users) != 1 for n in nodes if n is not None):
        return None
    owners = {t.rpartition(".")[0] for t in targets}
    if len(owners) != 1 or "" in owners:
        return None
    owner = owners.pop()
    own = {f"{owner}.{k}" for k, _ in gm.get_submodule(owner).named_parameters(recurse=False)}
    own |= {f"{owner}.{k}" for k, _ in gm.get_submodule(owner).named_buffers(recurse=False)
            if not k.endswith("num_batches_tracked")}
    return owner if own == set(targets) and not list(gm.get_submodule(owner).children()) else None


def _rank(node) -> int | None:
    value = node.meta.get("val") if isinstance(node, fx.Node) else None
    return value.dim() if isinstance(value, torch.Tensor) else None


def _with_defaults(args, defaults: tuple) -> list:
    """The overload's positional arguments, the ones the call leaves out at their schema defaults."""
    return list(args)[:len(defaults)] + list(defaults[len(args):])


def _conv_layer(args, rank):
    x, weight, bias, stride, padding, dilation, groups = _with_defaults(args, (None, None, None, 1, 0, 1, 1))
    dims = weight.dim() - 2
    if isinstance(padding, str) or dims not in (1, 2, 3):
        return None
    layer = (nn.Conv1d, nn.Conv2d, nn.Conv3d)[dims - 1](weight.shape[1] * groups, weight.shape[0], weight.shape[2:],
                                                        stride, padding, dilation, groups, bias=bias is not None)
    return layer, {"weight": weight, "bias": bias}


def _linear_layer(args, rank):
    x, weight, bias = _with_defaults(args, (None, None, None))
    return nn.Linear(weight.shape[1], weight.shape[0], bias=bias is not None), {"weight": weight, "bias": bias}


def _batch_norm_layer(args, rank):
    x, weight, bias, mean, var, training, momentum, eps = (list(args) + [None] * 9)[:8]
    if training or rank not in (2, 3, 4, 5) or mean is None:
        return None
    layer = (nn.BatchNorm1d, nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)[rank - 2](
        mean.shape[0], eps=eps, momentum=momentum, affine=weight is not None)
    return layer, {"weight": weight, "bias": bias, "running_mean": mean, "running_var": var}


LAYER_TWINS = {aten.conv1d.default: (_conv_layer, (1, 2)), aten.conv2d.default: (_conv_layer, (1, 2)),
               aten.conv3d.default: (_conv_layer, (1, 2)), aten.linear.default: (_linear_layer, (1, 2)),
               aten.batch_norm.default: (_batch_norm_layer, (1, 2, 3, 4))}


def _as_layer(gm: fx.GraphModule, node: fx.Node) -> bool:
    """Rewrite ``node`` into a call of a real layer module holding its owner's tensors; False when it is not one."""
    build, positions = LAYER_TWINS[node.target]
    tensor_nodes = [node.args[k] if k < len(node.args) else None for k in positions]
    owner = _owner(gm, tensor_nodes)
    if owner is None or node.kwargs:
        return False
    parameters = dict(gm.named_parameters())
    values = [None if t is None else parameters[t.target] if t.target in parameters else gm.get_buffer(t.target)
              for t in tensor_nodes]
    args = list(node.args) + [None] * (max(positions) + 1 - len(node.args))
    for k, value in zip(positions, values):
        args[k] = value
    made = build(args, _rank(node.args[0]))
    if made is None:
        return False
    layer, tensors = made
    for name, value in tensors.items():
        if value is not None:
            if isinstance(value, nn.Parameter):
                setattr(layer, name, value)
            else:
                getattr(layer, name).copy_(value)
    *path, last = owner.split(".")
    gm.get_submodule(".".join(path)).add_module(last, layer.eval()) if path else gm.add_module(last, layer.eval())
    node.op, node.target, node.args, node.kwargs = "call_module", owner, (node.args[0],), {}
    for t in tensor_nodes:
        if t is not None:
            gm.graph.erase_node(t)
    return True


def _mutates_unread(node: fx.Node) -> bool:
    """False for an in-place overload (``add_``) whose overwritten first input another node also reads."""
    name = node.target._schema.name if hasattr(node.target, "_schema") else ""
    first = node.args[0] if node.args else None
    return not name.endswith("_") or (isinstance(first, fx.Node) and len(first.users) == 1)


def as_modules(module: nn.Module) -> fx.GraphModule:
    """An ExportedProgram's module as a plain fx.GraphModule (eval() and deepcopy work on it) with real layer
    modules and functional twins (see the module docstring); the export's input guard (a call_module of
    ``_guards_fn``) is dropped: LIT runs the model at one input shape, and the written file is exported again."""
    gm = fx.GraphModule(module, copy.deepcopy(module.graph))  # the copy keeps the graph's pytree in/out code
    for node in list(gm.graph.nodes):
        if node.op == "call_module" and not node.users and "guard" in str(node.target):
            gm.graph.erase_node(node)
        elif node.op == "call_function" and node.target in LAYER_TWINS and _as_layer(gm, node):
            continue
        elif node.op == "call_function" and node.target in ATEN_TWINS and _mutates_unread(node):
            twin = ATEN_TWINS[node.target](tuple(node.args), dict(node.kwargs))
            if twin is not None:
                node.target, node.args, node.kwargs = twin
    for name in [n for n, _ in gm.named_children() if "guard" in n]:
        delattr(gm, name)
    gm.graph.lint()
    gm.recompile()
    return gm.eval()


def load_exported_program(path: Path):
    """The file's model (``as_modules``) and its example input shape (the export's first input)."""
    try:
        program = torch.export.load(str(path))
    except Exception as exc:  # torch.export.load raises many types for a damaged or foreign archive
        raise LitError(f"{path}: not a readable torch.export file ({first_line(exc)})") from exc
    shapes = [tuple(int(d) for d in spec.meta["val"].shape) for spec in program.graph.nodes
              if spec.op == "placeholder" and spec.name in _user_inputs(program) and "val" in spec.meta
              and all(isinstance(d, int) for d in spec.meta["val"].shape)]
    return as_modules(program.module()), shapes[0] if shapes else None


def _user_inputs(program) -> set[str]:
    return {spec.arg.name for spec in program.graph_signature.input_specs if spec.kind.name == "USER_INPUT"}


def save_exported_program(model: nn.Module, example, write) -> None:
    """Export ``model`` at ``example`` (a tensor, tuple or dict: ``lit.inputs``) and hand ``write`` a
    function that saves the program to a path."""
    from lit.inputs import as_inputs

    example = as_inputs(example)
    try:
        program = torch.export.export(model, example.args, kwargs=example.kwargs)
    except Exception as exc:  # torch.export raises its own error types for what it cannot export
        raise LitError(f"torch.export cannot export the pruned model ({first_line(exc)})") from exc
    buffer = io.BytesIO()  # torch.export.save wants a name ending in .pt2; the atomic writer's temporary has none
    torch.export.save(program, buffer)
    write(lambda tmp: tmp.write_bytes(buffer.getvalue()))
