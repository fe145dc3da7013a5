"""Sparsity training against its alternatives, in loops nobody tuned for it (issue 19).

    python bench/sparsity_bench.py                       # every task, model, optimizer, budget (~2 h on 2 cores)
    python bench/sparsity_bench.py --only digits/resnet --optimizers adam --budgets 0.3 --json out.jsonl

Per task (bench/sparsity_tasks.py), model, optimizer (Adam at a constant lr; SGD with momentum,
weight decay and a cosine schedule) and MACs budget, each trained for the task's steps from the
same seed in the same loop:
- no sparsity: the model as designed;
- LIT: ``lit.ChannelSparsity(model, example, target_macs=budget, total_steps=steps, optimizer=opt)`` and
  ``sparsity.step()`` after each optimizer step, then ``lit.prune(threshold=1e-9, round_to=1)``, no
  fine-tune; its MACs left and its output change (of the largest output) are printed;
- LIT slim: the same, and once the removals end ``sparsity.shrink(optimizer)``: the recovery trains
  the slim network (the optimizer state sliced alike); its training time against LIT's is printed;
- narrow: the same design with every width scaled so its MACs fit the budget, trained from scratch;
- Torch-Pruning: its GroupNormPruner's regularization for 60% of the steps, a global prune to the
  budget (the pruning ratio bisected on copies), then a fine-tune for the remaining 40%.
Accuracy (digits) and PCKh@0.5 (pose) are in %. Only the training of the two LIT runs is timed
(in one process, one after the other: run it on an otherwise idle machine).
"""
from __future__ import annotations

import argparse
import copy
import itertools
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import lit  # noqa: E402
from bench.sparsity_tasks import Task, digits_task, learning_rate, make_optimizer, pose_task, seeded  # noqa: E402
from lit.graph.channel_graph import trace_for_channels  # noqa: E402
from lit.plan.macs import count_macs  # noqa: E402

TP_SHARE = 0.6  # Torch-Pruning: the share of the steps under its regularization before the prune


def macs_of(model: nn.Module, example: torch.Tensor) -> int:
    return count_macs(trace_for_channels(model.eval(), example))


def train(task: Task, model: nn.Module, optimizer: str, steps: int, seed: int, first: int = 0,
          before_step=None, after_step=None, opt: torch.optim.Optimizer | None = None) -> nn.Module:
    """Steps ``first`` .. ``first + steps`` of a ``task.steps``-long run (the lr schedule knows the whole run);
    ``opt``: the optimizer ``optimizer`` names, made already (default: made here)."""
    opt = opt or make_optimizer(optimizer, model, task.lr[optimizer])
    stream = task.batches(seed + first)
    model.train()
    for step in range(first, first + steps):
        for group in opt.param_groups:
            group["lr"] = learning_rate(optimizer, task.lr[optimizer], step, task.steps)
        inputs, targets = next(stream)
        opt.zero_grad(set_to_none=True)
        task.loss(model, inputs, targets).backward()
        if before_step:
            before_step()
        opt.step()
        if after_step:
            model = after_step(opt) or model  # a hook may hand back the model to train from here on
    return model.eval()


def run_base(task, build, optimizer, seed) -> dict:
    seeded(seed)
    model = train(task, build(1.0), optimizer, task.steps, seed)
    return {"metric": task.metric(model), "macs": 1.0}


def run_lit(task, build, optimizer, seed, budget, shrink: bool = False) -> dict:
    """``shrink``: once the removals end, train the slim network (``ChannelSparsity.shrink``)."""
    seeded(seed)
    model = build(1.0)
    full = macs_of(build(1.0), task.example)
    opt = make_optimizer(optimizer, model, task.lr[optimizer])
    sparsity = lit.ChannelSparsity(model, task.example, target_macs=budget, total_steps=task.steps, optimizer=opt)

    def after_step(opt):
        sparsity.step()
        if shrink and sparsity.removals_done and not sparsity.finished:
            return sparsity.shrink(opt)
        return None

    start = time.perf_counter()
    model = train(task, model, optimizer, task.steps, seed, after_step=after_step, opt=opt)
    seconds = time.perf_counter() - start
    result = lit.prune(model, task.example, threshold=1e-9, round_to=1)
    return {"metric": task.metric(result.model), "macs": result.macs_after / full,
            "change": result.max_output_change, "unpruned_metric": task.metric(model), "train_s": round(seconds, 1)}


def run_lit_slim(task, build, optimizer, seed, budget) -> dict:
    return run_lit(task, build, optimizer, seed, budget, shrink=True)


def narrow_width(build, example, budget) -> float:
    full = macs_of(build(1.0), example)
    low, high = 0.02, 1.0
    for _ in range(20):
        middle = (low + high) / 2
        low, high = (middle, high) if macs_of(build(middle), example) <= budget * full else (low, middle)
    return low


def run_narrow(task, build, optimizer, seed, budget) -> dict:
    width = narrow_width(build, task.example, budget)
    seeded(seed)
    model = build(width)
    full = macs_of(build(1.0), task.example)
    train(task, model, optimizer, task.steps, seed)
    return {"metric": task.metric(model), "macs": macs_of(model, task.example) / full, "width": width}


def _tp_prune(task, model, ratio):
    import torch_pruning as tp

    pruner = tp.pruner.MetaPruner(model, task.example, importance=tp.importance.GroupMagnitudeImportance(p=2),
                                  pruning_ratio=ratio, global_pruning=True, max_pruning_ratio=0.95,
                                  ignored_layers=task.output_layers(model))
    pruner.step()
    return model


def run_torch_pruning(task, build, optimizer, seed, budget) -> dict:
    import torch_pruning as tp

    seeded(seed)
    model = build(1.0)
    full = macs_of(model, task.example)
    pruner = tp.pruner.GroupNormPruner(model, task.example, importance=tp.importance.GroupMagnitudeImportance(p=2),
                                       pruning_ratio=0.5, global_pruning=True, reg=5e-4,
                                       ignored_layers=task.output_layers(model))
    first = round(TP_SHARE * task.steps)
    train(task, model, optimizer, first, seed, before_step=lambda: pruner.regularize(model))
    low, high = 0.0, 0.95
    for _ in range(12):  # the smallest global ratio that meets the budget
        middle = (low + high) / 2
        if macs_of(_tp_prune(task, copy.deepcopy(model), middle), task.example) <= budget * full:
            high = middle
        else:
            low = middle
    _tp_prune(task, model, high)
    train(task, model, optimizer, task.steps - first, seed, first=first)
    return {"metric": task.metric(model), "macs": macs_of(model, task.example) / full}


RUNS = {"lit": run_lit, "lit_slim": run_lit_slim, "narrow": run_narrow, "torch_pruning": run_torch_pruning}
TASKS = {"digits": (digits_task, ("resnet", "mobilenet")), "pose": (pose_task, ("shg",))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", default=None, help="task/model pairs, e.g. digits/resnet pose/shg")
    parser.add_argument("--optimizers", nargs="*", default=["adam", "sgd"])
    parser.add_argument("--budgets", nargs="*", type=float, default=[0.5, 0.3])
    parser.add_argument("--runs", nargs="*", default=["none", *RUNS], choices=["none", *RUNS],
                        help="none: the model trained without sparsity (each row's reference)")
    parser.add_argument("--seeds", nargs="*", type=int, default=[0], help="every run once per seed; the table "
                        "shows the mean and the standard deviation")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None, help="append one JSON line per run here")
    parser.add_argument("--table", nargs="*", type=Path, default=None,
                        help="print the table of earlier --json files instead of training")
    args = parser.parse_args()
    if args.table:
        print_table([json.loads(line) for path in args.table for line in path.read_text().splitlines() if line])
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    records = []
    for task_name, (make_task, models) in TASKS.items():
        chosen = [m for m in models if args.only is None or f"{task_name}/{m}" in args.only]
        task = make_task() if chosen else None
        for model_name, optimizer, seed in itertools.product(chosen, args.optimizers, args.seeds):
            build = task.models[model_name]
            key = {"task": task_name, "model": model_name, "optimizer": optimizer, "seed": seed}
            if "none" in args.runs:
                records.append({**key, "run": "none", **run_base(task, build, optimizer, seed)})
                record(args.json, records[-1])
            for budget, run in itertools.product(args.budgets, [r for r in args.runs if r != "none"]):
                records.append({**key, "budget": budget, "run": run, **RUNS[run](task, build, optimizer, seed, budget)})
                record(args.json, records[-1])
                print(json.dumps(records[-1]), flush=True)
    print_table(records)


def record(path: Path | None, entry: dict) -> None:
    if path:
        with path.open("a") as f:
            f.write(json.dumps(entry) + "\n")


def _cell(results: list[dict], with_macs: bool = True) -> str:
    if not results:
        return "-"
    metrics = [r["metric"] for r in results]
    text = f"{statistics.mean(metrics):.1f}" + (f" ±{statistics.stdev(metrics):.1f}" if len(metrics) > 1 else "")
    return text + (f" ({100 * statistics.mean(r['macs'] for r in results):.0f}%)" if with_macs else "")


def print_table(records: list[dict]) -> None:
    """One row per task, model, optimizer and budget; each cell the mean over the seeds run (± their
    standard deviation), MACs left in brackets; the LIT change is the largest over the seeds."""
    def runs(key, run, budget=None):
        return [r for r in records if (r["task"], r["model"], r["optimizer"]) == key and r["run"] == run
                and (budget is None or r.get("budget") == budget)]

    print("| task | model | optimizer | MACs budget | seeds | no sparsity | LIT pruned (MACs left) | LIT output change "
          "| LIT slim (training time vs LIT) | narrow from scratch | Torch-Pruning + fine-tune |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    keys = list(dict.fromkeys((r["task"], r["model"], r["optimizer"]) for r in records))
    for key in keys:
        for budget in sorted({r["budget"] for r in records if "budget" in r and (r["task"], r["model"], r["optimizer"]) == key},
                             reverse=True):
            lit_runs = runs(key, "lit", budget)
            change = f"{max(r['change'] for r in lit_runs):.0e}" if lit_runs else "-"
            seeds = len(runs(key, "none"))
            print(f"| {' | '.join(key)} | {budget:.0%} | {seeds} | {_cell(runs(key, 'none'), False)} | {_cell(lit_runs)} | "
                  f"{change} | {_slim_cell(runs(key, 'lit_slim', budget), lit_runs)} | {_cell(runs(key, 'narrow', budget))} | "
                  f"{_cell(runs(key, 'torch_pruning', budget))} |")


def _slim_cell(slim: list[dict], masked: list[dict]) -> str:
    if not slim:
        return "-"
    seconds = {r["seed"]: r["train_s"] for r in masked}
    ratios = [r["train_s"] / seconds[r["seed"]] for r in slim if r["seed"] in seconds]
    return _cell(slim) + (f", {statistics.mean(ratios):.2f}x" if ratios else "")


if __name__ == "__main__":
    main()
