"""The `lit` command: argparse subcommands, and the mapping of failures to exit codes.

0 success, 1 a check that ran and failed, 2 bad usage or input (one line, no traceback
unless --debug)."""
from __future__ import annotations

import argparse
import json
import sys
import traceback
from pathlib import Path

from lit import __version__
from lit.errors import CheckFailed, LitError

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


def parse_shape(text: str) -> tuple[int, ...]:
    try:
        shape = tuple(int(d) for d in text.replace("x", ",").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"input shape must be comma-separated integers like 1,2,256,256, got {text!r}")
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
    p.add_argument("--thresh", type=float, default=0.05, help="unused below this significance (default 0.05)")
    p.add_argument("--json", metavar="PATH", help="write the report as JSON (- for stdout)")
    p.add_argument("--layer", metavar="NAME", help="only this layer")
    p.add_argument("--force", action="store_true", help="replace an existing --json file")
    p.set_defaults(run=_inspect)
    return parser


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
    except Exception as exc:  # a bug or an input we did not foresee: still one line
        if debug:
            traceback.print_exc()
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        print(f"lit: error: {type(exc).__name__}: {first} (run with --debug for details)", file=sys.stderr)
        return 2
