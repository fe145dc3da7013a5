"""Train LIT's Stacked Hourglass on the synthetic depth + IR pose data; save a LIT checkpoint.

    python examples/train_shg.py --steps 1255 --target-macs 0.15 -o /tmp/shg.pt
    python examples/train_shg.py --config thesis --size 256 ...   # the thesis-size network (slow on CPU)

--target-macs trains with lit.sparsity: the library's schedule removes whole channel classes
(exact zeros) until a prune would leave at most that share of the MACs, then lets the network
recover; `lit prune --thresh 0.05` afterwards changes nothing. The schedule is in optimizer
steps, so --target-macs needs --steps.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from lit.formats.checkpoint import save_model_checkpoint  # noqa: E402
from lit.models.hourglass import StackedHourglass  # noqa: E402
from lit.sparsity import ChannelSparsity  # noqa: E402

from examples.synthetic_pose import PoseDataset  # noqa: E402

CONFIGS = {
    "small": dict(in_channels=2, joints=8, stacks=1, depth=4, features=128, blocks=1, stem=32),
    "thesis": dict(in_channels=2, joints=8, stacks=1, depth=4, features=256, blocks=1, stem=64),
}
HEATMAP_GAIN = 1000.0  # MSE of [0, 1] heatmaps is tiny; this keeps the loss readable next to the penalty


def heatmap_loss(model: nn.Module, images: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    outputs = model.forward_stacks(images) if hasattr(model, "forward_stacks") else [model(images)]
    return sum(nn.functional.mse_loss(out, targets) for out in outputs) * HEATMAP_GAIN


def train(model: nn.Module, *, steps: int | None = None, minutes: float | None = None, batch_size: int = 16,
          lr: float = 2e-3, target_macs: float | None = None, seed: int = 0,
          size: int = 128, log_every: int = 25) -> dict:
    """Adam with cosine decay over `steps` (or as many as fit in `minutes`), with lit.sparsity's schedule
    towards `target_macs` when given (it needs `steps`). Returns a small history."""
    if target_macs is not None and steps is None:
        raise ValueError("the sparsity schedule is in optimizer steps: give steps with target_macs")
    torch.manual_seed(seed)
    data = torch.utils.data.DataLoader(PoseDataset(10**9, seed, size), batch_size=batch_size, shuffle=False,
                                       num_workers=1, persistent_workers=True, prefetch_factor=4)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    example = torch.zeros(1, model_inputs(model), size, size)
    channels = (ChannelSparsity(model, example, target_macs=target_macs, total_steps=steps, optimizer=optimizer)
                if target_macs else None)
    budget = minutes * 60 if minutes else None
    planned = steps or 10**9
    start, history, step = time.monotonic(), [], 0
    model.train()
    for images, targets, _ in data:
        elapsed = time.monotonic() - start
        if step >= planned or (budget and elapsed > budget):
            break
        progress = min(1.0, step / planned if steps else elapsed / budget)
        for group in optimizer.param_groups:
            group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * progress))
        task = heatmap_loss(model, images, targets)
        optimizer.zero_grad(set_to_none=True)
        task.backward()
        optimizer.step()
        if channels:
            channels.step()
        step += 1
        if step % log_every == 0 or step == 1:
            loss = float(task.detach())
            row = {"step": step, "loss": loss, "seconds": round(elapsed, 1)}
            line = f"step {step} loss {loss:.3f}"
            if channels:
                now = channels.summary()
                row.update(zero_share=round(now.zero_share, 4), macs_if_pruned=now.macs_if_pruned / now.macs_before)
                line += f", {now}"
            history.append(row)
            bar = "#" * int(30 * progress)
            print(f"\r[{bar:30}] {line} {elapsed / 60:.1f} min", end="\n" if os.environ.get("LIT_LOG_LINES") else "", flush=True)
    print()
    model.eval()
    return {"steps": step, "seconds": round(time.monotonic() - start, 1), "history": history,
            "sparsity": str(channels.summary()) if channels else None}


def model_inputs(model: nn.Module) -> int:
    return next(m for m in model.modules() if isinstance(m, nn.Conv2d)).in_channels


def main() -> None:
    from examples.evaluate import evaluate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=sorted(CONFIGS), default="small")
    parser.add_argument("--size", type=int, default=128, help="input size (the thesis used 256)")
    parser.add_argument("--minutes", type=float, default=12.0)
    parser.add_argument("--steps", type=int, default=None, help="fixed step count instead of --minutes")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--target-macs", type=float, default=None,
                        help="train with lit.sparsity towards this share of the MACs left (needs --steps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("-o", "--output", type=Path, required=True)
    args = parser.parse_args()
    if args.target_macs is not None and args.steps is None:
        parser.error("--target-macs needs --steps: lit.sparsity's schedule is in optimizer steps")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    model = StackedHourglass(**CONFIGS[args.config])
    print(f"{args.config} SHG: {sum(p.numel() for p in model.parameters()):,} parameters, input 2x{args.size}x{args.size}")
    log = train(model, steps=args.steps, minutes=None if args.steps else args.minutes, batch_size=args.batch,
                lr=args.lr, target_macs=args.target_macs, seed=args.seed, size=args.size)
    result = evaluate(model, 400, args.size)
    print(f"validation (400 samples): PCKh@0.5 {result['pckh@0.5']:.1f}%, median error {result['median_error']:.3f}")
    meta = {"command": "python " + " ".join(sys.argv), "seed": args.seed, "steps": log["steps"],
            "train_seconds": log["seconds"], "pckh@0.5": result["pckh@0.5"], "median_error": result["median_error"],
            "target_macs": args.target_macs,
            "sparsity_summary": log["sparsity"], "data": "examples/synthetic_pose.py"}
    save_model_checkpoint(model, args.output, (1, 2, args.size, args.size), meta)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
