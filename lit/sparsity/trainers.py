"""Sparsity inside the trainers people use, without patching them (issue 29): Ultralytics and Lightning.

``ultralytics_callbacks``: for ``yolo train`` (Ultralytics' trainer keeps an EMA copy of the weights and
saves that copy; it may accumulate gradients and use AMP)::

    model = YOLO("yolov8n.pt")
    for event, callback in lit.sparsity.ultralytics_callbacks(target_macs=0.5).items():
        model.add_callback(event, callback)
    model.train(data="my.yaml", epochs=100)     # best.pt: whole channel classes at exact zeros, EMA included
    # lit prune runs/detect/train/weights/best.pt --trust-pickle --input-shape 1,3,640,640 --thresh 1e-9
    # (at the rounding the training planned with, recorded in the checkpoint: lit.sparsity.record)

The callbacks read the trainer's attributes by name (``model``, ``optimizer``, ``train_loader``,
``accumulate``, ``epochs``, ``ema``, ``args.imgsz``); Ultralytics (AGPL-3.0) is never imported here.
``ChannelSparsity.step`` runs as a post-hook of the optimizer's ``step`` (so it sees the gradients before
the trainer clears them, and a step AMP skips is no step), and after every batch the classes at zero are
zeroed in the EMA too (the EMA of a zero is not zero).
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch

from lit.sparsity.record import ATTRIBUTE, recorded
from lit.sparsity.training import ChannelSparsity


def ultralytics_callbacks(target_macs: float | None = None, *, target_params: float | None = None,
                          **options) -> dict[str, Callable]:
    """Ultralytics trainer callbacks (event -> function) that train toward ``target_macs`` (or
    ``target_params``), a share of the original's, with ``lit.ChannelSparsity`` (``options`` go to it).
    The sparsity object is at ``callbacks["on_train_end"].sparsity`` once training has started."""
    hooks: list = []  # the optimizer post-hook, removed at the end

    def on_pretrain_routine_end(trainer) -> None:
        model = getattr(trainer.model, "module", trainer.model)  # DDP
        size = trainer.args.imgsz
        height, width = (size, size) if isinstance(size, int) else tuple(size)
        channels = int((getattr(trainer, "data", None) or {}).get("channels", 3))
        example = torch.randn(1, channels, height, width, device=next(model.parameters()).device)
        steps_per_epoch = math.ceil(len(trainer.train_loader) / max(1, int(trainer.accumulate)))
        total = steps_per_epoch * (int(trainer.epochs) - int(getattr(trainer, "start_epoch", 0)))
        sparsity = ChannelSparsity(model, example, target_macs, target_params=target_params,
                                   total_steps=max(1, total), optimizer=trainer.optimizer, **options)
        on_train_end.sparsity = sparsity
        hooks.append(trainer.optimizer.register_step_post_hook(
            lambda optimizer, args, kwargs: sparsity.after_optimizer_step()))  # a step AMP skips runs no hook

    def on_train_batch_end(trainer) -> None:
        ema = getattr(getattr(trainer, "ema", None), "ema", None)
        if ema is not None and on_train_end.sparsity is not None:
            on_train_end.sparsity.zero_copy(ema)

    def on_train_end(trainer) -> None:
        while hooks:
            hooks.pop().remove()

    on_train_end.sparsity = None
    return {"on_pretrain_routine_end": on_pretrain_routine_end, "on_train_batch_end": on_train_batch_end,
            "on_train_end": on_train_end}


def lightning_callback(example: torch.Tensor, target_macs: float | None = None, *,
                       target_params: float | None = None, **options):
    """A PyTorch Lightning callback that trains the LightningModule toward ``target_macs`` (or
    ``target_params``) with ``lit.ChannelSparsity``: ``Trainer(callbacks=[lit.sparsity.lightning_callback(
    example, target_macs=0.5)])``. ``example``: one input batch of the module's ``forward``. The step count is
    Lightning's own ``estimated_stepping_batches`` (gradient accumulation included); the checkpoints
    Lightning writes hold the exact zeros. Lightning is imported when this is called, never by ``lit``."""
    from lightning.pytorch import Callback

    class ChannelSparsityCallback(Callback):
        def __init__(self):
            super().__init__()
            self.sparsity: ChannelSparsity | None = None
            self.hooks: list = []  # the optimizer post-hook, removed at the end

        def on_train_start(self, trainer, pl_module) -> None:
            total = trainer.estimated_stepping_batches
            optimizers = list(trainer.optimizers)
            self.sparsity = ChannelSparsity(pl_module, example.to(pl_module.device), target_macs,
                                            target_params=target_params,
                                            total_steps=max(1, int(total)) if math.isfinite(total) else None,
                                            optimizer=optimizers[0] if len(optimizers) == 1 else None, **options)
            self.hooks = [optimizers[0].register_step_post_hook(  # one step per optimizer step, accumulation or not
                lambda optimizer, args, kwargs: self.sparsity.after_optimizer_step())] if len(optimizers) == 1 else []

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            if not self.hooks:  # several optimizers: a step is a batch after which the parameters changed
                self.sparsity.step()

        def on_train_end(self, trainer, pl_module) -> None:
            while self.hooks:
                self.hooks.pop().remove()

        def state_dict(self) -> dict:  # saved in the .ckpt: `lit prune` reads the rounding back (lit.sparsity.record)
            found = recorded(self.sparsity.model) if self.sparsity is not None else None
            return {ATTRIBUTE: found} if found else {}

    return ChannelSparsityCallback()
