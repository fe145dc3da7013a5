"""What sparsity training costs in time (issue 40: <= 10% extra epoch time): Ultralytics' own trainer on yolov8n
from its yaml (synthetic detection set, tests/yolo_models.write_dataset), dense and with
``lit.sparsity.ultralytics_callbacks(target_macs=0.5)``, the same settings, runs alternating (dense, LIT, dense,
LIT...) in one process; and a plain loop (the user's own) on the default SHG with ``lit.ChannelSparsity``, dense
and LIT steps alternating in blocks; and Lightning's Trainer on the SHG with ``lit.sparsity.lightning_callback``.

    python bench/sparsity_overhead_bench.py [--epochs 4] [--pairs 2] [--imgsz 128] [--loop-steps 200]
    python bench/sparsity_overhead_bench.py --only lightning [--lightning-steps 20]   (Lightning: a bench extra)

Prints, per setting, the median epoch (or step) time of each and their ratio, and where LIT's time went: its
set-up (the trace and channel graph, once), ``step()`` (the optimizer post-hook: gradient samples, removals,
keeping removed classes at zero), at the schedule's 50 removals and at every other step, and ``zero_copy`` (the
EMA kept at zero after every batch); and from those parts the extra time of trainings of 1,000 to 100,000 steps
(a short run holds all 50 removals in few steps, so its own ratio is the worst case). CPU, 2 threads; run
it on an otherwise idle machine. The first epoch of a run holds Ultralytics' own warm-up, so epoch medians skip it.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import lit  # noqa: E402
from lit.sparsity.base import ChannelTraining  # noqa: E402

import yolo_models  # noqa: E402
from model_zoo import import_vision  # noqa: E402

SPENT: dict[str, float] = {}
STEPS: dict[str, list[float]] = {"removal": [], "other": []}  # step() calls, by whether the schedule removed


def timed(name: str, function):
    def wrapper(*args, **kwargs):
        removes = name == "step" and args[0].schedule.removes_at(args[0].steps + 1)
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            spent = time.perf_counter() - start
            SPENT[name] = SPENT.get(name, 0.0) + spent
            if name == "step":
                STEPS["removal" if removes else "other"].append(spent)
    return wrapper


def projection(dense_step_s: float, setup_s: float, removal_s: float, other_s: float, per_batch_s: float) -> str:
    """LIT's extra time over a training of T optimizer steps, from the parts measured: the set-up once, the
    schedule's removals (50 in all, whatever T: lit.sparsity.schedule.UPDATES), and every other step."""
    from lit.sparsity.schedule import UPDATES

    parts = []
    for total in (1_000, 10_000, 100_000):
        extra = setup_s + (UPDATES + 1) * removal_s + total * (other_s + per_batch_s)
        parts.append(f"{total:,} steps: +{100 * extra / (total * dense_step_s):.1f}%")
    return "; ".join(parts)


def ultralytics_epochs(data: Path, folder: Path, run: str, epochs: int, imgsz: int, sparse: bool) -> list[float]:
    from ultralytics import YOLO

    model, epoch_times, started = YOLO("yolov8n.yaml"), [], []
    callbacks = lit.sparsity.ultralytics_callbacks(target_macs=0.5) if sparse else {}
    for event, callback in callbacks.items():
        model.add_callback(event, timed("set-up" if event == "on_pretrain_routine_end" else event, callback))
    model.add_callback("on_train_epoch_start", lambda trainer: started.append(time.perf_counter()))
    model.add_callback("on_train_epoch_end", lambda trainer: epoch_times.append(time.perf_counter() - started[-1]))
    with yolo_models.quiet(), yolo_models.pure_torch_nms():
        model.train(data=str(data), epochs=epochs, imgsz=imgsz, batch=8, nbs=8, workers=0, device="cpu", val=False,
                    project=str(folder), name=run, exist_ok=True, plots=False, amp=False, verbose=False, seed=0)
    return epoch_times


def ultralytics_rows(args) -> None:
    import_vision("torchvision")
    SPENT.clear()
    STEPS["removal"].clear()
    STEPS["other"].clear()
    with tempfile.TemporaryDirectory() as folder:
        data = yolo_models.write_dataset(Path(folder) / "data", images=args.images)
        dense, sparse = [], []
        for pair in range(args.pairs):
            dense += ultralytics_epochs(data, Path(folder), f"dense{pair}", args.epochs, args.imgsz, False)[1:]
            sparse += ultralytics_epochs(data, Path(folder), f"lit{pair}", args.epochs, args.imgsz, True)[1:]
    d, s = statistics.median(dense), statistics.median(sparse)
    steps = args.pairs * args.epochs * -(-args.images // 8)
    removal = statistics.median(STEPS["removal"]) if STEPS["removal"] else 0.0
    other = statistics.median(STEPS["other"]) if STEPS["other"] else 0.0
    per_batch = SPENT.get("on_train_batch_end", 0) / steps
    setup = SPENT.get("set-up", 0) / args.pairs
    print(f"| Ultralytics, yolov8n {args.imgsz}px, batch 8, {args.images} images, {args.epochs} epochs | {d:.2f} s/epoch "
          f"| {s:.2f} s/epoch | {s / d:.3f}x (this run's {steps // args.pairs} steps hold all 50 removals) | set-up "
          f"{setup:.2f} s; step() {1e3 * removal:.1f} ms at a removal, {1e3 * other:.2f} ms otherwise; zero_copy "
          f"{1e3 * per_batch:.2f} ms/batch. Projected: "
          f"{projection(d / -(-args.images // 8), setup, removal, other, per_batch)} |", flush=True)


def loop_rows(args) -> None:
    from lit.models.hourglass import DEFAULT_INPUT_SHAPE, StackedHourglass

    torch.manual_seed(0)
    shape = (4, *DEFAULT_INPUT_SHAPE[1:])
    x = torch.randn(shape)
    models = {"dense": StackedHourglass().train(), "LIT": StackedHourglass().train()}
    optimizers = {k: torch.optim.Adam(m.parameters(), lr=1e-3) for k, m in models.items()}
    start = time.perf_counter()
    sparsity = lit.ChannelSparsity(models["LIT"], x[:1], target_macs=0.5, total_steps=args.loop_steps,
                                   optimizer=optimizers["LIT"])
    setup = time.perf_counter() - start
    times = {k: [] for k in models}
    in_step = []
    block = 10
    for first in range(0, args.loop_steps, block):  # blocks of steps, dense and LIT in turn
        for name, model in models.items():
            for _ in range(min(block, args.loop_steps - first)):
                begin = time.perf_counter()
                optimizers[name].zero_grad()
                model(x).square().mean().backward()
                optimizers[name].step()
                if name == "LIT":
                    middle = time.perf_counter()
                    sparsity.step()
                    in_step.append(time.perf_counter() - middle)
                times[name].append(time.perf_counter() - begin)
    d, s = statistics.median(times["dense"]), statistics.median(times["LIT"])
    total_d, total_s = sum(times["dense"]), sum(times["LIT"])
    print(f"| plain loop, default SHG, batch 4, Adam, {args.loop_steps} steps | {1e3 * d:.1f} ms/step "
          f"(total {total_d:.1f} s) | {1e3 * s:.1f} ms/step (total {total_s:.1f} s) | {s / d:.3f}x median, "
          f"{total_s / total_d:.3f}x total | set-up {setup:.2f} s, step() median {1e3 * statistics.median(in_step):.1f}"
          f" ms, max {1e3 * max(in_step):.0f} ms |", flush=True)


def lightning_rows(args) -> None:
    """Lightning's Trainer on the default SHG (batch 4, Adam, synthetic heatmap targets), dense and with
    ``lit.sparsity.lightning_callback(target_macs=0.5)``, runs alternating; epoch medians without each run's first."""
    import_vision("torchvision")  # Lightning's torchmetrics imports it
    import lightning.pytorch as pl
    import torch.nn.functional as F

    from lit.models.hourglass import DEFAULT_INPUT_SHAPE, StackedHourglass

    class Heatmaps(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.net = StackedHourglass()

        def forward(self, x):
            return self.net(x)

        def training_step(self, batch, batch_idx):
            x, y = batch
            out = self(x)
            return F.mse_loss(out, y.expand_as(out))

        def configure_optimizers(self):
            return torch.optim.Adam(self.parameters(), lr=1e-3)

    class EpochClock(pl.Callback):
        def __init__(self):
            self.times: list[float] = []

        def on_train_epoch_start(self, trainer, pl_module):
            self.start = time.perf_counter()

        def on_train_epoch_end(self, trainer, pl_module):
            self.times.append(time.perf_counter() - self.start)

    generator = torch.Generator().manual_seed(0)
    images = torch.randn(4 * args.lightning_steps, *DEFAULT_INPUT_SHAPE[1:], generator=generator)
    with torch.no_grad():
        target = torch.rand(1, *StackedHourglass()(images[:1]).shape[1:], generator=generator)
    data = torch.utils.data.TensorDataset(images, target.expand(len(images), *target.shape[1:]).clone())
    epochs: dict[str, list[float]] = {"dense": [], "LIT": []}
    for _ in range(args.pairs):
        for name in epochs:
            torch.manual_seed(0)
            clock = EpochClock()
            callbacks = [clock] + ([lit.sparsity.lightning_callback(images[:1], target_macs=0.5)] if name == "LIT"
                                   else [])
            with tempfile.TemporaryDirectory() as folder:
                trainer = pl.Trainer(max_epochs=args.epochs, callbacks=callbacks, default_root_dir=folder, logger=False,
                                     enable_progress_bar=False, enable_model_summary=False, enable_checkpointing=False,
                                     accelerator="cpu")
                trainer.fit(Heatmaps(), torch.utils.data.DataLoader(data, batch_size=4))
            epochs[name].extend(clock.times[1:])
    d, s = statistics.median(epochs["dense"]), statistics.median(epochs["LIT"])
    print(f"| Lightning Trainer, default SHG, batch 4, Adam, {args.lightning_steps} steps/epoch, {args.epochs} epochs "
          f"x {args.pairs} | {d:.2f} s/epoch | {s:.2f} s/epoch | {s / d:.3f}x | epoch medians without each run's "
          f"first |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--imgsz", type=int, default=128)
    parser.add_argument("--images", type=int, default=64)
    parser.add_argument("--loop-steps", type=int, default=200)
    parser.add_argument("--lightning-steps", type=int, default=20)
    parser.add_argument("--only", choices=("ultralytics", "loop", "lightning"), default=None)
    args = parser.parse_args()
    torch.set_num_threads(2)
    hooked = "after_optimizer_step" if hasattr(ChannelTraining, "after_optimizer_step") else "step"  # (older LIT)
    setattr(ChannelTraining, hooked, timed("step", getattr(ChannelTraining, hooked)))
    print("| setting | dense | with lit.sparsity | ratio | where LIT's time went |")
    print("|---|---|---|---|---|")
    if args.only in (None, "loop"):
        loop_rows(args)
    if args.only in (None, "lightning"):
        lightning_rows(args)
    if args.only in (None, "ultralytics"):
        ultralytics_rows(args)


if __name__ == "__main__":
    main()
