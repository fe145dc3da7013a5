"""Models LIT's authors did not design around: written here the way other people write them.

They live in an importable module so `torch.save(model)` pickles can be loaded again."""
import torch
import torch.nn.functional as F
from torch import nn


class Bottleneck(nn.Module):
    """Newell-style residual, pre-activation order, its own class names."""

    def __init__(self, cin, cout):
        super().__init__()
        mid = cout // 2
        self.bn_a, self.conv_a = nn.BatchNorm2d(cin), nn.Conv2d(cin, mid, 1)
        self.bn_b, self.conv_b = nn.BatchNorm2d(mid), nn.Conv2d(mid, mid, 3, padding=1)
        self.bn_c, self.conv_c = nn.BatchNorm2d(mid), nn.Conv2d(mid, cout, 1)
        self.proj = nn.Conv2d(cin, cout, 1) if cin != cout else None

    def forward(self, x):
        out = self.conv_a(F.relu(self.bn_a(x)))
        out = self.conv_b(F.relu(self.bn_b(out)))
        out = self.conv_c(F.relu(self.bn_c(out)))
        return out + (self.proj(x) if self.proj is not None else x)


class HourglassBlock(nn.Module):
    def __init__(self, depth, width):
        super().__init__()
        self.depth = depth
        self.skip = Bottleneck(width, width)
        self.down = Bottleneck(width, width)
        self.inner = HourglassBlock(depth - 1, width) if depth > 1 else Bottleneck(width, width)
        self.up = Bottleneck(width, width)

    def forward(self, x):
        low = self.up(self.inner(self.down(F.max_pool2d(x, 2, 2))))
        return self.skip(x) + F.interpolate(low, scale_factor=2, mode="nearest")


class IndependentSHG(nn.Module):
    """Two stacks with intermediate supervision, returning both heatmaps."""

    def __init__(self, in_ch=2, joints=8, width=32, stacks=2, depth=2):
        super().__init__()
        self.pre = nn.Sequential(nn.Conv2d(in_ch, 16, 7, 2, 3), nn.BatchNorm2d(16), nn.ReLU(inplace=True),
                                 Bottleneck(16, width), nn.MaxPool2d(2), Bottleneck(width, width))
        self.hgs = nn.ModuleList([HourglassBlock(depth, width) for _ in range(stacks)])
        self.feats = nn.ModuleList([nn.Sequential(Bottleneck(width, width), nn.Conv2d(width, width, 1),
                                                  nn.BatchNorm2d(width), nn.ReLU()) for _ in range(stacks)])
        self.outs = nn.ModuleList([nn.Conv2d(width, joints, 1) for _ in range(stacks)])
        self.merge_f = nn.ModuleList([nn.Conv2d(width, width, 1) for _ in range(stacks - 1)])
        self.merge_o = nn.ModuleList([nn.Conv2d(joints, width, 1) for _ in range(stacks - 1)])

    def forward(self, x):
        x = self.pre(x)
        heatmaps = []
        for i, hg in enumerate(self.hgs):
            f = self.feats[i](hg(x))
            h = self.outs[i](f)
            heatmaps.append(h)
            if i < len(self.merge_f):
                x = x + self.merge_f[i](f) + self.merge_o[i](h)
        return torch.stack(heatmaps, 1)


def conv_bn_relu(cin, cout):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class TinyUNet(nn.Module):
    def __init__(self, cin=3, classes=2, w=8):
        super().__init__()
        self.enc1, self.enc2 = conv_bn_relu(cin, w), conv_bn_relu(w, 2 * w)
        self.mid = conv_bn_relu(2 * w, 2 * w)
        self.up = nn.ConvTranspose2d(2 * w, 2 * w, 2, stride=2)
        self.dec2 = conv_bn_relu(4 * w, 2 * w)
        self.up1 = nn.Upsample(scale_factor=2)
        self.dec1 = conv_bn_relu(3 * w, w)
        self.head = nn.Conv2d(w, classes, 1)

    def forward(self, x):
        e1 = self.enc1(x)
        e2 = self.enc2(F.max_pool2d(e1, 2))
        m = self.mid(F.max_pool2d(e2, 2))
        d2 = self.dec2(torch.cat([self.up(m), e2], dim=1))
        d1 = self.dec1(torch.cat([self.up1(d2), e1], 1))
        return self.head(d1)


class InvertedResidual(nn.Module):
    def __init__(self, cin, cout, expand, stride):
        super().__init__()
        hidden = cin * expand
        self.use_res = stride == 1 and cin == cout
        self.block = nn.Sequential(
            nn.Conv2d(cin, hidden, 1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU6(inplace=True),
            nn.Conv2d(hidden, hidden, 3, stride, 1, groups=hidden, bias=False), nn.BatchNorm2d(hidden),
            nn.ReLU6(inplace=True),
            nn.Conv2d(hidden, cout, 1, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        return x + self.block(x) if self.use_res else self.block(x)


class TinyMobileNetV2(nn.Module):
    def __init__(self, classes=10):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 16, 3, 2, 1, bias=False), nn.BatchNorm2d(16), nn.ReLU6())
        self.blocks = nn.Sequential(InvertedResidual(16, 16, 4, 1), InvertedResidual(16, 24, 4, 2),
                                    InvertedResidual(24, 24, 4, 1))
        self.last = nn.Sequential(nn.Conv2d(24, 64, 1, bias=False), nn.BatchNorm2d(64), nn.ReLU6())
        self.classifier = nn.Sequential(nn.Dropout(0.2), nn.Linear(64, classes))

    def forward(self, x):
        x = self.last(self.blocks(self.stem(x)))
        x = F.adaptive_avg_pool2d(x, 1)
        return self.classifier(torch.flatten(x, 1))


class DataDependent(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3)

    def forward(self, x):
        if x.sum() > 0:
            return self.conv(x)
        return -self.conv(x)


class ClampNet(nn.Module):
    """Issue 14's model: the clamp's tensor bound is b's only reader, in several spellings."""

    def __init__(self, form: str = "kwarg"):
        super().__init__()
        self.form = form
        self.a, self.b = nn.Conv2d(3, 16, 3, padding=1), nn.Conv2d(3, 16, 3, padding=1)
        self.c = nn.Conv2d(16, 4, 1)

    def forward(self, x):
        a, b = self.a(x), self.b(x)
        if self.form == "kwarg":
            clamped = torch.clamp(a, min=b)
        elif self.form == "positional":
            clamped = torch.clamp(a, b)
        elif self.form == "method":
            clamped = a.clamp(max=b)
        else:
            clamped = torch.clip(a, b, None)
        return self.c(clamped)


class DictSegNet(nn.Module):
    """A segmentation net that returns a dict with a main and an auxiliary head, like torchvision's."""

    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.BatchNorm2d(16), nn.ReLU(),
                                  nn.Conv2d(16, 16, 3, padding=1), nn.BatchNorm2d(16), nn.ReLU())
        self.head, self.aux = nn.Conv2d(16, 4, 1), nn.Conv2d(16, 4, 1)

    def forward(self, x):
        features = self.body(x)
        return {"out": self.head(features), "aux": self.aux(features)}


class BatchNormAct(nn.BatchNorm2d):
    """Like timm's BatchNormAct2d: a BatchNorm2d subclass whose forward calls F.batch_norm, then an activation."""

    def forward(self, x):
        torch._assert(x.ndim == 4, "expected a 4-D input")  # traceable, as timm writes it
        x = F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        return F.relu(x)


class Gate(nn.Module):
    """Data-dependent control flow: torch.fx cannot trace it."""

    def forward(self, x):
        return x * 2 if x.sum() > 0 else x


class PartlyTraceable(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(3, 16, 3, padding=1), BatchNormAct(16)
        self.gate = Gate()
        self.conv2, self.bn2 = nn.Conv2d(16, 16, 3, padding=1), BatchNormAct(16)
        self.head = nn.Conv2d(16, 4, 1)

    def forward(self, x):
        return self.head(self.bn2(self.conv2(self.gate(self.bn1(self.conv1(x))))))
