"""What each `lit` subcommand does, given its parsed arguments (the parser and the exit codes are in
``lit.cli``). Each returns the exit code; failures are raised as LitError, CheckFailed or LitBug."""
from __future__ import annotations

import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lit import units
from lit.errors import CheckFailed, LitError, first_line


def _load(args):
    """Load MODEL; with --arch, the user's code builds the model and the file fills it."""
    from lit.formats.registry import load

    loaded = load(args.model, args.trust_pickle)
    if getattr(args, "arch", None):
        from lit.formats.user_code import attach_architecture

        return attach_architecture(loaded, args.arch, args.arch_kwargs, args.arch_plan)
    if getattr(args, "arch_plan", None) or getattr(args, "arch_kwargs", None):
        raise LitError("--arch-plan and --arch-kwargs go with --arch MODULE:CALLABLE")
    return loaded


def _open_module(args, command: str, loaded=None, need_example: bool = True):
    """Load MODEL (unless ``loaded``), insist on an architecture, refuse NaN/Inf weights, make the example input."""
    from lit.formats.loaded import refuse_nonfinite, require_module

    loaded = loaded or _load(args)
    module = require_module(loaded, command)
    if not getattr(args, "allow_nonfinite", False):
        refuse_nonfinite(module, args.model)
    example, shape = _example(args, loaded) if need_example else (None, args.input_shape or loaded.input_shape)
    return loaded, module, example, shape


def _example(args, loaded):
    """The example input and the shape a written checkpoint records: ``--example``'s code, else a seeded random
    input of ``--input-shape`` or the shape the file records. (inputs, shape or None for several inputs)."""
    from lit.graph.tracing import example_input
    from lit.inputs import as_inputs

    if getattr(args, "example", None):
        if args.input_shape:
            raise LitError("--example and --input-shape both give the example input; pass one")
        from lit.formats.user_code import build_example

        example = build_example(args.example)
        return example, tuple(example.first.shape) if example.single else None
    shape = args.input_shape or loaded.input_shape
    return as_inputs(example_input(shape, str(args.model))), shape


def _reporter(args):
    """print, or with --json - (JSON on stdout) print to stderr."""
    return (lambda *parts: print(*parts, file=sys.stderr)) if getattr(args, "json", None) == "-" else print


def _write_json(args, document: dict) -> None:
    from lit.formats.atomic import atomic_write_text, check_output

    if args.json == "-":
        print(json.dumps(document))
    elif args.json:
        check_output(Path(args.json), [args.model], getattr(args, "force", False))
        atomic_write_text(Path(args.json), json.dumps(document, indent=1))


def _format_of(args):
    """MODEL's format (lit.formats.registry), read from the file before anything is loaded."""
    from lit.formats.registry import format_of, require_file

    return format_of(require_file(args.model))


@dataclass
class _Pruned:
    """A prune of what the file holds (a torch model, an ONNX graph), for the one report ``run_prune`` prints."""

    result: object  # lit.apply.pruning.PruneResult
    lines: list[str]  # summary lines of this kind of model, after the common ones
    document: dict  # JSON fields of this kind of model
    write: Callable[[], None]  # writes the output (not called on --dry-run)


def run_prune(args) -> int:
    from lit.formats.atomic import atomic_write_text, check_output, derived_path
    from lit.plan.budget import Budget
    from lit.plan.planner import DEFAULT_ROUND_TO, check_round_to
    from lit.presentation import kept_lines, summary_lines, to_json
    from lit.significance import check_threshold

    say = _reporter(args)
    check_threshold(args.thresh)  # before loading anything: bad arguments fail fast
    if args.target_ms is not None:
        args.budget = Budget.latency_ms(args.target_ms, args.threads, args.regime)
    else:
        args.budget = Budget.from_shares(args.target_macs, args.target_params, ("--target-macs", "--target-params"))
        args.round_to_given, args.round_to = args.round_to, DEFAULT_ROUND_TO if args.round_to is None else args.round_to
    if args.round_to is not None:
        check_round_to(args.round_to)
    fmt = _format_of(args)
    out = fmt.output_path(args.output or derived_path(args.model, "pruned"))
    plan_path = args.plan or (out.with_name(out.name + ".plan.json") if args.arch and not args.dry_run else None)
    if not args.dry_run:
        check_output(out, [args.model], args.force)
    if plan_path:
        check_output(plan_path, [args.model, out], args.force)
    loaded = _load(args)  # ONNX external data beside the file is read in (and checked); the output is one file
    pruned = (_prune_onnx_graph if loaded.onnx_model is not None else _prune_torch_model)(args, loaded, fmt, out, say)
    result = pruned.result
    if args.budget is not None:
        say(f"budget {args.budget}: threshold {result.plan.threshold:.4g}, round-to {result.plan.round_to}")
    if result.latency is not None:
        say("\n".join(result.latency.lines()))
    say("\n".join([*summary_lines(result), *pruned.lines]))
    document = {**to_json(result, str(args.model)), **pruned.document}
    if plan_path:
        atomic_write_text(plan_path, json.dumps(document, indent=1))
        say(f"wrote {plan_path}")
    if not result.plan.removes_anything:
        say("\n".join(kept_lines(result.plan, args.thresh)))
    if args.dry_run:
        say("dry run: nothing written")
    else:
        pruned.write()
        say(f"wrote {out}" if result.plan.removes_anything else f"wrote {out}: the input, unchanged")
    document["output"] = None if args.dry_run else str(out)
    _write_json(args, document)
    return 0


def _prune_torch_model(args, loaded, fmt, out, say) -> _Pruned:
    from lit.api import prune  # every budget, a latency's included
    from lit.formats.registry import Written
    from lit.sparsity.record import prune_rounding

    loaded, module, example, shape = _open_module(args, "prune", loaded)
    args.round_to = prune_rounding(module, getattr(args, "round_to_given", args.round_to), args.round_to, say, loaded.meta)
    with units.working("pruning: tracing, planning, the self-check (to a latency: each candidate timed)"):
        result = prune(module, example, args.thresh, args.round_to, criterion=args.criterion, budget=args.budget)
    lines = []
    current_config = getattr(result.model, "current_config", None)  # LIT's own architectures rebuild from it
    if callable(current_config) and result.plan.removes_anything:
        lines.append("slim architecture (module: out, bottleneck widths), stored in the checkpoint config:")
        lines += [f"  {name}: {'/'.join(map(str, widths))}" for name, widths in current_config()["widths"].items()]

    def write() -> None:
        meta = {**loaded.meta, "pruned_from": str(args.model), "threshold": result.plan.threshold,
                "round_to": result.plan.round_to}
        companions = _pruned_companions(loaded, result.plan, example, say)
        fmt.write(loaded, result.model, out, Written(example, shape, meta, companions), say)
    return _Pruned(result, lines, {}, write)


def _pruned_companions(loaded, the_plan, example, say) -> dict:
    """The container's other copies of the model (an EMA), pruned with the same plan."""
    from lit.apply.pruning import prune_alike

    found = {}
    for key, companion in loaded.companions().items():
        found[key], change = prune_alike(companion, the_plan, example)
        say(f"{key!r} (another copy of the model in the file): pruned with the same plan, output change {change:.2e}")
    return found


def _prune_onnx_graph(args, loaded, fmt, out, say) -> _Pruned:
    """`lit prune MODEL.onnx`: the same report, a pruned ONNX file proved in ONNX Runtime."""
    from lit.formats.registry import Written
    from lit.onnx.prune_file import prune_onnx

    with units.working("pruning the ONNX file: normal form, import, plan, proof in ONNX Runtime"):
        done = prune_onnx(loaded.onnx_model, args.input_shape, args.thresh, args.round_to, criterion=args.criterion,
                          budget=args.budget)
    return _Pruned(done.result, [f"weights in the file {units.change(done.weights_before, done.weights_after)}"],
                   {"weights_before": done.weights_before, "weights_after": done.weights_after},
                   lambda: fmt.write(loaded, done.proto, out, Written(), say))


def run_merge(args) -> int:
    from lit.apply.batchnorm_merge import merge_batchnorm
    from lit.formats.atomic import check_output, derived_path
    from lit.formats.registry import Written

    say = _reporter(args)
    fmt = _format_of(args)
    out = fmt.output_path(args.output or derived_path(args.model, "merged"))
    check_output(out, [args.model], args.force)
    loaded = _load(args)
    if loaded.onnx_model is not None:
        return _merge_onnx_graph(args, loaded, fmt, out, say)
    loaded, module, example, shape = _open_module(args, "merge", loaded)
    if loaded.was_training:
        say("note: the model was saved in train mode; merged from its running statistics (eval mode)")
    result = merge_batchnorm(module, example)
    _print_merge(result, say)
    companions = {key: merge_batchnorm(other, example).model for key, other in loaded.companions().items()}
    fmt.write(loaded, result.model, out, Written(example, shape, {**loaded.meta, "merged_from": str(args.model)},
                                                  companions), say)
    say(f"wrote {out}")
    _write_json(args, {"model": str(args.model), "output": str(out),
                       "folded": [{"layer": layer, "batchnorm": b} for layer, b in result.folded],
                       "kept": [{"batchnorm": b, "why": w} for b, w in result.kept],
                       "layers_before": result.layers_before, "layers_after": result.layers_after,
                       "max_output_change": result.max_output_change})
    return 0


def _merge_onnx_graph(args, loaded, fmt, out, say) -> int:
    """`lit merge MODEL.onnx`: BatchNormalization folded into the Conv before it, in the file."""
    from lit.formats.registry import Written
    from lit.onnx.merge_file import merge_onnx

    result = merge_onnx(loaded.onnx_model, args.input_shape)
    say(f"folded {len(result.folded)} BatchNormalization nodes into the Conv before them")
    for bn, why in result.kept:
        say(f"  kept {bn}: {why}")
    say(f"output change in ONNX Runtime: {result.max_output_change:.2e} of the largest value")
    fmt.write(loaded, result.model, out, Written(), say)
    say(f"wrote {out}")
    _write_json(args, {"model": str(args.model), "output": str(out),
                       "folded": [{"layer": conv, "batchnorm": bn} for conv, bn in result.folded],
                       "kept": [{"batchnorm": bn, "why": why} for bn, why in result.kept],
                       "max_output_change": result.max_output_change})
    return 0


def _print_merge(result, say=print) -> None:
    say(f"folded {len(result.folded)} BatchNorm layers; layers {result.layers_before} -> {result.layers_after}")
    for bn, why in result.kept:
        say(f"  kept {bn}: {why}")


def run_export(args) -> int:
    from lit.formats.atomic import check_output, derived_path
    from lit.formats.registry import OnnxFile
    from lit.onnx.io import export, export_deployed

    out = OnnxFile().output_path(args.output or derived_path(args.model, "merged" if not args.no_merge else "unmerged",
                                                             OnnxFile.suffixes[0]))
    check_output(out, [args.model], args.force)
    loaded, module, example, _ = _open_module(args, "export")
    if not example.single:
        raise LitError(f"lit export writes ONNX files of one input ('input'); this example has several "
                       f"({example.describe()}): call torch.onnx.export with them")
    example = example.first
    if args.no_merge:
        names = export(module, example, out, args.opset, args.exporter, tidy=True)
    else:
        merged, names = export_deployed(module, example, out, args.opset, args.exporter)
        _print_merge(merged)
    if names.fallback_reason:
        print(f"note: the torch.export-based exporter refused this model ({names.fallback_reason}); "
              "exported with the TorchScript-based one")
    print(f"wrote {out} (exporter {names.exporter}; input 'input', outputs {', '.join(names)}, dynamic batch"
          f"{names.rewrites_note})")
    return 0


def run_check(args) -> int:
    from lit.graph.tracing import require_shape
    from lit.onnx.io import parity_check

    if args.samples < 1:
        raise LitError("--samples must be at least 1")
    if args.rtol < 0 or args.atol_scale < 0:
        raise LitError("--rtol and --atol-scale must not be negative")
    if not args.onnx.exists():
        raise LitError(f"{args.onnx}: no such file")
    loaded = _load(args)
    if loaded.onnx_model is not None:  # two ONNX files: the first is the reference
        from lit.onnx.prune_file import onnx_input_shapes

        module, shape = loaded.onnx_model, args.input_shape or onnx_input_shapes(loaded.onnx_model)[0]
    else:
        _, module, _, shape = _open_module(args, "check", loaded, need_example=False)
    if args.inputs is not None:
        inputs = _read_inputs(args.inputs)
    else:
        shape = require_shape(shape, str(args.model))
        generator = np.random.default_rng(args.seed)
        inputs = generator.standard_normal((args.samples, *shape[1:])).astype(np.float32)
    say = _reporter(args)
    rows = parity_check(module, args.onnx, inputs, args.rtol, args.atol_scale)
    say(f"{'output':16} {'shape':22} {'max abs err':>12} {'max rel err':>12} {'allowed abs':>12}  result")
    for r in rows:
        say(f"{r.name:16} {str(list(r.shape)):22} {r.max_abs_error:12.3e} {r.max_rel_error:12.3e} "
            f"{r.tolerance:12.3e}  {'match' if r.passed else 'MISMATCH'}")
    failed = [r.name for r in rows if not r.passed]
    _write_json(args, {"model": str(args.model), "onnx": str(args.onnx), "inputs_shape": list(inputs.shape),
                       "passed": not failed, "outputs": [{"name": r.name, "shape": list(r.shape),
                                                          "max_abs_error": r.max_abs_error,
                                                          "max_rel_error": r.max_rel_error,
                                                          "allowed_abs": r.tolerance, "passed": r.passed}
                                                         for r in rows]})
    if failed:
        raise CheckFailed(f"{args.onnx} does not match {args.model} on {', '.join(failed)}")
    say(f"match: {args.onnx} reproduces {args.model} on inputs of shape {list(inputs.shape)}")
    return 0


def run_view(args) -> int:
    from lit.formats.registry import load

    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: binding {args.host}: anyone who can reach this address can open the viewer "
              "and upload files to it", file=sys.stderr)
    if not 0 < args.port < 65536:
        raise LitError(f"--port must be 1-65535, got {args.port}")
    if args.max_upload_mb < 1:
        raise LitError("--max-upload-mb must be at least 1")
    arch = None
    if args.arch:
        if args.model is None:
            raise LitError("--arch needs a MODEL (the state_dict to fill)")
        arch = {"spec": args.arch, "kwargs": args.arch_kwargs,
                "plan": str(args.arch_plan.resolve()) if args.arch_plan else None,
                "input_shape": list(args.input_shape) if args.input_shape else None}
        from lit.formats.user_code import attach_architecture

        # fail here, with exit 2, before any server starts
        attach_architecture(load(args.model, args.trust_pickle), arch["spec"], arch["kwargs"], arch["plan"])
    for path in (args.model, args.compare):
        if path is not None:
            load(path, args.trust_pickle)  # fail here, with exit 2, before any server starts
    app_args = [str(args.model)] if args.model else []
    if args.trust_pickle:
        app_args.append("--trust-pickle")
    if args.compare:
        app_args += ["--compare", str(args.compare)]
    if arch:
        app_args += ["--arch", json.dumps(arch)]
    elif args.input_shape:
        app_args += ["--input-shape", ",".join(map(str, args.input_shape))]
    app_args += ["--max-upload-mb", str(args.max_upload_mb)]
    from lit_app.serve import serve  # the viewer package, not the library, knows Streamlit

    serve(app_args, args.host, args.port, args.max_upload_mb)
    return 0


def _read_inputs(path: Path):
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = [archive[k] for k in archive.files]
    except Exception as exc:  # numpy raises several types for a damaged archive (ValueError, OSError, BadZipFile)
        raise LitError(f"{path}: not a readable .npz file ({first_line(exc)})") from exc
    if len(arrays) != 1:
        raise LitError(f"{path} holds {len(arrays)} arrays; lit check needs exactly one (the model input)")
    return np.ascontiguousarray(arrays[0], dtype=np.float32)


def run_inspect(args) -> int:
    from lit.cost.inspection import analyze, format_table, prune_view_line, require_layers, to_json
    from lit.formats.atomic import atomic_write_text, check_output
    from lit.plan.planner import check_round_to
    from lit.significance import check_threshold

    check_threshold(args.thresh)
    json_path = Path(args.json) if args.json and args.json != "-" else None
    if json_path:
        check_output(json_path, [args.model], args.force)
    model = _load(args)
    layers = require_layers(model.layers(), str(args.model))
    if args.layer is not None:
        chosen = [layer for layer in layers if layer.name == args.layer]
        if not chosen:
            near = [layer.name for layer in layers if args.layer.lower() in layer.name.lower()][:5]
            hint = f"; similar: {', '.join(near)}" if near else ""
            raise LitError(f"no layer named {args.layer!r} in {args.model}{hint}")
        layers = chosen
    check_round_to(args.round_to)
    example = _inspect_example(args, model)
    cost = _model_cost(args, model, example)
    reports = analyze(layers, args.thresh)
    removable, plan = _prune_view(args, model, example)
    document = to_json(str(args.model), reports, args.thresh, cost, removable)
    if args.json == "-":
        print(json.dumps(document))
        return 0
    print(format_table(reports, cost, removable=removable))
    if plan is not None:
        print(prune_view_line(plan, args.thresh))
    for line in cost.time_lines(model.onnx_model is not None) if cost is not None else []:
        print(line)
    if json_path:
        atomic_write_text(json_path, json.dumps(document, indent=1))
        print(f"wrote {json_path}")
    return 0


def _inspect_example(args, model):
    """The one example `lit inspect` costs and plans with; None for a model without an architecture or a shape."""
    known = model.prunable and (args.input_shape or model.input_shape or getattr(args, "example", None)) is not None
    return _example(args, model)[0] if known else None


def _prune_view(args, model, example):
    """What `lit prune` at these settings would keep, per layer (lit.cost.removable: the prune's own plan), and
    the plan; ({}, None) with a note where the model cannot be planned (no architecture or shape, a refusal)."""
    from lit.cost.removable import removable_in_module, removable_in_onnx

    try:
        with units.working("planning the prune this table compares with"):
            if model.onnx_model is not None:
                return removable_in_onnx(model.onnx_model, args.input_shape, args.thresh, args.round_to)
            if example is None:
                return {}, None
            return removable_in_module(model.module, example, args.thresh, args.round_to)
    except LitError as exc:
        print(f"(no 'prune keeps' column: {exc})", file=sys.stderr)
        return {}, None


def _model_cost(args, model, example):
    """Per-layer MACs, activations (and with --time ONNX Runtime time) where the model has an architecture
    and an input shape; None otherwise (weights-only files), or with a note when it cannot be traced."""
    from lit.cost.ceiling import narrowing_ceiling
    from lit.cost.counting import model_costs
    from lit.cost.inspection import ModelCost, file_cost
    from lit.cost.ort_profile import measure_time

    if example is None and model.onnx_model is None:
        if args.time:
            raise LitError("--time needs the architecture and an input shape (--input-shape, or --arch for a "
                           "state_dict)")
        return None
    try:
        if model.onnx_model is not None:
            with units.working("counting the file's layers" + (" and timing it in ONNX Runtime" if args.time else "")):
                return file_cost(model.onnx_model, args.input_shape, args.time)
        costs, params = model_costs(model.module, example)
    except LitError as exc:
        print(f"(no per-layer cost: {exc})", file=sys.stderr)
        return None
    shape = tuple(example.first.shape)
    if not args.time:
        return ModelCost(costs, params, shape)
    if not example.single:
        raise LitError(f"--time exports the model to ONNX with one input; this example has several "
                       f"({example.describe()})")
    with units.working("timing in ONNX Runtime: the model and its narrowest prunes"):
        return ModelCost(costs, params, shape, measure_time(model.module, example.first),
                         narrowing_ceiling(model.module, example.first))
