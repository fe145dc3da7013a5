"""The torch layer classes LIT knows by family, in one place (the layer reader, the tracer's owner lookups,
the rule table, the zero-channel proof and the ONNX importer use these)."""
from __future__ import annotations

import torch.nn.functional as F
from torch import nn

CONVS = (nn.Conv1d, nn.Conv2d, nn.Conv3d)  # indexed by spatial rank - 1
TRANSPOSED_CONVS = (nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)
DENSE_LAYERS = (*CONVS, *TRANSPOSED_CONVS, nn.Linear)  # the readers and producers the pruner slices
BATCH_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)
INSTANCE_NORMS = (nn.InstanceNorm1d, nn.InstanceNorm2d, nn.InstanceNorm3d)
LAYER_FUNCTIONS = {F.linear: nn.Linear, F.conv1d: nn.Conv1d, F.conv2d: nn.Conv2d, F.conv3d: nn.Conv3d}
