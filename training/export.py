"""Export to ONNX: the feature extractor (dynamic height and width, L2-normalised features) and
the MLP, with metadata in each graph, a parity check against PyTorch and a model card.

Input of the feature graph: ``image`` (N, 1, H, W) float32, the grey image scaled to 0..1
(8-bit: x / 255; 16-bit: robust percentiles, as the service does) then (x - input_mean) /
input_std. H and W should be multiples of ``multiple`` (the service pads by reflection and
crops). Output ``features`` (N, 64, H, W), unit length along the channels, so the cosine is a
dot product. The MLP graph maps ``pairs`` (N, 128) = [left, right] normalised features to
``logits`` (N); similarity = sigmoid(logit).
"""

from __future__ import annotations

import datetime as dt
import json
import subprocess
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from service.inference import card as card_schema
from training import models
from training.data.tiles import INPUT_MEAN, INPUT_STD
from training.evaluation import load_checkpoint
from training.mining import CURRICULUM, Stage, check_curriculum
from training.models.mlp import DecisionMLP

OPSET = 17


class NormalisedFeatures(torch.nn.Module):
    def __init__(self, backbone: torch.nn.Module) -> None:
        super().__init__()
        self.backbone = backbone

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.backbone(image), dim=1)


def recorded_hardware(run_dir: Path) -> list[tuple[str, str]]:
    """The (device, precision) pairs (``cpu`` or a CUDA device's name; ``bf16`` or ``fp32``) that
    the steps of ``run_dir/metrics.jsonl`` recorded, in the order they first ran; empty when the
    file or the fields are missing (runs before they were recorded)."""
    seen: list[tuple[str, str]] = []
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return seen
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and row.get("precision"):
            pair = (str(row.get("device", "cpu")), str(row["precision"]))
            if pair not in seen:
                seen.append(pair)
    return seen


def platform_description(recorded: list[tuple[str, str]] | None = None) -> str:
    """What trained the checkpoint: the devices and precisions its run recorded when given
    (``recorded_hardware``), else this machine and the precision its CPU would run
    (``training.loop.native_bf16``)."""
    import os
    import platform

    from training.loop import native_bf16

    names = {"bf16": "bf16 autocast", "fp32": "float32"}
    here = f"{platform.machine()} CPU, {os.cpu_count()} cores"
    if recorded:
        ran = " then ".join(
            f"{here if device == 'cpu' else device} ({names.get(precision, precision)})"
            for device, precision in recorded
        )
        return f"{ran}, torch {torch.__version__}, as its metrics recorded"
    autocast = "bf16 autocast" if native_bf16(torch.device("cpu")) else "float32: no native bf16"
    return f"{here}, torch {torch.__version__} ({autocast})"


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except Exception:
        return "unknown"


def _set_metadata(path: Path, meta: dict) -> None:
    import onnx

    m = onnx.load(str(path))
    del m.metadata_props[:]
    for k, v in meta.items():
        entry = m.metadata_props.add()
        entry.key, entry.value = k, v if isinstance(v, str) else json.dumps(v)
    onnx.save(m, str(path))


def export_features(backbone: torch.nn.Module, name: str, path: Path, meta: dict) -> None:
    net = NormalisedFeatures(backbone).eval()
    dummy = torch.zeros(1, 1, 64, 96)
    torch.onnx.export(
        net,
        (dummy,),
        str(path),
        input_names=["image"],
        output_names=["features"],
        opset_version=OPSET,
        dynamic_axes={"image": {0: "n", 2: "height", 3: "width"}, "features": {0: "n", 2: "height", 3: "width"}},
        dynamo=False,
    )
    _set_metadata(path, meta)


def export_mlp(mlp: DecisionMLP, path: Path, meta: dict) -> None:
    torch.onnx.export(
        mlp.eval(),
        (torch.zeros(8, 128),),
        str(path),
        input_names=["pairs"],
        output_names=["logits"],
        opset_version=OPSET,
        dynamic_axes={"pairs": {0: "n"}, "logits": {0: "n"}},
        dynamo=False,
    )
    _set_metadata(path, meta)


class MlpEmbed(torch.nn.Module):
    """The MLP's first layer split by input half: features (N, F) -> (N, H) for the left role
    and (N, H) for the right role, without bias. Applied once per pixel, not per candidate."""

    def __init__(self, mlp: DecisionMLP) -> None:
        super().__init__()
        weight = mlp.first.weight.detach()
        f = mlp.first.in_features // 2
        self.wl: torch.Tensor
        self.wr: torch.Tensor
        self.register_buffer("wl", weight[:, :f].T.contiguous().clone())
        self.register_buffer("wr", weight[:, f:].T.contiguous().clone())

    def forward(self, features: torch.Tensor):
        return features @ self.wl, features @ self.wr


class MlpHead(torch.nn.Module):
    """The rest of the MLP: (left + right) first-layer sums (N, H) -> logits (N)."""

    def __init__(self, mlp: DecisionMLP) -> None:
        super().__init__()
        self.bias: torch.Tensor
        self.register_buffer("bias", mlp.first.bias.detach().clone())
        self.rest = mlp.rest

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.rest(hidden + self.bias).squeeze(-1)


def export_mlp_split(mlp: DecisionMLP, out_dir: Path, name: str, meta: dict) -> tuple[Path, Path, float]:
    """``<name>-mlp-embed.onnx`` and ``<name>-mlp-head.onnx``; returns their paths and the largest
    |split - whole MLP| on random unit features."""
    import onnxruntime as ort

    mlp = mlp.eval()
    embed_path, head_path = out_dir / f"{name}-mlp-embed.onnx", out_dir / f"{name}-mlp-head.onnx"
    f, h = mlp.first.in_features // 2, mlp.first.out_features
    torch.onnx.export(
        MlpEmbed(mlp).eval(),
        (torch.zeros(8, f),),
        str(embed_path),
        input_names=["features"],
        output_names=["left", "right"],
        opset_version=OPSET,
        dynamic_axes={"features": {0: "n"}, "left": {0: "n"}, "right": {0: "n"}},
        dynamo=False,
    )
    torch.onnx.export(
        MlpHead(mlp).eval(),
        (torch.zeros(8, h),),
        str(head_path),
        input_names=["hidden"],
        output_names=["logits"],
        opset_version=OPSET,
        dynamic_axes={"hidden": {0: "n"}, "logits": {0: "n"}},
        dynamo=False,
    )
    _set_metadata(
        embed_path,
        {
            **meta,
            "architecture": "mlp-embed",
            "input": f"features (N, {f}): L2-normalised",
            "output": f"left, right (N, {h})",
        },
    )
    _set_metadata(
        head_path,
        {**meta, "architecture": "mlp-head", "input": f"hidden (N, {h}): left(fl) + right(fr)", "output": "logits (N)"},
    )
    rng = np.random.default_rng(0)
    a, b = (rng.standard_normal((1000, f)).astype(np.float32) for _ in range(2))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    emb = ort.InferenceSession(str(embed_path), providers=["CPUExecutionProvider"])
    head = ort.InferenceSession(str(head_path), providers=["CPUExecutionProvider"])
    hidden = emb.run(None, {"features": a})[0] + emb.run(None, {"features": b})[1]
    got = head.run(None, {"hidden": hidden})[0]
    with torch.no_grad():
        ref = mlp(torch.from_numpy(np.concatenate([a, b], axis=1))).numpy()
    return embed_path, head_path, float(np.abs(got - ref).max())


def add_mlp_split(checkpoint: str, card_path: str) -> dict:
    """Export the split MLP of ``checkpoint`` next to an existing card and record it there."""
    _, mlp, _ = load_checkpoint(checkpoint)
    card_file = Path(card_path)
    card = card_schema.load(card_file)
    meta = {k: v for k, v in card.metadata.items() if k not in ("input", "output")}
    embed, head, worst = export_mlp_split(mlp, card_file.parent, card.name, meta)
    for p in (embed, head):
        card.record_file(p)
    card.mlp_split = card_schema.SplitEntry(embed=embed.name, head=head.name)
    card.parity_max_abs["mlp_split"] = worst
    card_schema.save(card, card_file)
    return card.model_dump(mode="json", exclude_none=True)


def parity(backbone: torch.nn.Module, path: Path, images: list[np.ndarray]) -> float:
    """Largest |onnxruntime - PyTorch| over the given network-normalised images (odd sizes allowed)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    net = NormalisedFeatures(backbone).eval()
    worst = 0.0
    with torch.no_grad():
        for img in images:
            x = img[None, None].astype(np.float32)
            ref = net(torch.from_numpy(x)).numpy()
            got = sess.run(None, {"image": x})[0]
            worst = max(worst, float(np.abs(ref - got).max()))
    return worst


def mlp_parity(mlp: DecisionMLP, path: Path) -> float:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).standard_normal((1000, 128)).astype(np.float32)
    with torch.no_grad():
        ref = mlp.eval()(torch.from_numpy(x)).numpy()
    return float(np.abs(ref - sess.run(None, {"pairs": x})[0]).max())


def parity_images() -> list[np.ndarray]:
    """Network-normalised test inputs: noise at odd and even sizes, and a real photograph
    (scikit-image's camera) cropped to an odd size."""
    rng = np.random.default_rng(0)
    out = [rng.standard_normal((61, 83)).astype(np.float32), rng.standard_normal((64, 128)).astype(np.float32)]
    try:
        from skimage import data

        photo = data.camera()[100:201, 150:283].astype(np.float32) / 255.0
        out.append(((photo - INPUT_MEAN) / INPUT_STD).astype(np.float32))
    except Exception:
        pass
    return out


def curriculum_text(
    steps_per_stage: list[int], done: int | None = None, curriculum: tuple[Stage, ...] = CURRICULUM
) -> str:
    """The stages a run went through: "steps x (alpha, b1, b2[, occlusion])", in order; with
    ``done`` (the checkpoint's step), only its first ``done`` steps (a checkpoint from mid-run)."""
    parts = []
    left = sum(steps_per_stage) if done is None else done
    for n, s in zip(steps_per_stage, curriculum):
        n = min(n, left)
        left -= n
        if n:
            parts.append(f"{n} x (alpha {s.alpha}, b {s.b1}-{s.b2}{', occlusion' if s.occlusion else ''})")
    return "; ".join(parts)


def _steps_of(checkpoint: str) -> int | None:
    try:
        return int(torch.load(checkpoint, weights_only=False, map_location="cpu")["step"])
    except (OSError, KeyError, RuntimeError):
        return None


def export_checkpoint(
    checkpoint: str,
    out: str,
    name: str | None = None,
    images: list[np.ndarray] | None = None,
    report: str | None = None,
    default: bool = False,
    hardware: str | None = None,
) -> dict:
    """Export a checkpoint's backbone and MLP to ``out``; returns the card written beside them.

    ``report``: a similarity report (``python -m training evaluate``) to copy into the card;
    ``default``: mark the model as the service's default; ``hardware``: what trained it.
    """
    backbone, mlp, state = load_checkpoint(checkpoint)
    arch = state["name"]
    name = name or arch
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = state.get("config", {})
    common = {
        "architecture": arch,
        "features": 64,
        "multiple": models.facts(arch).multiple,
        "receptive_field_px": models.facts(arch).receptive_field_px,
        "input": "grey float32 (N, 1, H, W): 0..1 (8-bit x/255; 16-bit percentiles 0.1/99.9 of valid pixels), "
        "then (x - input_mean) / input_std",
        "input_mean": INPUT_MEAN,
        "input_std": INPUT_STD,
        "output": "features (N, 64, H, W), L2-normalised along channels",
        "training_data": cfg.get("data", {}),
        "training_steps": int(state["step"]),
        "commit": _commit(),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "parameters": models.count_parameters(backbone),
        "disparity_sign": "left (x, y) matches right (x - d, y)",
    }
    feat_path = out_dir / f"{name}.onnx"
    mlp_path = out_dir / f"{name}-mlp.onnx"
    export_features(backbone, arch, feat_path, common)
    export_mlp(
        mlp,
        mlp_path,
        {
            **common,
            "architecture": "mlp",
            "parameters": models.count_parameters(mlp),
            "input": "pairs (N, 128): [left, right] L2-normalised features",
            "output": "logits (N); similarity = sigmoid",
        },
    )
    embed_path, head_path, split_worst = export_mlp_split(mlp, out_dir, name, common)
    tests = images or parity_images()
    card = {
        "name": name,
        "architecture": arch,
        "files": {
            p.name: card_schema.FileEntry.of(p).model_dump(exclude_none=True)
            for p in (feat_path, mlp_path, embed_path, head_path)
        },
        "mlp_split": {"embed": embed_path.name, "head": head_path.name},
        "parity_max_abs": {
            "features": parity(backbone, feat_path, tests),
            "mlp": mlp_parity(mlp, mlp_path),
            "mlp_split": split_worst,
        },
        "metadata": common,
        "default": default,
        "training": {
            "checkpoint": Path(checkpoint).name,
            "steps": int(state["step"]),
            "steps_per_stage": cfg.get("steps_per_stage"),
            "curriculum": curriculum_text(
                cfg.get("steps_per_stage") or [],
                int(state["step"]),
                check_curriculum(cfg["curriculum"]) if "curriculum" in cfg else CURRICULUM,
            ),
            "negatives": {"candidates": int(cfg.get("negatives", 1)), "far_px": cfg.get("far_negatives")},
            "config": cfg,
            "hardware": hardware or platform_description(recorded_hardware(Path(checkpoint).parent)),
        },
    }
    if cfg.get("init") and str(cfg["init"]).endswith(".onnx"):
        graph = Path(cfg["init"])
        card["training"]["initialised_from"] = {
            "graph": str(cfg["init"]),
            "sha256": card_schema.sha256_file(graph) if graph.is_file() else None,
        }
    elif cfg.get("init"):
        card["training"]["initialised_from"] = {"checkpoint": cfg["init"], "steps": _steps_of(cfg["init"])}
    if report:
        card["evaluation"] = json.loads(Path(report).read_text())
    card_schema.save(card_schema.CardDocument.model_validate(card), card_schema.card_path(out_dir, name))
    return card
