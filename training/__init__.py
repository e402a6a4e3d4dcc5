"""DeepSim training subproject (needs the ``training`` extra: torch).

Learns dense similarity networks (MS-AFF, U-Net32, U-Net Attention feature extractors and the
MLP decision network) on generated aerial-like scenes and Middlebury, and exports them to ONNX
for the service. Disparity sign as everywhere: left (x, y) matches right (x - d, y).

May import: ``service`` (its pipeline, inference, io, client and ``run``: training reads the
inputs the service computes); nothing in ``service`` imports it.
"""
