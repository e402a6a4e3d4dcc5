"""The named choices of a match request, defined once for the CLI, the HTTP API and the batch client."""

from __future__ import annotations

from typing import Literal, get_args

#: learned similarities: the features' cosine, the MLP decision network, or hand-crafted costs
#: (and the cosine where the card says so) fused by the model's classifier
Similarity = Literal["cosine", "mlp", "fused"]
#: learned feature graphs: float32, or statically quantised int8
Precision = Literal["fp32", "int8"]
#: SGM's P2: from the image gradient (Pandora's inverseGradient), or the same everywhere
P2Mode = Literal["adaptive", "constant"]

SIMILARITIES: tuple[str, ...] = get_args(Similarity)
PRECISIONS: tuple[str, ...] = get_args(Precision)
P2_MODES: tuple[str, ...] = get_args(P2Mode)
