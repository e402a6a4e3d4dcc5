"""U-Net with gated attention (DeepSim-Nets' U-Net Attention, 9,462,022 parameters).

The U-Net32 encoder (32-64-128-256, bottleneck 512 at 1/16); a gating signal (1x1 conv, BN,
ReLU) from the bottleneck; grid attention gates (Oktay et al. 2018, additive, two gates per skip
combined by a 1x1 conv) on the skips at 1/8, 1/4 and 1/2, each gated by the decoder level
below it; transposed-conv decoder; deep supervision: four 16-channel 1x1 side outputs (full, 1/2,
1/4, 1/8) upsampled to full size and concatenated, then conv-BN-ReLU and a plain conv to 64.
Input: multiple of 16.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from training.models import ModelFacts, register
from training.models.layers import DoubleConv
from training.models.unet32 import ENCODER, Encoder


class GridAttentionGate(nn.Module):
    """Additive attention: alpha = sigmoid(psi(relu(theta(x) + phi(g)))), out = W(alpha * x)."""

    def __init__(self, channels: int, gating: int, inter: int) -> None:
        super().__init__()
        self.theta = nn.Conv2d(channels, inter, 2, stride=2, bias=False)
        self.phi = nn.Conv2d(gating, inter, 1)
        self.psi = nn.Conv2d(inter, 1, 1)
        self.out = nn.Sequential(nn.Conv2d(channels, channels, 1), nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        t = self.theta(x)
        p = F.interpolate(self.phi(g), size=t.shape[-2:], mode="bilinear", align_corners=False)
        alpha = torch.sigmoid(self.psi(F.relu(t + p)))
        alpha = F.interpolate(alpha, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(alpha * x)


class DualAttention(nn.Module):
    """Two attention gates on the same skip, merged by a 1x1 conv, BN, ReLU."""

    def __init__(self, channels: int, gating: int, inter: int) -> None:
        super().__init__()
        self.gates = nn.ModuleList(GridAttentionGate(channels, gating, inter) for _ in range(2))
        self.merge = nn.Sequential(
            nn.Conv2d(2 * channels, channels, 1), nn.BatchNorm2d(channels), nn.ReLU(inplace=True)
        )

    def forward(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return self.merge(torch.cat([gate(x, g) for gate in self.gates], dim=1))


FACTS = ModelFacts(
    parameters=9_462_022,
    multiple=16,
    receptive_field_px=140,
    lr_groups={
        "encoder": tuple(f"encoder.blocks.{i}" for i in range(4)),
        "bottleneck": ("encoder.blocks.4", "gating"),
        "decoder": ("attention", "ups", "decoders", "sides", "head"),
    },
)


class UNetAttention(nn.Module):
    multiple = FACTS.multiple

    def __init__(self, features: int = 64, side: int = 16) -> None:
        super().__init__()
        self.encoder = Encoder()
        c1, c2, c3, c4, c5 = ENCODER  # 32, 64, 128, 256, 512
        self.gating = nn.Sequential(nn.Conv2d(c5, c5, 1), nn.BatchNorm2d(c5), nn.ReLU(inplace=True))
        # attention on the skips at 1/8, 1/4, 1/2, gated by the level below
        self.attention = nn.ModuleList(
            [DualAttention(c4, c5, c4), DualAttention(c3, c4, c3), DualAttention(c2, c3, c2)]
        )
        self.ups = nn.ModuleList(
            nn.ConvTranspose2d(a, b, 2, stride=2) for a, b in ((c5, c4), (c4, c3), (c3, c2), (c2, c1))
        )
        self.decoders = nn.ModuleList(DoubleConv(2 * b, b) for b in (c4, c3, c2))
        self.sides = nn.ModuleList(nn.Conv2d(c, side, 1) for c in (c1, c2, c3, c4))
        self.head = nn.Sequential(
            nn.Conv2d(4 * side, features, 3, padding=1, bias=False),
            nn.BatchNorm2d(features),
            nn.ReLU(inplace=True),
            nn.Conv2d(features, features, 3, padding=1, bias=False),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e1, e2, e3, e4, bottom = self.encoder(x)
        gate = self.gating(bottom)
        levels = []
        y = bottom
        for skip, att, up, dec in zip((e4, e3, e2), self.attention, self.ups, self.decoders):
            y = dec(torch.cat([att(skip, gate), up(y)], dim=1))
            levels.append(y)
            gate = y
        full = self.ups[-1](y)
        size = x.shape[-2:]
        outs = [self.sides[0](full)]
        for side, level in zip(self.sides[1:], reversed(levels)):
            outs.append(F.interpolate(side(level), size=size, mode="bilinear", align_corners=False))
        return self.head(torch.cat(outs, dim=1))


@register("unet_attention", FACTS)
def unet_attention() -> UNetAttention:
    return UNetAttention()
