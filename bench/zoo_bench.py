"""The model zoo: torchvision and timm architectures (random init) with dead channels planted in
every reader, pruned at a threshold only exact zeros pass; one row per architecture.

    pip install torchvision==0.28.0 timm==1.0.31 --no-deps   (plus pillow pyyaml huggingface_hub)
    python bench/zoo_bench.py [--export] [--only NAME ...]

Prints per architecture: parameters removed, the pruned output's error against the planted
model (exact: < 1e-4 of the largest output), prune time (lit.prune: trace, plan, slice and
self-check), and the main reasons channels were kept;
then the summary line: exact / wrong / refused / removing >= 20%.
"""
from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from lit.errors import LitError  # noqa: E402

import model_zoo  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--export", action="store_true", help="also merge, export and lit-check each pruned model")
    parser.add_argument("--only", nargs="*", default=None)
    args = parser.parse_args()
    if not model_zoo.available():
        sys.exit("zoo_bench needs torchvision and timm installed")
    names = args.only or list(model_zoo.ZOO)
    print("| model | params | removed | error | prune s | merge folded/kept | check | kept because |")
    print("|---|---|---|---|---|---|---|---|")
    rows, wrong, refused = [], [], []
    for name in names:
        try:
            row = model_zoo.evaluate(name, with_export=args.export)
        except LitError as exc:
            refused.append(name)
            print(f"| {name} | | refused | | | | | {str(exc)[:120]} |", flush=True)
            continue
        except Exception as exc:  # a bug: shown, counted, and the run goes on
            wrong.append(name)
            print(f"| {name} | | ERROR | | | | | {type(exc).__name__}: {str(exc)[:120]} |", flush=True)
            traceback.print_exc(file=sys.stderr)
            continue
        seconds = row.prune_seconds
        rows.append(row)
        if row.error >= 1e-4:
            wrong.append(name)
        merge = f"{row.merged_folded}/{row.merged_kept}" if args.export else ""
        check = {None: "", True: "pass", False: "FAIL"}[row.check_passed] + (f" ({row.exporter})" if row.exporter else "")
        print(f"| {name} | {row.params_before / 1e6:.1f}M | {100 * row.removed:.0f}% | {row.error:.1e} | "
              f"{seconds:.1f} | {merge} | {check} | {'; '.join(row.frozen)} |", flush=True)
    exact = sum(r.error < 1e-4 for r in rows)
    if args.export:
        passed = [r for r in rows if r.check_passed]
        print(f"\nexport + lit check: {len(passed)}/{len(names)} pass; "
              f"{sum(r.exporter == 'dynamo' for r in passed)} by the torch.export-based exporter, "
              f"{sum(r.exporter == 'torchscript' for r in passed)} by the TorchScript fallback")
    print(f"\nsummary: {len(names)} architectures: {exact} exact, {len(wrong)} wrong, {len(refused)} refused, "
          f"{sum(r.removed >= 0.2 for r in rows)} removing >= 20% of parameters "
          f"({100 * model_zoo.fraction_removing(rows) * len(rows) / max(1, len(names)):.0f}%)")


if __name__ == "__main__":
    main()
