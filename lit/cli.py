"""The `lit` command: argparse subcommands, and the mapping of failures to exit codes.

0 success, 1 a check that ran and failed, 2 bad usage or input, 3 a bug in LIT (each one line,
no traceback unless --debug)."""
from __future__ import annotations

import argparse
import json
import sys
import traceback
from pathlib import Path

from lit import __version__
from lit.criteria import CRITERIA
from lit.errors import CheckFailed, LitBug, LitError, first_line
from lit.planner import DEFAULT_ROUND_TO
from lit.significance import DEFAULT_THRESHOLD

VERSION_LINE = f"lit {__version__} (layer-inspection-tool: the Layer Inspection Tool for CNNs, not LLVM's lit)"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2, like every other bad input
        raise LitError(f"{message} (see `{self.prog} --help`)")


class _PrintVersion(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        print(VERSION_LINE)
        parser.exit(0)


def _common(parser: argparse.ArgumentParser, shape: bool = False) -> None:
    parser.add_argument("model", type=Path, help="model file (.pt/.pth, .safetensors, .onnx)")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="allow unpickling a full nn.Module (runs code from the file)")
    if shape:
        parser.add_argument("--input-shape", type=parse_shape, default=None,
                            help="example input shape, e.g. 1,2,256,256 (default: the shape the checkpoint records)")
        _arch_flags(parser)


def _arch_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arch", metavar="MODULE:CALLABLE", default=None,
                        help="build the model with your own code (e.g. torchvision.models:resnet18) and fill it "
                             "with MODEL's state_dict; nothing from the file runs")
    parser.add_argument("--arch-kwargs", metavar="JSON", type=_json_object, default=None,
                        help='keyword arguments for --arch, e.g. \'{"num_classes": 10}\'')
    parser.add_argument("--arch-plan", metavar="PLAN.json", type=Path, default=None,
                        help="reshape the --arch model to this prune plan first (for pruned state_dicts)")


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON ({exc.msg}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object like {{\"num_classes\": 10}}, got {text!r}")
    return value


def _json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="PATH", default=None,
                        help="write the result as JSON (- for stdout; the table then goes to stderr)")


def _threshold(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--thresh", type=float, default=DEFAULT_THRESHOLD,
                        help=f"unused below this significance (default {DEFAULT_THRESHOLD})")


def parse_shape(text: str) -> tuple[int, ...]:
    try:
        shape = tuple(int(d) for d in text.replace("x", ",").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"input shape must be comma-separated integers like 1,2,256,256, got {text!r}") from None
    if len(shape) < 2 or min(shape) < 1:
        raise argparse.ArgumentTypeError(f"input shape needs at least 2 positive sizes (N,C,...), got {text!r}")
    return shape


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="lit", description="LIT, the Layer Inspection Tool: inspect, prune and merge CNNs.")
    parser.add_argument("--version", action=_PrintVersion, nargs=0, help="show which lit this is")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("inspect", help="channel and filter significance of every conv/linear layer")
    _common(p)
    _threshold(p)
    p.add_argument("--json", metavar="PATH", help="write the report as JSON (- for stdout)")
    p.add_argument("--layer", metavar="NAME", help="only this layer")
    p.add_argument("--force", action="store_true", help="replace an existing --json file")
    p.set_defaults(run=_inspect)

    p = sub.add_parser("prune", help="remove unused channels (usage backtrace) and write a slimmer model")
    _common(p, shape=True)
    _output(p, "default: MODEL.pruned.pt beside the input")
    _threshold(p)
    p.add_argument("--round-to", type=int, default=DEFAULT_ROUND_TO,
                   help=f"keep widths a multiple of N (default {DEFAULT_ROUND_TO}, see README)")
    p.add_argument("--plan", type=Path, default=None,
                   help="write the plan (kept channels per module) as JSON; always written for state_dict inputs "
                        "(default OUT.plan.json), where it is what reshapes your model to load the weights")
    p.add_argument("--dry-run", action="store_true", help="print the plan, write nothing else")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--target-macs", type=float, default=None, metavar="FRACTION",
                        help="find the lowest threshold that leaves at most this share of the MACs (e.g. 0.5)")
    budget.add_argument("--target-params", type=float, default=None, metavar="FRACTION",
                        help="the same for the parameter count")
    p.add_argument("--criterion", choices=CRITERIA, default="a4",
                   help="channel importance: a4 (the reader's weights, default) or bn-scale (times the BatchNorm "
                        "scale of what flows in, network slimming); see lit/criteria.py")
    _json_flag(p)
    p.set_defaults(run=_prune)

    p = sub.add_parser("merge", help="fold BatchNorm into the preceding conv/linear layers")
    _common(p, shape=True)
    _output(p, "default: MODEL.merged.pt beside the input")
    _json_flag(p)
    p.set_defaults(run=_merge)

    p = sub.add_parser("export", help="merge BatchNorm (unless --no-merge) and export to ONNX")
    _common(p, shape=True)
    _output(p, "default: MODEL.onnx beside the input")
    p.add_argument("--no-merge", action="store_true", help="export unmerged, every BatchNormalization kept")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default: the exporter's)")
    p.set_defaults(run=_export)

    p = sub.add_parser("view", help="open the viewer in the browser (Streamlit)")
    p.add_argument("model", type=Path, nargs="?", default=None, help="model file (default: the bundled example)")
    p.add_argument("--trust-pickle", action="store_true", help="allow unpickling a full nn.Module")
    p.add_argument("--compare", type=Path, default=None, help="a second model to compare with")
    p.add_argument("--port", type=int, default=8501, help="port (default 8501)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--max-upload-mb", type=int, default=200, help="largest upload accepted (default 200 MB)")
    _arch_flags(p)
    p.add_argument("--input-shape", type=parse_shape, default=None, help="example input shape for the preview")
    p.set_defaults(run=_view)

    p = sub.add_parser("check", help="compare a PyTorch model with an ONNX file in ONNX Runtime (CI gate)")
    _common(p, shape=True)
    p.add_argument("onnx", type=Path, help="the exported .onnx file")
    p.add_argument("--samples", type=int, default=8, help="batch size of the seeded random inputs (default 8)")
    p.add_argument("--inputs", type=Path, default=None, help=".npz with the input array to use instead")
    p.add_argument("--rtol", type=float, default=1e-4, help="relative tolerance (default 1e-4)")
    p.add_argument("--atol-scale", type=float, default=1e-4,
                   help="absolute tolerance as a fraction of the largest reference value (default 1e-4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random inputs")
    _json_flag(p)
    p.set_defaults(run=_check)
    return parser


def _output(parser: argparse.ArgumentParser, default_help: str) -> None:
    parser.add_argument("-o", "--output", type=Path, default=None, help=default_help)
    parser.add_argument("--force", action="store_true", help="replace an existing output file")
    parser.add_argument("--allow-nonfinite", action="store_true", help="process a model with NaN/Inf weights")


def _open_module(args, command: str, need_example: bool = True):
    """Load MODEL, insist on an architecture, refuse NaN/Inf weights, and make the example input."""
    from lit.load import load, refuse_nonfinite, require_module
    from lit.trace import example_input

    loaded = load(args.model, args.trust_pickle)
    if getattr(args, "arch", None):
        from lit.architecture import attach_architecture

        loaded = attach_architecture(loaded, args.arch, args.arch_kwargs, args.arch_plan)
    elif getattr(args, "arch_plan", None) or getattr(args, "arch_kwargs", None):
        raise LitError("--arch-plan and --arch-kwargs go with --arch MODULE:CALLABLE")
    module = require_module(loaded, command)
    if not getattr(args, "allow_nonfinite", False):
        refuse_nonfinite(module, args.model)
    shape = args.input_shape or loaded.input_shape
    return loaded, module, example_input(shape, str(args.model)) if need_example else None, shape


def _reporter(args):
    """print, or with --json - (JSON on stdout) print to stderr."""
    if getattr(args, "json", None) == "-":
        return lambda *parts: print(*parts, file=sys.stderr)
    return print


def _write_json(args, document: dict) -> None:
    from lit.fileio import atomic_write_text, check_output

    if args.json == "-":
        print(json.dumps(document))
    elif args.json:
        check_output(Path(args.json), [args.model], getattr(args, "force", False))
        atomic_write_text(Path(args.json), json.dumps(document, indent=1))


def _prune(args) -> int:
    from lit.checkpoint import save_like
    from lit.fileio import atomic_write_text, check_output, derived_path
    from lit.planner import check_round_to
    from lit.prune import prune, summary_lines, to_json
    from lit.report import check_threshold

    say = _reporter(args)
    check_threshold(args.thresh)  # before loading anything: bad arguments fail fast
    check_round_to(args.round_to)
    out = args.output or derived_path(args.model, "pruned")
    plan_path = args.plan or (out.with_name(out.name + ".plan.json") if args.arch and not args.dry_run else None)
    if not args.dry_run:
        check_output(out, [args.model], args.force)
    if plan_path:
        check_output(plan_path, [args.model, out], args.force)
    loaded, module, example, shape = _open_module(args, "prune")
    result = prune(module, example, args.thresh, args.round_to, args.target_macs, args.target_params, args.criterion)
    if args.target_macs is not None or args.target_params is not None:
        which = "MACs" if args.target_macs is not None else "parameters"
        say(f"budget {args.target_macs or args.target_params:.0%} of the {which}: threshold {result.plan.threshold:.4g}")
    say("\n".join(summary_lines(result)))
    document = to_json(result, str(args.model))
    if plan_path:
        atomic_write_text(plan_path, json.dumps(document, indent=1))
        say(f"wrote {plan_path}")
    if hasattr(result.model, "current_config") and loaded.kind == "checkpoint" and result.plan.removes_anything:
        say("slim architecture (module: out, bottleneck widths), stored in the checkpoint config:")
        for name, widths in result.model.current_config()["widths"].items():
            say(f"  {name}: {'/'.join(map(str, widths))}")
    if args.dry_run:
        say("dry run: nothing written")
    else:
        meta = {**loaded.meta, "pruned_from": str(args.model), "threshold": result.plan.threshold,
                "round_to": args.round_to}
        save_like(loaded.kind, result.model, out, shape, meta)
        if result.plan.removes_anything:
            say(f"wrote {out}")
        else:
            say(f"nothing unused at threshold {args.thresh}: wrote {out} unchanged")
    document["output"] = None if args.dry_run else str(out)
    _write_json(args, document)
    return 0


def _merge(args) -> int:
    from lit.checkpoint import save_like
    from lit.fileio import check_output, derived_path
    from lit.merge import merge_batchnorm

    say = _reporter(args)
    out = args.output or derived_path(args.model, "merged")
    check_output(out, [args.model], args.force)
    loaded, module, example, shape = _open_module(args, "merge")
    if loaded.was_training:
        say("note: the model was saved in train mode; merged from its running statistics (eval mode)")
    result = merge_batchnorm(module, example)
    _print_merge(result, say)
    save_like(loaded.kind, result.model, out, shape, {**loaded.meta, "merged_from": str(args.model)})
    say(f"wrote {out}")
    _write_json(args, {"model": str(args.model), "output": str(out),
                       "folded": [{"layer": layer, "batchnorm": b} for layer, b in result.folded],
                       "kept": [{"batchnorm": b, "why": w} for b, w in result.kept],
                       "layers_before": result.layers_before, "layers_after": result.layers_after,
                       "max_output_change": result.max_output_change})
    return 0


def _print_merge(result, say=print) -> None:
    say(f"folded {len(result.folded)} BatchNorm layers; layers {result.layers_before} -> {result.layers_after}")
    for bn, why in result.kept:
        say(f"  kept {bn}: {why}")


def _export(args) -> int:
    from lit.fileio import check_output, derived_path
    from lit.merge import merge_batchnorm
    from lit.onnx_io import export

    out = args.output or derived_path(args.model, "merged" if not args.no_merge else "unmerged", ".onnx")
    if out.suffix.lower() != ".onnx":
        raise LitError(f"output {out} must end in .onnx")
    check_output(out, [args.model], args.force)
    loaded, module, example, _ = _open_module(args, "export")
    if not args.no_merge:
        result = merge_batchnorm(module, example)
        _print_merge(result)
        module = result.model
    names = export(module, example, out, args.opset)
    print(f"wrote {out} (input 'input', outputs {', '.join(names)}, dynamic batch)")
    return 0


def _check(args) -> int:
    import numpy as np

    from lit.onnx_io import parity_check
    from lit.trace import require_shape

    if args.samples < 1:
        raise LitError("--samples must be at least 1")
    if args.rtol < 0 or args.atol_scale < 0:
        raise LitError("--rtol and --atol-scale must not be negative")
    if not args.onnx.exists():
        raise LitError(f"{args.onnx}: no such file")
    _, module, _, shape = _open_module(args, "check", need_example=False)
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


def _view(args) -> int:
    from lit.load import load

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
        from lit_app.data import open_path

        open_path(args.model, args.trust_pickle, arch)  # fail here, with exit 2, before any server starts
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
    app_args += ["--max-upload-mb", str(args.max_upload_mb)]
    from lit_app.serve import serve  # the viewer package, not the library, knows Streamlit

    serve(app_args, args.host, args.port, args.max_upload_mb)
    return 0


def _read_inputs(path: Path):
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = [archive[k] for k in archive.files]
    except Exception as exc:
        raise LitError(f"{path}: not a readable .npz file ({first_line(exc)})") from exc
    if len(arrays) != 1:
        raise LitError(f"{path} holds {len(arrays)} arrays; lit check needs exactly one (the model input)")
    return np.ascontiguousarray(arrays[0], dtype=np.float32)


def _inspect(args) -> int:
    from lit.fileio import atomic_write_text, check_output
    from lit.load import load
    from lit.report import analyze, check_threshold, format_table, require_layers, to_json

    check_threshold(args.thresh)
    json_path = Path(args.json) if args.json and args.json != "-" else None
    if json_path:
        check_output(json_path, [args.model], args.force)
    model = load(args.model, args.trust_pickle)
    layers = require_layers(model.layers(), str(args.model))
    if args.layer is not None:
        chosen = [layer for layer in layers if layer.name == args.layer]
        if not chosen:
            near = [layer.name for layer in layers if args.layer.lower() in layer.name.lower()][:5]
            hint = f"; similar: {', '.join(near)}" if near else ""
            raise LitError(f"no layer named {args.layer!r} in {args.model}{hint}")
        layers = chosen
    reports = analyze(layers, args.thresh)
    document = to_json(str(args.model), reports, args.thresh)
    if args.json == "-":
        print(json.dumps(document))
        return 0
    print(format_table(reports))
    if json_path:
        atomic_write_text(json_path, json.dumps(document, indent=1))
        print(f"wrote {json_path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    try:
        args = build_parser().parse_args([a for a in argv if a != "--debug"])
        return args.run(args)
    except LitError as exc:
        if debug:
            traceback.print_exc()
        print(f"lit: error: {exc}", file=sys.stderr)
        return 2
    except CheckFailed as exc:
        print(f"lit: check failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("lit: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # LitBug, or anything we did not foresee: a bug in LIT, still one line
        if debug:
            traceback.print_exc()
        what = first_line(exc) if isinstance(exc, LitBug) else f"{type(exc).__name__}: {first_line(exc)}"
        print(f"lit: internal error (a bug in LIT, please report it): {what} (--debug shows the traceback)",
              file=sys.stderr)
        return 3
