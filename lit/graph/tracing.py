"""torch.fx tracing with shapes: the one graph the merger and the pruner both read."""
from __future__ import annotations

import contextlib
import io
import threading

import torch
import torch.nn.functional as F
from torch import fx, nn
from torch.fx.passes.shape_prop import ShapeProp

from lit.errors import LitError, first_line
from lit.families import CONVS, LAYER_FUNCTIONS
from lit.graph.example_tracer import ExampleTracer
from lit.inputs import ModelInputs, as_inputs
from lit.modes import attributes_restored

MAX_INPUT_ELEMENTS = 1 << 28  # 1 GiB of float32: past that an example input is a mistake, not a model


def require_shape(shape: tuple[int, ...] | None, source: str) -> tuple[int, ...]:
    """The example input's shape, checked before anything is allocated: positive whole sizes, a sane total."""
    if shape is None:
        raise LitError(f"{source} records no input shape; pass --input-shape, e.g. --input-shape 1,3,224,224")
    if isinstance(shape, list):
        raise LitError(f"--input-shape given {len(shape)} times: that is for an ONNX file of several inputs; give "
                       "a torch model its several inputs with --example")
    if not shape or any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in shape):
        raise LitError(f"input shape {list(shape)} of {source} must be positive whole sizes, e.g. 1,3,224,224")
    elements = 1
    for d in shape:
        elements *= d
    if elements > MAX_INPUT_ELEMENTS:
        raise LitError(f"input shape {list(shape)} of {source} is {elements:.2e} values ({elements * 4 / 2**30:.0f} GiB "
                       f"as float32); LIT takes at most {MAX_INPUT_ELEMENTS:.2e}: pass a smaller --input-shape")
    return tuple(shape)


def example_input(shape: tuple[int, ...] | None, source: str, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(*require_shape(shape, source), generator=generator)


# torch.fx's symbolic trace patches nn.Module.__call__ and __getattr__ for the whole process and keeps the
# patcher in a module global (torch.fx._symbolic_trace's CURRENT_PATCHER): two traces in two threads undo each
# other's patches ("CURRENT_PATCHER is None"). One trace at a time, then; other threads' forwards meanwhile pass
# through the tracer (ExampleTracer._passing_through).
_ONE_TRACE_AT_A_TIME = threading.RLock()


def _trace_graph(model: nn.Module, example: ModelInputs, leaf_types: tuple[type, ...],
                 max_leaves: int = 200) -> tuple[fx.GraphModule, dict[str, str], list]:
    """Trace; a submodule that cannot be traced becomes a leaf (kept whole), and tracing starts over.
    Only a model whose own forward() cannot be traced is refused."""
    untraced: dict[str, str] = {}
    for _ in range(max_leaves):
        tracer = ExampleTracer(example, set(untraced), leaf_types)
        with attributes_restored(model), _ONE_TRACE_AT_A_TIME:
            try:
                gm = fx.GraphModule(model, tracer.trace(model))
                reads = tracer.attribute_reads
                gm.meta[_READS] = {name: reads[id(m)] for name, m in model.named_modules() if id(m) in reads}
                return gm, untraced, list(tracer.inputs.values())
            except LitError:
                raise
            except Exception as exc:  # whatever a forward() raises under tracing
                if tracer.culprit is None or tracer.culprit in untraced:
                    raise LitError(f"cannot trace {type(model).__name__} with torch.fx ({first_line(exc)}); "
                                   "data-dependent control flow or untraceable Python in forward()") from exc
                untraced[tracer.culprit] = first_line(exc, 120)
    raise LitError(f"cannot trace {type(model).__name__} with torch.fx: more than {max_leaves} untraceable submodules")


# What a trace knows beside its graph, kept in the GraphModule's meta (fx's own place for it, which fx
# passes and copies carry along) and read only through source_model(), untraced_submodules() and attributes_read().
_SOURCE, _UNTRACED, _OUTPUT, _READS = "lit.source", "lit.untraced", "lit.example_output", "lit.attribute_reads"


def trace(model: nn.Module, example, leaf_types: tuple[type, ...] = ()) -> fx.GraphModule:
    """Symbolically trace ``model`` (torch.nn layers stay leaves, and so do the classes in ``leaf_types``
    and submodules that cannot be traced: ``untraced_submodules`` names them) and record every node's
    output shape. ``model`` is run once on ``example`` (a tensor, a tuple of positional inputs or a dict of
    keyword inputs: ``lit.inputs``), in its own mode: call it in eval mode."""
    example = as_inputs(example)
    module, untraced, graph_inputs = _trace_graph(model, example, tuple(leaf_types))
    module.meta[_SOURCE] = model
    module.meta[_UNTRACED] = untraced
    try:
        with torch.no_grad(), contextlib.redirect_stderr(io.StringIO()):  # ShapeProp prints a traceback itself
            module.meta[_OUTPUT] = ShapeProp(module).propagate(*graph_inputs)
    except Exception as exc:  # the user's forward() may raise anything
        raise LitError(input_mismatch(module, example) or
                       f"the model does not run on an input of shape {example.describe()} "
                       f"({first_line(_root_cause(exc))}); pass the right --input-shape") from exc
    return module


def _root_cause(exc: BaseException) -> BaseException:
    """ShapeProp wraps the forward's error in its own, whose text is a node dump: the forward's is the one to say."""
    while exc.__cause__ is not None:
        exc = exc.__cause__
    return exc


def input_mismatch(gm: fx.GraphModule, example: ModelInputs) -> str | None:
    """What the model's first layer expects and the example does not give, in one line (None if it fits):
    "the model's first Conv2d (stem.conv) expects 2 input channels; the input shape (1, 3, 64, 64) gives 3"."""
    first = next((n for n in gm.graph.nodes if n.op == "call_module"
                  and isinstance(gm.get_submodule(n.target), (*CONVS, nn.Linear))), None)
    if not example.single or first is None or not first.args or getattr(first.args[0], "op", None) != "placeholder":
        return None
    layer = gm.get_submodule(first.target)
    shape, kind = tuple(example.first.shape), f"the model's first {type(layer).__name__} ({first.target})"
    if isinstance(layer, nn.Linear):
        return None if shape[-1] == layer.in_features else (
            f"{kind} expects {layer.in_features} input features in the last dim; the input shape {shape} gives {shape[-1]}")
    dims = layer.weight.dim()  # (N, C, *spatial) for a conv of dims - 2 spatial dims
    if len(shape) != dims:
        return f"{kind} expects inputs of {dims} dims (N, C, {', '.join('HWD'[:dims - 2])}); the input shape {shape} has {len(shape)}"
    if shape[1] != layer.in_channels:
        return f"{kind} expects {layer.in_channels} input channels; the input shape {shape} gives {shape[1]}"
    return None


def example_output(gm: fx.GraphModule):
    """What the traced model computed on the example while its shapes were recorded (None for a graph LIT did
    not trace): a check of the trace against a reference needs no second run."""
    return gm.meta.get(_OUTPUT)


def source_model(gm: fx.GraphModule) -> nn.Module:
    """The model ``gm`` was traced from (``gm`` itself for a graph LIT did not trace). Its submodules have
    their own classes; in ``gm`` a module read only through its tensors (a BatchNorm applied with
    F.batch_norm) is a plain Module holding them."""
    return gm.meta.get(_SOURCE, gm)


def attributes_read(gm: fx.GraphModule, name: str) -> set[str]:
    """The public int attributes the forward() of module ``name`` read while it was traced (ExampleTracer)."""
    return set(gm.meta.get(_READS, {}).get(name, ()))


def untraced_submodules(gm: fx.GraphModule) -> dict[str, str]:
    """The submodules tracing could not enter, kept whole as leaves: name -> why."""
    return dict(gm.meta.get(_UNTRACED, {}))


def source_module(gm: fx.GraphModule, name: str) -> nn.Module:
    """The model's own submodule ``name`` (with its class), not GraphModule's attribute holder."""
    return source_model(gm).get_submodule(name)


def param_owner(gm: fx.GraphModule, params: list, names: tuple[str, ...], kind: tuple[type, ...]) -> str | None:
    """The module (of one of ``kind``) whose own tensors ``params`` are: get_attr nodes named
    ``<owner>.<name>`` in order (None entries skipped). None if they are anything else."""
    owner = None
    for value, expected in zip(params, names):
        if value is None:
            continue
        if not isinstance(value, fx.Node) or value.op != "get_attr":
            return None
        module_name, _, attr = value.target.rpartition(".")
        if attr != expected or owner not in (None, module_name):
            return None
        owner = module_name
    if owner is None or not isinstance(source_module(gm, owner), kind):
        return None
    return owner


def node_arg(node: fx.Node, index: int, name: str, default=None):
    """A call's argument by position or keyword."""
    if len(node.args) > index:
        return node.args[index]
    return node.kwargs.get(name, default)


BN_TENSORS = ("running_mean", "running_var", "weight", "bias")


def batch_norm_owner(gm: fx.GraphModule, node: fx.Node) -> str | None:
    """The BatchNorm module a node applies: a call of it, or F.batch_norm on its own tensors."""
    if node.op == "call_module":
        module = gm.get_submodule(node.target)
        return node.target if isinstance(module, nn.modules.batchnorm._BatchNorm) else None
    if node.op == "call_function" and node.target is F.batch_norm:
        params = [node_arg(node, i + 1, n) for i, n in enumerate(BN_TENSORS)]
        return param_owner(gm, params, BN_TENSORS, (nn.modules.batchnorm._BatchNorm,))
    return None


def layer_owner(gm: fx.GraphModule, node: fx.Node) -> str | None:
    """The conv/linear module a node applies: a call of it, or F.conv*/F.linear on its own weight and bias."""
    from lit.formats.weighted_layers import module_layout

    if node.op == "call_module":
        return node.target if module_layout(gm.get_submodule(node.target)) is not None else None
    if node.op == "call_function" and node.target in LAYER_FUNCTIONS:
        params = [node_arg(node, 1, "weight"), node_arg(node, 2, "bias")]
        if params[0] is None:
            return None
        return param_owner(gm, params, ("weight", "bias"), (LAYER_FUNCTIONS[node.target],))
    return None


def output_shape(node: fx.Node) -> tuple[int, ...] | None:
    meta = node.meta.get("tensor_meta")
    return tuple(meta.shape) if meta is not None and hasattr(meta, "shape") else None


def compute_nodes(module: fx.GraphModule) -> list[fx.Node]:
    """The graph's operations, as a deployment engine would count layers (Identity modules excluded)."""
    skipped = {"placeholder", "output", "get_attr"}
    found = []
    for node in module.graph.nodes:
        if node.op in skipped:
            continue
        if node.op == "call_module" and isinstance(module.get_submodule(node.target), nn.Identity):
            continue
        if node.op == "call_function" and getattr(node.target, "__name__", "") in ("getattr", "getitem", "size"):
            continue
        if node.op == "call_method" and node.target in ("size", "dim"):
            continue
        found.append(node)
    return found
