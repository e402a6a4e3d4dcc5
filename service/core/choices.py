"""The named choices of a match request, defined once for the CLI, the HTTP API and the batch client."""

from __future__ import annotations

#: learned similarities: the features' cosine, the MLP decision network, or NCC and cosine
#: fused by the model's classifier
SIMILARITIES = ("cosine", "mlp", "fused")
#: learned feature graphs: float32, or statically quantised int8
PRECISIONS = ("fp32", "int8")
