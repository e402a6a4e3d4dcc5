"""Learned models at inference: the registry of shipped ONNX graphs, onnxruntime sessions and
tiled feature extraction (no torch).

May import: ``service.errors`` and ``service.core``; never the pipeline, jobs or API.
"""
