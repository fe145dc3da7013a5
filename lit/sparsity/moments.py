"""The optimizer's second-moment estimates refreshed when the removals end (``ChannelSparsity(optimizer=)``).

An Adam-family optimizer divides each step by the root of its running mean of squared gradients,
which with beta2 = 0.999 remembers about a thousand steps: at the end of the removals, the gradients of
the wider network the removals went through. Measured on the pose SHG (bench/sparsity_bench.py, 30% of
the MACs): that stale estimate held the recovery's steps down, 83.3 PCKh; replacing it with the mean
squared gradient of the last steps gave 89.6, clearing the whole state 89.7, zeroing the first moments
alone 83.3 (no change). The refresh keeps the first moments and the step counts, so the next steps are
not the jolt of a fresh optimizer (which cost a converged network up to 1.2 points on digits).

The window is the schedule's last removal interval, and at least the first moment's memory
(1 / (1 - beta1) steps): a first moment is then a weighted mean of the squared gradients' own steps, so
no step exceeds about the learning rate. Optimizers without a second moment (SGD) are left alone.
"""
from __future__ import annotations

import torch

SECOND_MOMENTS = ("exp_avg_sq", "max_exp_avg_sq")  # Adam, AdamW, NAdam, RAdam; amsgrad's running maximum


def refresh_window(optimizer: torch.optim.Optimizer, removal_interval: int) -> int:
    """Steps of squared gradients to average: 0 for an optimizer without betas (nothing to refresh)."""
    betas = [group["betas"][0] for group in optimizer.param_groups if "betas" in group]
    if not betas:
        return 0
    return max(removal_interval, round(1.0 / (1.0 - max(betas))))


class GradientSquares:
    """The mean squared gradient of every parameter ``optimizer`` trains, over the steps ``add`` sees."""

    def __init__(self) -> None:
        self.sums: dict[torch.Tensor, torch.Tensor] = {}
        self.count = 0

    def add(self, optimizer: torch.optim.Optimizer) -> None:
        with torch.no_grad():
            for group in optimizer.param_groups:
                for parameter in group["params"]:
                    if parameter.grad is not None:
                        square = parameter.grad.detach().square()
                        if parameter in self.sums:
                            self.sums[parameter].add_(square)
                        else:
                            self.sums[parameter] = square.clone()
        self.count += 1

    def refresh(self, optimizer: torch.optim.Optimizer) -> int:
        """Set each second-moment estimate so that, bias-corrected, it is this mean. Returns how many were."""
        refreshed = 0
        with torch.no_grad():
            for group in optimizer.param_groups:
                beta2 = group.get("betas", (0.0, 0.0))[1]
                for parameter in group["params"]:
                    state = optimizer.state.get(parameter, {})
                    if parameter not in self.sums or "step" not in state:
                        continue
                    corrected = self.sums[parameter] / self.count * (1.0 - beta2 ** float(state["step"]))
                    for key in SECOND_MOMENTS:
                        if key in state and state[key].shape == corrected.shape:
                            state[key].copy_(corrected)
                            refreshed += 1
        return refreshed
