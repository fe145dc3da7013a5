"""Architectures nobody here wrote (torchvision, timm; random init) with dead channels planted in
every reader: pruned exactly, merged, exported and checked. The full zoo is bench/zoo_bench.py."""
import os

import pytest

import model_zoo

if not model_zoo.available():
    if os.environ.get("CI"):
        raise RuntimeError("CI needs torchvision and timm for the zoo tests (pip install -e .[dev])")
    pytest.skip("torchvision/timm not installed", allow_module_level=True)

# one of each kind of graph: residual, inverted residual + stochastic depth, dict output, channel
# shuffle, dense concat, channels-last MLP (ConvNeXt, ViT), grouped convs, timm's BatchNormAct2d,
# splits, an untraceable block (MobileViT), Conv2dSame
FAST = ["tv/resnet18", "tv/efficientnet_b0", "tv/lraspp_mobilenet_v3_large", "tv/shufflenet_v2_x1_0",
        "tv/densenet121", "tv/convnext_tiny", "timm/vit_tiny_patch16_224", "timm/regnetx_002",
        "timm/efficientnet_b0", "timm/res2net50_14w_8s", "timm/mobilevit_xxs", "timm/tf_efficientnet_lite0"]


# merged, exported (torch.export, the slow part) and checked too: a residual net, a channels-last MLP, timm's
# BatchNormAct2d, an untraceable block; bench/zoo_bench.py --export does all of them
EXPORTED = {"tv/resnet18", "tv/convnext_tiny", "timm/efficientnet_b0", "timm/mobilevit_xxs"}


@pytest.mark.slow
@pytest.mark.parametrize("name", FAST)
def test_zoo_prunes_exactly_and_exports(name):
    row = model_zoo.evaluate(name, with_export=name in EXPORTED)
    assert row.error < 1e-4, row  # exact: the planted channels were unused, so the output is unchanged
    assert row.removed >= 0.15, row
    if name not in EXPORTED:
        return
    assert row.check_passed, row  # merged + exported ONNX matches the pruned PyTorch model
    has_batchnorm = row.merged_folded + row.merged_kept > 0
    assert row.merged_folded > 0 or not has_batchnorm, row  # timm's BatchNormAct2d folds too
