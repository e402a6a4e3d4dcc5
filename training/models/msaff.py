"""MS-AFF: multi-scale features with attentional feature fusion (DeepSim-Nets, 965,792 parameters).

The image is resized (bilinear) to 1, 1/2, 1/4 and 1/8; one shared stem (three conv-BN-ReLU,
1 -> 32 -> 32 -> 32) runs on each; each scale has its own three residual blocks (32 -> 64 with a
projection shortcut, then 64 -> 64 twice; no ReLU after the addition). Fusion runs from coarse to
fine: w = sigmoid(local(X + Y) + local'(X + Y)), out = w * X + (1 - w) * Y, with two point-wise
branches 64 -> 16 -> 64 (the original's global-pooling branch is disabled, so both are local).
Head: conv-BN-ReLU, conv-BN-ReLU, conv (64 channels, the last plain). Input: multiple of 8.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from training.models import ModelFacts, register
from training.models.layers import conv_bn_relu


class ResidualBlock(nn.Module):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
        )
        self.shortcut = (
            nn.Identity() if cin == cout else nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x) + self.shortcut(x)


def _pointwise_branch(channels: int, inner: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(channels, inner, 1, bias=False),
        nn.BatchNorm2d(inner),
        nn.ReLU(inplace=True),
        nn.Conv2d(inner, channels, 1, bias=False),
        nn.BatchNorm2d(channels),
    )


class AttentionalFusion(nn.Module):
    """MS-CAM style fusion of a fine map X and an upsampled coarse map Y."""

    def __init__(self, channels: int = 64, inner: int = 16) -> None:
        super().__init__()
        self.local = _pointwise_branch(channels, inner)
        self.context = _pointwise_branch(channels, inner)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        s = x + y
        w = torch.sigmoid(self.local(s) + self.context(s))
        return w * x + (1 - w) * y


FACTS = ModelFacts(
    parameters=965_792,
    multiple=8,
    receptive_field_px=170,
    lr_groups={"encoder": ("stem", "branches"), "bottleneck": ("fusions",), "decoder": ("head",)},
)


class MSAFF(nn.Module):
    multiple = FACTS.multiple
    scales = (1, 2, 4, 8)

    def __init__(self, features: int = 64) -> None:
        super().__init__()
        self.stem = nn.Sequential(conv_bn_relu(1, 32), conv_bn_relu(32, 32), conv_bn_relu(32, 32))
        self.branches = nn.ModuleList(
            nn.Sequential(ResidualBlock(32, 64), ResidualBlock(64, 64), ResidualBlock(64, 64)) for _ in self.scales
        )
        self.fusions = nn.ModuleList(AttentionalFusion(64, 16) for _ in self.scales[1:])
        self.head = nn.Sequential(
            conv_bn_relu(64, 64), conv_bn_relu(64, 64), nn.Conv2d(64, features, 3, padding=1, bias=False)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        maps = []
        for s, branch in zip(self.scales, self.branches):
            xi = x if s == 1 else F.interpolate(x, size=(h // s, w // s), mode="bilinear", align_corners=False)
            maps.append(branch(self.stem(xi)))
        y = maps[-1]
        for fine, fuse in zip(reversed(maps[:-1]), reversed(self.fusions)):
            y = F.interpolate(y, size=fine.shape[-2:], mode="bilinear", align_corners=False)
            y = fuse(fine, y)
        return self.head(y)


@register("msaff", FACTS)
def msaff() -> MSAFF:
    return MSAFF()
