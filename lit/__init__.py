"""LIT, the Layer Inspection Tool: weight significance, pruning and BatchNorm merging for CNNs.

The public API (the CLI is a thin layer over it)::

    import lit
    loaded = lit.load("model.pt")                        # LoadedModel: .module, .input_shape, .layers()
    reports = lit.analyze(loaded)                        # [LayerReport]: A.4 significance per layer
    seen = lit.inspect("model.onnx")                     # Inspection: A.4 beside what lit.prune keeps, any door
    result = lit.prune(model, example, 0.05, round_to=8) # PruneResult, proved exact by its self-check
    model2 = lit.apply_plan(MyNet(), result.plan)        # reshape your own model to load pruned weights
    merged = lit.merge(result.model, example)            # MergeResult: BatchNorm folded
    lit.export_onnx(merged.model, example, "m.onnx")     # exporter folding off, dynamic batch
    rows = lit.check_onnx(result.model, "m.onnx")        # [OutputComparison], like `lit check`
    sparsity = lit.ChannelSparsity(model, example, target_macs=0.3, total_steps=N, optimizer=opt)  # .step() after opt.step()
    rules = lit.register_rule(MyScale, lit.rules.per_channel_module)  # a new rule table: pass it as rules=
    print(lit.explain(model, example, rules=rules))      # each node's channel classes and why kept

`lit.prune`, `lit.merge`, `lit.load` and `lit.explain` are the functions; the code lives in stage packages
(docs/design.md, "Layers of the code"): lit.formats, lit.graph, lit.rules, lit.plan, lit.apply, lit.cost,
lit.onnx, lit.sparsity.
Every call leaves the caller's model as it was: weights, buffers, hooks and mode.
"""

__version__ = "0.1.0"

from lit.api import (  # noqa: E402
    EXAMPLE_MODEL,
    analyze,
    check_onnx,
    inspect,
    merge,
    prune,  # noqa: E402  (every door: module, ModelProto, path)
)
from lit.apply.batchnorm_merge import MergeResult  # noqa: E402
from lit.apply.pruning import PruneResult  # noqa: E402
from lit.apply.self_check import SelfCheck  # noqa: E402
from lit.apply.surgery import apply_plan  # noqa: E402
from lit.cost.inspection import Inspection, LayerReport  # noqa: E402
from lit.errors import CheckFailed, LitBug, LitError  # noqa: E402
from lit.formats.checkpoint import save_model_checkpoint as save_checkpoint  # noqa: E402
from lit.formats.loaded import LoadedModel  # noqa: E402
from lit.formats.registry import load  # noqa: E402
from lit.formats.user_code import build_architecture, with_architecture  # noqa: E402
from lit.onnx.io import OutputComparison  # noqa: E402
from lit.onnx.io import export as export_onnx
from lit.plan.budget import Budget  # noqa: E402
from lit.plan.explain import Explanation, explain  # noqa: E402
from lit.plan.macs import count_params  # noqa: E402
from lit.plan.prune_plan import PrunePlan  # noqa: E402
from lit.rules import register_rule  # noqa: E402
from lit.significance import Significance, significance  # noqa: E402
from lit.sparsity import ChannelSparsity, SparsitySummary  # noqa: E402

__all__ = [
    "__version__", "EXAMPLE_MODEL",
    "load", "LoadedModel", "build_architecture", "with_architecture", "save_checkpoint",
    "analyze", "inspect", "Inspection", "LayerReport", "significance", "Significance",
    "prune", "apply_plan", "PruneResult", "PrunePlan", "Budget", "SelfCheck", "count_params",
    "merge", "MergeResult", "export_onnx", "check_onnx", "OutputComparison",
    "ChannelSparsity", "SparsitySummary",
    "register_rule", "explain", "Explanation",
    "LitError", "LitBug", "CheckFailed",
]
