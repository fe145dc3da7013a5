"""What every rule module shares: the rule signature and two small argument checks."""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from torch import fx

from lit.graph.channels import Channels

if TYPE_CHECKING:
    from lit.graph.channel_graph import Builder

# A rule takes the walk's builder and an fx node and returns the Channels of the node's output (None: the
# output has no channels, e.g. x.shape). It accounts for *every* tensor operand: one it does not tie or map
# it freezes (Builder.keep).
Rule = Callable[["Builder", fx.Node], "Channels | None"]


def norm_dim(dim: int, rank: int) -> int:
    return dim % rank


def one_tensor_call(b: Builder, node: fx.Node) -> bool:
    """A module called on one tensor with channel ids, nothing else."""
    return len(node.args) == 1 and not node.kwargs and node.args[0] in b.chans


def along_channels(dim, chans: Channels | None, shape) -> bool:
    """Whether an op along ``dim`` mixes channels (None: PyTorch's implicit dim, often the channels)."""
    return not isinstance(dim, int) or chans is None or shape is None or norm_dim(dim, len(shape)) == chans.dim
