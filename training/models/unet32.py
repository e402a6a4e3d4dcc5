"""U-Net32 feature extractor (DeepSim-Nets, 7,808,512 parameters).

Encoder 32-64-128-256 (double convs, max-pooling), bottleneck 512 at 1/16; decoder of 2 x 2
transposed convolutions with skip concatenation (double convs after the first three); the last
up-sampling's 32 + 32 channels go to the head: conv 64 -> 64 (BN, ReLU), conv 64 -> 64.
Input: multiple of 16.
"""

from __future__ import annotations

import torch
from torch import nn

from training.models import ModelFacts, register
from training.models.layers import DoubleConv, conv_bn_relu

ENCODER = (32, 64, 128, 256, 512)


class Encoder(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        chans = (1, *ENCODER)
        self.blocks = nn.ModuleList(DoubleConv(a, b) for a, b in zip(chans[:-1], chans[1:]))
        self.pool = nn.MaxPool2d(2)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        skips = []
        for i, block in enumerate(self.blocks):
            x = block(x if i == 0 else self.pool(x))
            skips.append(x)
        return skips  # full, 1/2, 1/4, 1/8, 1/16


FACTS = ModelFacts(
    parameters=7_808_512,
    multiple=16,
    receptive_field_px=140,
    lr_groups={
        "encoder": tuple(f"encoder.blocks.{i}" for i in range(4)),
        "bottleneck": ("encoder.blocks.4",),
        "decoder": ("ups", "decoders", "head"),
    },
)


class UNet32(nn.Module):
    multiple = FACTS.multiple

    def __init__(self, features: int = 64) -> None:
        super().__init__()
        self.encoder = Encoder()
        rev = ENCODER[::-1]  # 512, 256, 128, 64, 32
        self.ups = nn.ModuleList(nn.ConvTranspose2d(a, b, 2, stride=2) for a, b in zip(rev[:-1], rev[1:]))
        self.decoders = nn.ModuleList(DoubleConv(2 * b, b) for b in rev[1:-1])
        self.head = nn.Sequential(conv_bn_relu(64, 64), nn.Conv2d(64, features, 3, padding=1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = self.encoder(x)
        y = skips[-1]
        for i, up in enumerate(self.ups):
            y = torch.cat([skips[-2 - i], up(y)], dim=1)
            if i < len(self.decoders):
                y = self.decoders[i](y)
        return self.head(y)


@register("unet32", FACTS)
def unet32() -> UNet32:
    return UNet32()
