"""The `lit` command: argparse subcommands, and the mapping of failures to exit codes.

0 success, 1 a check that ran and failed, 2 bad usage or input, 3 a bug in LIT (each one line,
no traceback unless --debug)."""
from __future__ import annotations

import argparse
import json
import os
import sys
import traceback
from pathlib import Path

from lit import __version__, commands
from lit.errors import CheckFailed, LitBug, LitError, first_line
from lit.plan.criteria import CRITERIA
from lit.plan.planner import DEFAULT_ROUND_TO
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
        parser.add_argument("--input-shape", type=parse_shape, default=None, action=_Shapes,
                            help="example input shape, e.g. 1,2,256,256 (default: the shape the checkpoint records); "
                                 "an ONNX file of several inputs takes it once per input, in the file's order")
        parser.add_argument("--example", metavar="MODULE:CALLABLE", default=None,
                            help="your code returns the model's example input instead: a tensor, a tuple of "
                                 "positional inputs or a dict of keyword inputs (token ids, masks, several "
                                 "images), e.g. my_inputs.py:batch")
        _arch_flags(parser)


class _Shapes(argparse.Action):
    """``--input-shape``: one shape, or given again, one per input of an ONNX file (a list of shapes)."""

    def __call__(self, parser, namespace, values, option_string=None):
        before = getattr(namespace, self.dest)
        setattr(namespace, self.dest, values if before is None else
                [*(before if isinstance(before, list) else [before]), values])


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
    parser = _Parser(prog="lit", description="LIT, the Layer Inspection Tool: inspect, prune and merge CNNs.",
                     formatter_class=argparse.RawDescriptionHelpFormatter,
                     epilog="examples:\n  lit prune lit/data/example_shg.pt -o slim.pt   # the main job, on the bundled model\n"
                            "  lit view                                       # the viewer, on the bundled model\n"
                            "lit COMMAND --help shows each command's options and examples; docs/cli.md has them all")
    parser.add_argument("--version", action=_PrintVersion, nargs=0, help="show which lit this is")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("inspect", formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  lit inspect lit/data/example_shg.pt\n  lit inspect model.onnx --json report.json\n  lit inspect weights.pt --arch torchvision.models:resnet18 --input-shape 1,3,224,224 --time", help="channel and filter significance of every conv/linear layer, and its cost")
    _common(p, shape=True)
    _threshold(p)
    p.add_argument("--json", metavar="PATH", help="write the report as JSON (- for stdout)")
    p.add_argument("--layer", metavar="NAME", help="only this layer")
    p.add_argument("--time", action="store_true",
                   help="also measure each layer's ONNX Runtime time, and the narrowing ceiling: how fast the "
                        "model runs with every prunable channel removed (exports the model; takes seconds, a "
                        "minute for large models)")
    p.add_argument("--round-to", type=int, default=DEFAULT_ROUND_TO,
                   help=f"the round-to of the prune whose kept channels the 'prune keeps' column shows (default "
                        f"{DEFAULT_ROUND_TO}, as lit prune)")
    p.add_argument("--force", action="store_true", help="replace an existing --json file")
    p.set_defaults(run=commands.run_inspect)

    p = sub.add_parser("prune", formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  lit prune lit/data/example_shg.pt -o slim.pt\n  lit prune model.onnx --target-macs 0.5 -o slim.onnx\n  lit prune best.pt --trust-pickle --input-shape 1,3,640,640 --dry-run", help="remove unused channels (usage backtrace) and write a slimmer model")
    _common(p, shape=True)
    _output(p, "default: MODEL.pruned.pt beside the input")
    _threshold(p)
    p.add_argument("--round-to", type=int, default=None,
                   help=f"keep widths a multiple of N (default {DEFAULT_ROUND_TO}; with --target-ms the fastest of "
                        "1, 8 and 16 as measured)")
    p.add_argument("--plan", type=Path, default=None,
                   help="write the plan (kept channels per module) as JSON; always written for state_dict inputs "
                        "(default OUT.plan.json), where it is what reshapes your model to load the weights")
    p.add_argument("--dry-run", action="store_true", help="print the plan, write nothing else")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--target-macs", type=float, default=None, metavar="FRACTION",
                        help="find the lowest threshold that leaves at most this share of the MACs (e.g. 0.5)")
    budget.add_argument("--target-params", type=float, default=None, metavar="FRACTION",
                        help="the same for the parameter count")
    budget.add_argument("--target-ms", type=float, default=None, metavar="MS",
                        help="plan to a deployed latency on this machine: the model as `lit export` writes it, "
                             "timed in ONNX Runtime (each candidate measured)")
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime threads for --target-ms (default 2)")
    p.add_argument("--regime", choices=("hot", "nospin"), default="hot",
                   help="--target-ms timing: hot (thread spinning on, back-to-back runs) or nospin (requests "
                        "with gaps); default hot")
    p.add_argument("--criterion", choices=CRITERIA, default="a4",
                   help="channel importance: a4 (the reader's weights, default) or bn-scale (times the BatchNorm "
                        "scale of what flows in, network slimming); see lit/plan/criteria.py")
    _json_flag(p)
    p.set_defaults(run=commands.run_prune)

    p = sub.add_parser("merge", formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  lit merge slim.pt -o deploy.pt\n  lit merge model.onnx -o merged.onnx", help="fold BatchNorm into the preceding conv/linear layers")
    _common(p, shape=True)
    _output(p, "default: MODEL.merged.pt beside the input")
    _json_flag(p)
    p.set_defaults(run=commands.run_merge)

    p = sub.add_parser("export", formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  lit export slim.pt -o slim.onnx\n  lit export slim.pt --no-merge --opset 17", help="merge BatchNorm (unless --no-merge) and export to ONNX")
    _common(p, shape=True)
    _output(p, "default: MODEL.onnx beside the input")
    p.add_argument("--no-merge", action="store_true", help="export unmerged, every BatchNormalization kept")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default: the exporter's)")
    p.add_argument("--exporter", choices=["dynamo", "torchscript"], default="dynamo",
                   help="torch's torch.export-based exporter (default; the TorchScript one where it refuses a model)")
    p.set_defaults(run=commands.run_export)

    p = sub.add_parser("view", formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  lit view\n  lit view slim.pt --compare lit/data/example_shg.pt", help="open the viewer in the browser (Streamlit)")
    p.add_argument("model", type=Path, nargs="?", default=None, help="model file (default: the bundled example)")
    p.add_argument("--trust-pickle", action="store_true", help="allow unpickling a full nn.Module")
    p.add_argument("--compare", type=Path, default=None, help="a second model to compare with")
    p.add_argument("--port", type=int, default=8501, help="port (default 8501)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--max-upload-mb", type=int, default=200, help="largest upload accepted (default 200 MB)")
    _arch_flags(p)
    p.add_argument("--input-shape", type=parse_shape, default=None, help="example input shape (prune preview, costs), for a model that records none")
    p.set_defaults(run=commands.run_view)

    p = sub.add_parser("check", formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  lit check slim.pt slim.onnx\n  lit check model.onnx pruned.onnx --samples 8", help="compare a PyTorch model with an ONNX file in ONNX Runtime (CI gate)")
    _common(p, shape=True)
    p.add_argument("onnx", type=Path, help="the exported .onnx file")
    p.add_argument("--samples", type=int, default=8, help="batch size of the seeded random inputs (default 8)")
    p.add_argument("--inputs", type=Path, default=None, help=".npz with the input array to use instead")
    p.add_argument("--rtol", type=float, default=1e-4, help="relative tolerance (default 1e-4)")
    p.add_argument("--atol-scale", type=float, default=1e-4,
                   help="absolute tolerance as a fraction of the largest reference value (default 1e-4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random inputs")
    _json_flag(p)
    p.set_defaults(run=commands.run_check)
    return parser


def _output(parser: argparse.ArgumentParser, default_help: str) -> None:
    parser.add_argument("-o", "--output", type=Path, default=None, help=default_help)
    parser.add_argument("--force", action="store_true", help="replace an existing output file")
    parser.add_argument("--allow-nonfinite", action="store_true", help="process a model with NaN/Inf weights")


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
    except BrokenPipeError:  # `lit inspect M | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error when Python flushes
        return 0
    except Exception as exc:  # LitBug, or anything we did not foresee: a bug in LIT, still one line
        if debug:
            traceback.print_exc()
        what = first_line(exc) if isinstance(exc, LitBug) else f"{type(exc).__name__}: {first_line(exc)}"
        print(f"lit: internal error (a bug in LIT, please report it): {what} (--debug shows the traceback)",
              file=sys.stderr)
        return 3
