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


def test_two_threads_prune_at_once_and_get_what_each_gets_alone():
    """Nothing process-wide is shared between two prunes: the same results in two threads as one by one."""
    import lit

    from zoo import TinyMobileNetV2, TinyUNet

    def planted(cls, seed):
        torch.manual_seed(seed)
        model = cls().eval()
        with torch.no_grad():
            for m in model.modules():
                if isinstance(m, nn.Conv2d) and m.groups == 1 and m.in_channels > 3:
                    m.weight[:, : m.in_channels // 4] = 0
        return model

    models = [planted(TinyMobileNetV2, 0), planted(TinyUNet, 1)]
    x = torch.randn(1, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    alone = [lit.prune(m, x, 1e-6, 1).params_after for m in models]
    together: list = [None, None]

    def work(k):
        try:
            together[k] = lit.prune(models[k], x, 1e-6, 1).params_after
        except Exception as exc:  # reported in the assertion below, not lost in the thread
            together[k] = f"{type(exc).__name__}: {exc}"

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert together == alone and alone[0] < sum(p.numel() for p in models[0].parameters())


def test_the_onnx_op_session_cache_is_bounded():
    from lit.onnx.runtime import BoundedCache

    cache = BoundedCache(2)
    made = [cache.get(k, lambda k=k: object()) for k in "abc"]
    assert len(cache) == 2 and cache.get("c", object) is made[2] and cache.get("a", lambda: "new") == "new"
