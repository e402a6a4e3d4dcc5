"""The training loop: curriculum of sample-mining stages, a backbone loss (the paper's triplet,
or one over every candidate: ``training.losses.backbone_loss``) and BCE for the MLP alternated on
every batch, differential learning rates, bf16 autocast (CPU or CUDA: ``device``), tiles with
context (``left_context``, ``context_rows``), checkpoints with resume and a JSON-lines metrics log.

Config keys beyond the shipped runs' (each defaults to their behaviour): ``curriculum``
([alpha, b1, b2(, occlusion)] per stage, checked), ``loss`` / ``temperature`` /
``positive_weight``, ``jumps`` ("steps" for real depth jumps), ``left_context``,
``context_rows``, ``device``, ``keep_every`` (keep a checkpoint every N steps for selection),
``workers`` (processes drawing batches, for an accelerator the generators cannot feed from one
core; each has its own generator seeded by the run's seed, its index and the step it started at,
so a resumed run draws fresh batches) and ``max_minutes`` (stop with a checkpoint after that long:
a time-boxed run, resumable). ``init`` may name a shipped feature graph (``models/NAME.onnx``):
its weights are loaded back (``training.onnx_import``) and the batch norms stay frozen
(``freeze_batch_norm``, also available for checkpoint inits)."""

from __future__ import annotations

import json
import os
import time
import tomllib
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from training import models
from training.data.tiles import make_batch
from training.losses import LOSSES, backbone_loss, bce
from training.mining import CURRICULUM, Stage, check_curriculum, mine
from training.sources import build_sources


def load_config(path: str | Path) -> dict:
    with open(path, "rb") as f:
        return tomllib.load(f)


def param_groups(name: str, model: torch.nn.Module, lr: float, factors: list[float]) -> list[dict]:
    """decoder lr * factors[0], bottleneck lr * factors[1], encoder lr * factors[2], by the
    architecture's groups (``models.facts(name).lr_groups``)."""
    groups = models.facts(name).lr_groups
    buckets: dict[str, list] = {"decoder": [], "bottleneck": [], "encoder": []}
    for pname, p in model.named_parameters():
        for g, prefixes in groups.items():
            if pname.startswith(prefixes):
                buckets[g].append(p)
                break
        else:
            raise RuntimeError(f"parameter {pname} is in no learning-rate group")
    return [
        {"params": buckets[g], "lr": lr * f, "name": g} for g, f in zip(("decoder", "bottleneck", "encoder"), factors)
    ]


def stage_at(step: int, steps_per_stage: list[int], curriculum: tuple[Stage, ...] = CURRICULUM) -> tuple[int, Stage]:
    total = 0
    for i, n in enumerate(steps_per_stage):
        total += n
        if step < total:
            return i, curriculum[i]
    return len(steps_per_stage) - 1, curriculum[len(steps_per_stage) - 1]


def curriculum_of(config: dict) -> tuple[Stage, ...]:
    """The config's curriculum (checked) or the shipped one; its length must match
    ``steps_per_stage``."""
    stages = check_curriculum(config["curriculum"]) if "curriculum" in config else CURRICULUM
    if len(config["steps_per_stage"]) > len(stages):
        raise ValueError(f"steps_per_stage has {len(config['steps_per_stage'])} entries for {len(stages)} stages")
    return stages


def check_config(config: dict) -> None:
    """Refuse, before any work, a config the loop would fail on later or silently misread."""
    known = {
        "model", "seed", "threads", "bf16", "tile", "margin", "batch", "lr", "lr_factors", "mlp_lr",
        "margin_triplet", "augment", "checkpoint_every", "keep_checkpoints", "keep_every", "negatives",
        "far_negatives", "boundary_negatives", "boundary_weight", "steps_per_stage", "data", "init",
        "curriculum", "loss", "temperature", "positive_weight", "jumps", "left_context", "context_rows",
        "device", "workers", "max_minutes", "freeze_batch_norm",
    }  # fmt: skip
    unknown = sorted(set(config) - known)
    if unknown:
        raise ValueError(f"unknown training config keys: {', '.join(unknown)}")
    if config.get("loss", "triplet") not in LOSSES:
        raise ValueError(f"loss must be one of {', '.join(LOSSES)}")
    if (
        config.get("loss", "triplet") != "triplet"
        and int(config.get("negatives", 1)) < 2
        and not int(config.get("boundary_negatives", 0))
    ):
        raise ValueError("a loss over all candidates needs negatives >= 2 or boundary_negatives")
    curriculum_of(config)
    if str(config.get("init", "")).endswith(".onnx") and config.get("freeze_batch_norm") is False:
        raise ValueError("a feature graph's folded batch norms hold no statistics: keep freeze_batch_norm")
    multiple = models.facts(config["model"]).multiple
    th, tw = config.get("tile", (128, 128))
    margin, rows = int(config.get("margin", 64)), int(config.get("context_rows", 0))
    width = tw + 2 * margin
    for what, n in (("tile height + 2 context_rows", th + 2 * rows), ("tile width + 2 margin", width)):
        if n % multiple:
            raise ValueError(f"{what} = {n} must be a multiple of {multiple} for {config['model']}")
    if not config.get("left_context") and tw % multiple:
        raise ValueError(f"tile width {tw} must be a multiple of {multiple} for {config['model']}")


def _stream(config: dict, sources, rng: np.random.Generator, shape: tuple):
    """Endless batches of ``config``'s size and augmentation; ``shape`` is (tile, margin,
    context rows, left context)."""
    tile, margin, rows, left_context = shape
    while True:
        yield make_batch(
            sources,
            rng,
            int(config.get("batch", 4)),
            tile,
            margin,
            float(config.get("augment", 1.0)),
            rows,
            left_context,
        )


def _identity(x):
    return x


class _Batches(torch.utils.data.IterableDataset):
    """Endless batches from a worker process's own sources (``workers`` > 0)."""

    def __init__(self, config: dict, seed: tuple[int, int], shape: tuple) -> None:
        self.config, self.seed, self.shape = config, seed, shape

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        rng = np.random.default_rng([*self.seed, info.id if info is not None else 0])
        tile, margin, rows, _ = self.shape
        yield from _stream(self.config, build_sources(self.config["data"], rng, tile, margin, rows), rng, self.shape)


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 natively: CUDA that supports it, or a CPU whose oneDNN has
    bf16 kernels (AVX-512 or AMX). On an AVX2-only CPU bf16 autocast is emulated and a training
    step took 9 times as long as in float32 (MS-AFF, 128 px tiles, batch 4, 2 cores, first step:
    ``python -m training adapt ... --set bf16=false`` against the default)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    if probe is not None:
        return bool(probe())
    return torch.backends.cpu.get_cpu_capability() not in ("DEFAULT", "NO AVX", "AVX2")


def _save(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train(config: dict, out_dir: str | Path, resume: bool = True, log=print) -> Path:
    """Run (or resume) a training run; returns the path of the last checkpoint."""
    check_config(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = config["model"]
    curriculum = curriculum_of(config)
    device = torch.device(config.get("device", "cpu"))
    torch.set_num_threads(int(config.get("threads", os.cpu_count() or 1)))
    seed = int(config.get("seed", 0))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = models.create(name).to(device)
    mlp = models.create("mlp").to(device)
    lr = float(config.get("lr", 1e-3))
    opt = torch.optim.Adam(param_groups(name, model, lr, config.get("lr_factors", [1.0, 0.1, 0.01])))
    opt_mlp = torch.optim.Adam(mlp.parameters(), lr=float(config.get("mlp_lr", 1e-3)))
    steps_per_stage = list(config["steps_per_stage"])
    total = sum(steps_per_stage)
    step = 0
    ckpt = out / "last.pt"
    frozen_bn = bool(config.get("freeze_batch_norm", str(config.get("init", "")).endswith(".onnx")))
    if config.get("init") and not (resume and ckpt.is_file()):
        # fine-tuning: weights from another run's checkpoint, fresh optimisers and step count
        if str(config["init"]).endswith(".onnx"):
            # a shipped feature graph: its folded weights, batch norms frozen (training.onnx_import)
            from training.onnx_import import load_feature_graph

            load_feature_graph(model, config["init"])
            model.to(device)
            log(f"initialised from the feature graph {config['init']} (batch norms frozen; a fresh MLP)")
        else:
            state = torch.load(config["init"], weights_only=False, map_location=device)
            model.load_state_dict(state["model"])
            mlp.load_state_dict(state["mlp"])
            log(f"initialised from {config['init']} (its step {state['step']})")
    if resume and ckpt.is_file():
        state = torch.load(ckpt, weights_only=False, map_location=device)
        model.load_state_dict(state["model"])
        mlp.load_state_dict(state["mlp"])
        opt.load_state_dict(state["opt"])
        opt_mlp.load_state_dict(state["opt_mlp"])
        step = int(state["step"])
        rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"].cpu())
        log(f"resumed {ckpt} at step {step}")
        log_path = out / "metrics.jsonl"
        if log_path.is_file():  # drop the steps done after the checkpoint: they are redone
            lines = [line for line in log_path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
            log_path.write_text("".join(line + "\n" for line in lines))
    (out / "config.json").write_text(json.dumps(config, indent=2))
    tile = tuple(config.get("tile", (128, 128)))
    margin = int(config.get("margin", 64))
    bf16 = bool(config.get("bf16", True))
    #: what each metrics row says ran the step (the card's hardware line reads it)
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type
    if bf16 and not native_bf16(device):
        log(
            f"bf16 autocast asked for, but this {device.type} has no native bf16 "
            f"({torch.backends.cpu.get_cpu_capability() if device.type == 'cpu' else device}): "
            "running float32, as emulated bf16 is many times slower (see native_bf16)"
        )
        bf16 = False
    rows = int(config.get("context_rows", 0))
    left_context = bool(config.get("left_context", False))
    workers = int(config.get("workers", 0))
    shape = (tile, margin, rows, left_context)
    if workers > 0:
        loader = torch.utils.data.DataLoader(
            _Batches(config, (seed, step), shape),
            batch_size=None,
            num_workers=workers,
            collate_fn=_identity,
            prefetch_factor=4,
            persistent_workers=True,
        )
        batches = iter(loader)
    else:
        batches = _stream(config, build_sources(config["data"], rng, tile, margin, rows), rng, shape)
    if bf16:
        # nn.Module.to takes memory_format (documented), which torch's type stubs do not list
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    # a run that starts afresh starts its log afresh (a resumed one was trimmed to its checkpoint)
    metrics = open(out / "metrics.jsonl", "a" if step > 0 else "w")
    every = int(config.get("checkpoint_every", 50))
    keep = {int(k) for k in config.get("keep_checkpoints", [])}
    keep_every = int(config.get("keep_every", 0))
    started, start_step = time.perf_counter(), step
    max_seconds = float(config["max_minutes"]) * 60 if "max_minutes" in config else None
    model.train()
    mlp.train()
    if frozen_bn:
        from training.onnx_import import freeze_batch_norm

        freeze_batch_norm(model)
    while step < total:
        si, stage = stage_at(step, steps_per_stage, curriculum)
        t0 = time.perf_counter()
        batch = next(batches)
        t_data = time.perf_counter() - t0
        left = torch.from_numpy(batch.left).to(device)
        right = torch.from_numpy(batch.right).to(device)
        if bf16:
            left, right = left.to(memory_format=torch.channels_last), right.to(memory_format=torch.channels_last)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            fl = model(left)
            fr = model(right)
        th = tile[0]
        fl = fl[..., batch.rows : batch.rows + th, batch.left_margin : batch.left_margin + tile[1]]
        fr = fr[..., batch.rows : batch.rows + th, :]
        s = mine(
            fl.float(),
            fr.float(),
            torch.from_numpy(batch.match_x).to(device),
            torch.from_numpy(batch.occluded).to(device),
            torch.from_numpy(batch.right_real).to(device),
            stage,
            negatives=int(config.get("negatives", 1)),
            far=config.get("far_negatives"),
            boundary=int(config.get("boundary_negatives", 0)),
            boundary_weight=float(config.get("boundary_weight", 0.0)),
            jumps=str(config.get("jumps", "window")),
            all_candidates=config.get("loss", "triplet") != "triplet",
        )
        loss = backbone_loss(config, s, stage.occlusion)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        mlp_loss = bce(mlp, s, stage.occlusion)
        opt_mlp.zero_grad(set_to_none=True)
        mlp_loss.backward()
        opt_mlp.step()
        step += 1
        with torch.no_grad():
            m = s.nocc
            jp = float(((s.pos > s.neg) & m).sum() / m.sum().clamp(min=1))
            rec = {
                "step": step,
                "stage": si,
                **asdict(stage),
                "loss": float(loss),
                "mlp_loss": float(mlp_loss),
                "jp": jp,
                "pos": float(s.pos[m].mean()) if m.any() else None,
                "neg": float(s.neg[m].mean()) if m.any() else None,
                "occ_sim": float(((s.occ_a + s.occ_b) / 2)[s.occ].mean()) if s.occ.any() else None,
                "seconds": round(time.perf_counter() - t0, 3),
                "data_seconds": round(t_data, 3),
                "precision": "bf16" if bf16 else "fp32",
                "device": device_name,
            }
        metrics.write(json.dumps(rec) + "\n")
        metrics.flush()
        if step % 10 == 0 or step == total:
            rate = (time.perf_counter() - started) / max(step - start_step, 1)
            log(
                f"step {step}/{total} stage {si} a={stage.alpha} b=({stage.b1},{stage.b2}) occ={stage.occlusion} "
                f"loss {rec['loss']:.4f} mlp {rec['mlp_loss']:.4f} jp {jp:.3f} {rec['seconds']:.2f}s/step, "
                f"about {rate * (total - step) / 60:.0f} min left"
            )
        kept = step in keep or (keep_every > 0 and step % keep_every == 0)
        out_of_time = max_seconds is not None and time.perf_counter() - started > max_seconds
        if (
            step % every == 0
            or step == total
            or stage_at(step, steps_per_stage, curriculum)[0] != si
            or kept
            or out_of_time
        ):
            state = {
                "model": model.state_dict(),
                "mlp": mlp.state_dict(),
                "opt": opt.state_dict(),
                "opt_mlp": opt_mlp.state_dict(),
                "step": step,
                "config": config,
                "name": name,
                "numpy_rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
            }
            _save(ckpt, state)
            if kept:  # a checkpoint to compare or ship, kept beside last.pt
                _save(out / f"step{step}.pt", state)
        if out_of_time:
            log(f"stopped at step {step}/{total} after max_minutes = {config['max_minutes']}; rerun to resume")
            break
    metrics.close()
    return ckpt
