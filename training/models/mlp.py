"""MLP decision network (DeepSim-Nets, 345,601 parameters).

Linear 128 -> 384, ReLU, 384 -> 384, ReLU, 384 -> 384, ReLU, 384 -> 1: one logit (sigmoid
outside) for the pair [left feature, right feature], in that order (not symmetric).
"""

from __future__ import annotations

import torch
from torch import nn

from training.models import ModelFacts, register


class DecisionMLP(nn.Module):
    def __init__(self, features: int = 64, hidden: int = 384) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(2 * features, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, 1),
        )

    @property
    def first(self) -> nn.Linear:
        """The first layer, (2F) -> hidden: left features meet right ones here."""
        layer = self.net[0]
        assert isinstance(layer, nn.Linear)
        return layer

    @property
    def rest(self) -> nn.Sequential:
        """Everything after the first layer."""
        rest = self.net[1:]
        assert isinstance(rest, nn.Sequential)
        return rest

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        """(..., 128) -> (...) logits."""
        return self.net(pair).squeeze(-1)


@register("mlp", ModelFacts(kind="similarity", parameters=345_601))
def mlp() -> DecisionMLP:
    return DecisionMLP()
