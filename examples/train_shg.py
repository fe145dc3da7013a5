"""Train LIT's Stacked Hourglass on the synthetic depth + IR pose data; save a LIT checkpoint.

    python examples/train_shg.py --minutes 13 --sparsity 1 -o lit/data/example_shg.pt
    python examples/train_shg.py --config thesis --size 256 ...   # the thesis-size network (slow on CPU)

--sparsity applies group-L1 (group lasso) to every convolution's input-channel weight
slices as a proximal step after each update (group soft-thresholding by lr * sparsity), so
channels the task does not need end with exactly zero weights: exactly what LIT's channel
significance sees, and what `lit prune` then removes without changing the output.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from examples.synthetic_pose import PoseDataset  # noqa: E402
from lit.checkpoint import save_model_checkpoint  # noqa: E402
from lit.models.hourglass import StackedHourglass  # noqa: E402

CONFIGS = {
    "small": dict(in_channels=2, joints=8, stacks=1, depth=4, features=128, blocks=1, stem=32),
    "thesis": dict(in_channels=2, joints=8, stacks=1, depth=4, features=256, blocks=1, stem=64),
}
HEATMAP_GAIN = 1000.0  # MSE of [0, 1] heatmaps is tiny; this keeps the loss readable next to the penalty


def _sparse_convs(model: nn.Module) -> list[nn.Conv2d]:
    """Convs whose input channels may be driven to zero: not those reading the model input, and not
    the heatmap layer (the last conv), whose inputs are all the network has left to say."""
    convs = [m for m in model.modules() if isinstance(m, nn.Conv2d) and m.groups == 1]
    return [m for m in convs[:-1] if m.in_channels > 2]


def group_lasso(model: nn.Module) -> float:
    """Sum over convs of the L2 norm of each input channel's weights."""
    with torch.no_grad():
        return float(sum(m.weight.flatten(2).norm(dim=(0, 2)).sum() for m in _sparse_convs(model)))


@torch.no_grad()
def group_soft_threshold(model: nn.Module, amount: float) -> None:
    """Proximal step of group lasso: shrink each input channel's weights by `amount` in L2 norm."""
    for conv in _sparse_convs(model):
        norms = conv.weight.flatten(2).norm(dim=(0, 2)).clamp_min(1e-12)
        conv.weight.mul_((1 - amount / norms).clamp_min(0).reshape(1, -1, *[1] * (conv.weight.dim() - 2)))


def heatmap_loss(model: nn.Module, images: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    outputs = model.forward_stacks(images) if hasattr(model, "forward_stacks") else [model(images)]
    return sum(nn.functional.mse_loss(out, targets) for out in outputs) * HEATMAP_GAIN


def train(model: nn.Module, *, steps: int | None = None, minutes: float | None = None, batch_size: int = 16,
          lr: float = 2e-3, sparsity: float = 0.0, seed: int = 0, size: int = 128, log_every: int = 25) -> dict:
    """Adam with cosine decay over `steps` (or as many as fit in `minutes`). Returns a small history."""
    torch.manual_seed(seed)
    data = torch.utils.data.DataLoader(PoseDataset(10**9, seed, size), batch_size=batch_size, shuffle=False,
                                       num_workers=1, persistent_workers=True, prefetch_factor=4)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    budget = minutes * 60 if minutes else None
    planned = steps or 10**9
    start, history, step = time.monotonic(), [], 0
    model.train()
    for images, targets, _ in data:
        elapsed = time.monotonic() - start
        if step >= planned or (budget and elapsed > budget):
            break
        progress = step / planned if steps else elapsed / budget
        for group in optimizer.param_groups:
            group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
        task = heatmap_loss(model, images, targets)
        optimizer.zero_grad(set_to_none=True)
        task.backward()
        optimizer.step()
        if sparsity:
            group_soft_threshold(model, optimizer.param_groups[0]["lr"] * sparsity)
        step += 1
        if step % log_every == 0 or step == 1:
            norm = group_lasso(model)
            loss = float(task.detach())
            history.append({"step": step, "loss": loss, "group_norm": norm, "seconds": round(elapsed, 1)})
            bar = "#" * int(30 * min(progress, 1.0))
            print(f"\r[{bar:30}] step {step} loss {loss:.3f} group norm {norm:.1f} "
                  f"{elapsed / 60:.1f} min", end="", flush=True)
    print()
    model.eval()
    return {"steps": step, "seconds": round(time.monotonic() - start, 1), "history": history}


def main() -> None:
    from examples.evaluate import evaluate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=sorted(CONFIGS), default="small")
    parser.add_argument("--size", type=int, default=128, help="input size (the thesis used 256)")
    parser.add_argument("--minutes", type=float, default=12.0)
    parser.add_argument("--steps", type=int, default=None, help="fixed step count instead of --minutes")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--sparsity", type=float, default=0.0, help="group-L1 proximal coefficient (0: off)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("-o", "--output", type=Path, required=True)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    model = StackedHourglass(**CONFIGS[args.config])
    print(f"{args.config} SHG: {sum(p.numel() for p in model.parameters()):,} parameters, input 2x{args.size}x{args.size}")
    log = train(model, steps=args.steps, minutes=None if args.steps else args.minutes, batch_size=args.batch,
                lr=args.lr, sparsity=args.sparsity, seed=args.seed, size=args.size)
    result = evaluate(model, 400, args.size)
    print(f"validation (400 samples): PCKh@0.5 {result['pckh@0.5']:.1f}%, median error {result['median_error']:.3f}")
    meta = {"command": "python " + " ".join(sys.argv), "seed": args.seed, "steps": log["steps"],
            "train_seconds": log["seconds"], "pckh@0.5": result["pckh@0.5"], "median_error": result["median_error"],
            "sparsity": args.sparsity, "data": "examples/synthetic_pose.py"}
    save_model_checkpoint(model, args.output, (1, 2, args.size, args.size), meta)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
