"""LIT's tracing leaves other threads' forwards alone: torch.fx patches ``nn.Module.__call__`` and
``__getattr__`` for the whole process while it traces, and the viewer runs one page's model while another
page's export may still be tracing (a forward there failed with "module is not installed as a submodule")."""
import threading

import torch
from torch import nn

from lit.graph.tracing import trace

X = torch.randn(1, 3, 8, 8, generator=torch.Generator().manual_seed(0))


class RunsOthersWhileTraced(nn.Module):
    """While its forward is traced, another thread runs a module of this model and one of another model."""

    def __init__(self, other: nn.Module):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3)
        self.other = [other]  # not a submodule: the other thread's model
        self.seen: dict[str, object] = {}

    def forward(self, x):
        def run():
            with torch.no_grad():
                self.seen["own"] = self.conv(X)
                self.seen["other"] = self.other[0](X)

        worker = threading.Thread(target=run)
        worker.start()
        worker.join()
        return torch.relu(self.conv(x))


def test_a_forward_in_another_thread_runs_for_real_while_lit_traces():
    other = nn.Sequential(nn.Conv2d(3, 5, 3), nn.ReLU()).eval()
    model = RunsOthersWhileTraced(other).eval()
    gm = trace(model, X)
    with torch.no_grad():
        assert torch.equal(model.seen["own"], model.conv(X)) and torch.equal(model.seen["other"], other(X))
    assert [n.target for n in gm.graph.nodes if n.op == "call_module"] == ["conv"]  # one call: the trace's own
