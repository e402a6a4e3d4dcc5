"""Learned models at inference: the registry of shipped ONNX graphs, onnxruntime sessions and
tiled feature extraction (no torch)."""
