"""Static int8 quantisation of an exported feature extractor (QDQ, per-channel weights),
calibrated on our own data: procedural aerial scenes, warped photographs and the Middlebury
pairs used in training (tsukuba, venus, teddy; never cones).

Run: ``python -m training quantize models/msaff.onnx --middlebury ../shared/data/middlebury-v2``.
Writes ``<name>-int8.onnx`` next to the input and records it in the model card (its SHA-256 and
the calibration set), so the service can load it with ``--precision int8``.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from service.inference import card as card_schema

CALIBRATION_TILE = 192
TRAINING_SCENES = ("tsukuba", "venus", "teddy")


def calibration_tiles(count: int, middlebury: str | None, seed: int = 2024) -> list[np.ndarray]:
    """Grey tiles (CALIBRATION_TILE squared, float32 0..1) from the training data sources."""
    from training.data import middlebury as mb
    from training.data.procedural import AerialSceneConfig, aerial_scene
    from training.data.warping import warped_scene

    rng = np.random.default_rng(seed)
    t = CALIBRATION_TILE
    images = []
    cfg = AerialSceneConfig(size=(t + 32, t + 96))
    for _ in range(max(1, count // 3)):
        images.append(aerial_scene(rng, cfg).left)
        images.append(warped_scene(rng, (t + 32, t + 96)).left)
    if middlebury:
        for name in TRAINING_SCENES:
            s = mb.load(middlebury, name)
            images += [s.left, s.right]
    tiles: list[np.ndarray] = []
    while len(tiles) < count:
        im = images[len(tiles) % len(images)]
        y = int(rng.integers(0, im.shape[0] - t + 1))
        x = int(rng.integers(0, im.shape[1] - t + 1))
        tiles.append(np.ascontiguousarray(im[y : y + t, x : x + t], np.float32))
    return tiles


class _Reader:
    """onnxruntime's CalibrationDataReader over normalised tiles."""

    def __init__(self, tiles: list[np.ndarray], name: str, mean: float, std: float):
        self.batches = iter([{name: ((t - mean) / std)[None, None].astype(np.float32)} for t in tiles])

    def get_next(self):
        return next(self.batches, None)


def quantize(model: Path, middlebury: str | None, count: int = 32, out: Path | None = None) -> Path:
    """QDQ int8 graph of ``model`` (convolutions; per-channel int8 weights, uint8 activations)."""
    import onnx
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    model = Path(model)
    card_path = model.with_name(model.stem + ".card.json")
    card = card_schema.load(card_path) if card_path.is_file() else None
    meta = card.metadata if card else {}
    mean, std = float(meta.get("input_mean", 0.4346)), float(meta.get("input_std", 0.1949))
    out = out or model.with_name(model.stem + "-int8.onnx")
    name = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"]).get_inputs()[0].name
    tiles = calibration_tiles(count, middlebury)
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(model), str(pre), skip_symbolic_shape=True)
        quantize_static(
            str(pre),
            str(out),
            _Reader(tiles, name, mean, std),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            # 7-bit weights: without VNNI (AVX2 only) onnxruntime's u8s8 kernels add pairs of
            # products in int16 and saturate with full 8-bit weights
            reduce_range=True,
            op_types_to_quantize=["Conv"],
            calibrate_method=CalibrationMethod.Percentile,
            # histograms are updated every few tiles instead of holding every activation in memory
            extra_options={"CalibPercentile": 99.99, "CalibMaxIntermediateOutputs": 1},
        )
    m = onnx.load(str(out))
    m.metadata_props.add(
        key="quantization",
        value=json.dumps(
            {
                "format": "QDQ",
                "weights": "int8 per-channel, 7-bit range",
                "activations": "uint8",
                "ops": ["Conv"],
                "calibration": f"{count} tiles of {CALIBRATION_TILE} px: procedural aerial, warped photographs"
                + (f", Middlebury {', '.join(TRAINING_SCENES)}" if middlebury else ""),
                "method": "percentile 99.99",
            }
        ),
    )
    onnx.save(m, str(out))
    if card is not None:
        card.record_file(out, precision="int8")
        card.int8 = out.name
        card_schema.save(card, card_path)
    return out
