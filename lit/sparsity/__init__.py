"""Sparsity training (docs/design.md, "Sparsity training"): make a model trained the usual way prunable.

    sparsity = lit.ChannelSparsity(model, example, target_macs=0.3, total_steps=len(loader) * epochs,
                                   optimizer=optimizer)   # its state is cleared when the removals end
    for images, labels in loader:           # any loop, optimizer and learning-rate schedule
        ...
        optimizer.step()
        sparsity.step()                     # after every optimizer step
        if sparsity.removals_done and not sparsity.finished:
            model = sparsity.shrink(optimizer)  # optional: the recovery trains the slim network
    slim = lit.prune(model.eval(), example, threshold=1e-9)   # exact: the removed classes are zero

Modules: ``base`` (what both methods share), ``training`` (``ChannelSparsity``: the schedule),
``schedule`` (when classes go), ``budget`` (what a prune would leave), ``classes`` (the tensor entries
of each channel class), ``shrink`` (the slim network and the optimizer moved onto it), ``proximal``
(``ChannelPenalty``: the fixed-strength expert mode), ``record`` (the rounding and budget a training records on
the model for ``lit prune``), ``trainers`` (callbacks for the trainers people
use: Ultralytics, Lightning).
"""
from lit.sparsity.base import SparsitySummary
from lit.sparsity.proximal import ChannelPenalty
from lit.sparsity.trainers import lightning_callback, ultralytics_callbacks
from lit.sparsity.training import ChannelSparsity

__all__ = ["ChannelPenalty", "ChannelSparsity", "SparsitySummary", "lightning_callback", "ultralytics_callbacks"]
