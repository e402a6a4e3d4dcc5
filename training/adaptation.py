"""Adapt a shipped model to a user's own pairs without ground truth (``python -m training adapt``).

Self-training after Tonioni et al. (ICCV 2017), who adapted stereo networks with confidence-
filtered classic stereo as labels:

1. Pseudo-labels: the pipeline runs on each pair of the manifest (the batch client's format)
   twice, with the base model and with NCC, both views and the left-right check each time. A
   pixel is kept where both runs find it consistent (neither occluded nor mismatched), the two
   disparities agree within ``agree_px``, and the learned similarity reaches
   ``min_similarity``. Labels are stored under ``OUT/labels/<id>.npz`` with their statistics
   (``OUT/labels/stats.json``); a rerun reuses them while the pair's files are unchanged.
2. Fine-tuning: the training loop (``training.loop``) starts from the base's feature graph
   (``training.onnx_import``, batch norms frozen) and trains on the labelled pixels mixed with
   generated scenes (``generated_share``), which keep what pseudo-labels lack (occlusions,
   depth jumps, textureless areas, where the filters leave no label). Checkpoints under
   ``OUT/run``; a rerun resumes.
3. Export: ``OUT/NEW.onnx`` and its MLP graphs through ``training.export``; the base's SGM
   penalties, occlusion thresholds and fusion classifier of its own (``similarity fused``) are
   carried over, or with ``refit_fusion`` the classifier is fitted again (``training.fusion.fit``:
   the base's input spec and recipe, the pseudo-labelled pairs added to its scenes): into the
   adapted card when it reads the adapted cosine, else as the fusion model ``NEW-fusion`` (the
   shipped one reads no feature, so adapting the features alone does not change it); it gains
   on the new sensor and loses on the held-out real pair:
   ``python -m benchmarks.adaptation_shift --refit-fusion``, docs/history/status.md); the int8 graph is
   quantised again when the base ships one; the card records the base and its SHA-256, every
   pair with its files' SHA-256, the label statistics, the steps and the wall time.

With a Middlebury root, its training scenes (tsukuba, venus, teddy; never cones) join the
fusion refit, as they joined the base's, and (``anchor``) take a third of the generated share of
the fine-tune's batches: real imagery with true labels, so that the model keeps what it knew of
real scenes while it learns the new sensor.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from service.client import manifest as manifest_io
from service.inference import card as card_schema
from service.inference import registry
from service.pipeline.matcher import match
from service.plan import config_for, disparity_range
from service.run import read_pair
from training.data import pseudo
from training.data.sample import StereoSample

#: the shared fine-tuning recipe; ``adapt`` sets init, steps and the data mix
BASE_CONFIG: dict = {
    "model": "msaff",
    "seed": 5,
    "threads": 2,
    "bf16": True,
    "tile": [128, 128],
    "margin": 64,
    "context_rows": 16,
    "left_context": True,
    "batch": 4,
    "lr": 2.5e-4,
    "lr_factors": [1.0, 1.0, 1.0],
    "mlp_lr": 1e-3,
    "loss": "infonce",
    "temperature": 0.1,
    "positive_weight": 0.5,
    "negatives": 6,
    "far_negatives": 24.0,
    "boundary_negatives": 8,
    "boundary_weight": 2.0,
    "jumps": "steps",
    "checkpoint_every": 20,
    "curriculum": [[0, 1, 4]],
}


LABEL_FIELDS = ("id", "pixels", "consistent", "agreeing", "kept", "share")
MIDDLEBURY_TRAINING = ("tsukuba", "venus", "teddy")  # cones is held out from everything


@dataclass(frozen=True)
class FusionRecipe:
    """How ``adapt`` fits the fusion classifier again: the shipped classifier's recipe
    (``python -m training fuse --scenes 12 --minutes 2.5 --pixels 10000 --middlebury-pixels
    80000 --check-scenes 2``, in its card), with the pseudo-labelled pairs at ``pseudo_pixels``
    each (0: the classifier learns the adapted features on the base's scenes only). ``steps``: a
    fixed number of optimiser steps instead of ``minutes`` (the same classifier on every machine)."""

    scenes: int = 12
    minutes: float = 2.5
    steps: int | None = None
    pixels: int = 10000
    middlebury_pixels: int = 80000
    check_scenes: int = 2
    pseudo_pixels: int = 10000


@dataclass(frozen=True)
class LabelStats:
    """How many pixels of a pair each filter kept (counts over the pair's valid left pixels)."""

    id: str
    pixels: int
    consistent: int  # both runs: neither occluded nor mismatched
    agreeing: int  # ... and the two disparities within agree_px
    kept: int  # ... and the learned similarity at least min_similarity
    seconds: float

    @property
    def share(self) -> float:
        return self.kept / max(self.pixels, 1)


def _file_sha(row: manifest_io.Row) -> dict[str, str]:
    return {k: card_schema.sha256_file(p) for k, p in row.files().items()}


def pseudo_labels(
    row: manifest_io.Row,
    base: str,
    similarity: str,
    agree_px: float = 1.0,
    min_similarity: float = 0.75,
) -> tuple[StereoSample, LabelStats]:
    """The pair of ``row`` with its pseudo-labels (NaN where no label) and their statistics."""
    t0 = time.perf_counter()
    pair = read_pair(row.left, row.right, row.left_mask, row.right_mask)
    lo, hi = disparity_range(pair.left.shape[1], row.params.disp_min, row.params.disp_max)
    learned = config_for(row.params.model_copy(update={"model": base, "similarity": similarity}))
    ncc = config_for(row.params.model_copy(update={"model": "ncc"}))
    a = match(pair.left_grey, pair.right_grey, lo, hi, pair.left_valid, pair.right_valid, learned)
    b = match(pair.left_grey, pair.right_grey, lo, hi, pair.left_valid, pair.right_valid, ncc)
    valid = pair.left_valid & np.isfinite(a.disparity) & np.isfinite(b.disparity)
    consistent = valid & (a.occlusion == 0) & ~a.mismatch & (b.occlusion == 0) & ~b.mismatch
    with np.errstate(invalid="ignore"):
        agreeing = consistent & (np.abs(a.disparity - b.disparity) <= agree_px)
        kept = agreeing & (a.similarity >= min_similarity)
    labels = np.where(kept, a.disparity, np.nan).astype(np.float32)
    sample = StereoSample(
        pair.left_grey.astype(np.float32),
        pair.right_grey.astype(np.float32),
        labels,
        np.zeros(labels.shape, bool),  # no occlusion labels: unlabelled pixels are only unknown
        source=f"pseudo/{row.id}",
    )
    stats = LabelStats(
        row.id,
        int(pair.left_valid.sum()),
        int(consistent.sum()),
        int(agreeing.sum()),
        int(kept.sum()),
        round(time.perf_counter() - t0, 2),
    )
    return sample, stats


def label_all(
    rows: list[manifest_io.Row],
    out: Path,
    base: str,
    similarity: str,
    agree_px: float,
    min_similarity: float,
    log=print,
) -> list[dict]:
    """Labels of every row under ``out/labels`` (reused while a pair's files and the filters are
    unchanged); returns the statistics, one dict per pair."""
    folder = out / "labels"
    folder.mkdir(parents=True, exist_ok=True)
    stats_path = folder / "stats.json"
    done = {s["id"]: s for s in json.loads(stats_path.read_text())} if stats_path.is_file() else {}
    filters = {"base": base, "similarity": similarity, "agree_px": agree_px, "min_similarity": min_similarity}
    stats: list[dict] = []
    for i, row in enumerate(rows, 1):
        sha = _file_sha(row)
        old = done.get(row.id)
        if old and old.get("sha256") == sha and old.get("filters") == filters and (folder / f"{row.id}.npz").is_file():
            stats.append(old)
            log(f"[{i}/{len(rows)}] {row.id}: labels kept from an earlier run ({100 * old['share']:.1f}% labelled)")
            continue
        sample, st = pseudo_labels(row, base, similarity, agree_px, min_similarity)
        pseudo.save(folder / f"{row.id}.npz", sample)
        entry = {**asdict(st), "share": round(st.share, 4), "sha256": sha, "filters": filters}
        stats.append(entry)
        done[row.id] = entry
        stats_path.write_text(json.dumps(list(done.values()), indent=2) + "\n")
        log(
            f"[{i}/{len(rows)}] {row.id}: {100 * st.share:.1f}% of {st.pixels} px labelled "
            f"(consistent {100 * st.consistent / max(st.pixels, 1):.1f}%, agreeing "
            f"{100 * st.agreeing / max(st.pixels, 1):.1f}%), {st.seconds:.1f} s"
        )
    return stats


def adapt(
    manifest: str | Path,
    base: str,
    out: str | Path,
    name: str | None = None,
    steps: int = 300,
    minutes: float | None = None,
    similarity: str = "cosine",
    agree_px: float = 1.0,
    min_similarity: float = 0.75,
    generated_share: float = 0.4,
    int8: bool = True,
    overrides: dict | None = None,
    middlebury: str | None = None,
    anchor: bool = True,
    refit_fusion: bool = False,
    fusion: FusionRecipe = FusionRecipe(),
    log=print,
) -> Path:
    """Label, fine-tune and export; returns the new card's path. Resumable at every stage."""
    from training.export import export_checkpoint
    from training.loop import train

    t0 = time.perf_counter()
    out = Path(out)
    rows = manifest_io.load(manifest)
    card = registry.get(base)
    if card.features is None:
        raise ValueError(
            f"model {base!r} runs no feature network to adapt; adapt a feature model (msaff) and refit "
            "its fusion with refit_fusion (--refit-fusion)"
        )
    name = name or f"{base}-adapted"
    if name == base:
        raise ValueError("the adapted model needs a name of its own (--name)")
    if not 0 <= generated_share < 1:
        raise ValueError("generated_share must be in [0, 1)")
    stats = label_all(rows, out, base, similarity, agree_px, min_similarity, log)
    sha = {s["id"]: s["sha256"] for s in stats}
    labelled = [out / "labels" / f"{s['id']}.npz" for s in stats if s["kept"] > 0]
    if not labelled:
        raise ValueError("no pixel of any pair passed the filters: nothing to adapt on (lower --min-similarity?)")
    data: dict = {"labels": [str(p) for p in labelled], "labels_weight": 1.0 - generated_share}
    if generated_share > 0:
        anchored = bool(middlebury) and anchor
        parts = 3 if anchored else 2
        data.update({"aerial": generated_share / parts, "warped": generated_share / parts, "pool": 8, "refresh": 0.2})
        if anchored:
            data.update(
                {
                    "middlebury": generated_share / parts,
                    "middlebury_root": str(middlebury),
                    "middlebury_scenes": list(MIDDLEBURY_TRAINING),
                }
            )
    config = {
        **BASE_CONFIG,
        "model": card.architecture,
        "init": str(card.features),
        "steps_per_stage": [int(steps)],
        "data": data,
    }
    if minutes is not None:
        config["max_minutes"] = float(minutes)
    config.update(overrides or {})
    t_train = time.perf_counter()
    last = train(config, out / "run", log=log)
    train_seconds = time.perf_counter() - t_train
    import torch

    done_steps = int(torch.load(last, weights_only=False, map_location="cpu")["step"])
    if done_steps < steps:
        log(f"stopped at step {done_steps} of {steps}: rerun the same command to finish, then it exports")
        return out / f"{name}.card.json"
    export_checkpoint(str(last), str(out), name, hardware=None)
    path = card_schema.card_path(out, name)
    new = card_schema.load(path)
    _inherit(new, card, out)
    source = _fusion_source(card)
    refit = refit_fusion and source is not None
    fusion_name = f"{name}-fusion" if source is not None and source.is_fusion else name
    new.training["adaptation"] = {
        "base": {"name": base, "sha256": card.features_sha256},
        "manifest": str(manifest),
        "pairs": [  # the files' SHA-256 as labelling hashed them (label_all), not read again
            {"id": r.id, "files": {k: p.name for k, p in r.files().items()}, "sha256": sha[r.id]} for r in rows
        ],
        "pseudo_labels": [{k: s[k] for k in LABEL_FIELDS} for s in stats],
        "filters": {"similarity": similarity, "agree_px": agree_px, "min_similarity": min_similarity},
        "generated_share": generated_share,
        "middlebury_in_batches": list(MIDDLEBURY_TRAINING) if data.get("middlebury") else [],
        "middlebury_in_fusion": list(MIDDLEBURY_TRAINING) if middlebury and refit else [],
        "fusion": (f"refitted as {fusion_name}" if refit else ("inherited" if new.fusion else None)),
        "steps": done_steps,
        "train_seconds": round(train_seconds, 1),
        "wall_seconds": round(time.perf_counter() - t0, 1),
        "date": dt.date.today().isoformat(),
    }
    card_schema.save(new, path)
    if refit and source is not None:
        _refit_fusion(name, fusion_name, out, source, labelled, middlebury, fusion, log)
    if card.int8 is not None and int8:
        from training.quantize import quantize

        log(quantize(out / f"{name}.onnx", None, 16))
    registry.get(name, out)  # the new card checks like a shipped one
    log(f"adapted model {name} in {out} ({done_steps} steps, {time.perf_counter() - t0:.0f} s)")
    return path


def _fusion_source(base: registry.ModelCard) -> registry.ModelCard | None:
    """The fusion classifier a refit starts from: the base's own (one that reads its cosine), or
    the fusion model its ``fused`` similarity moved to; None when it has neither."""
    if base.fusion is not None:
        return base
    return registry.get(base.moved["fused"]) if "fused" in base.moved else None


def _inherit(new: card_schema.CardDocument, base: registry.ModelCard, out: Path) -> None:
    """Carry the base's fusion classifier (one of its own), SGM penalties and occlusion
    thresholds over. A similarity of the base that moved to a model of its own stays there: the
    adapted model's default is then its cosine."""
    doc = card_schema.CardDocument.model_validate(base.card)
    new.sgm = dict(doc.sgm)
    new.occlusion = dict(doc.occlusion)
    new.default_similarity = None if doc.default_similarity in base.moved else doc.default_similarity
    new.default_learned_levels = doc.default_learned_levels
    if doc.fusion is not None and base.fusion is not None:
        target = out / base.fusion.name
        if base.fusion.resolve() != target.resolve():
            shutil.copyfile(base.fusion, target)
        new.fusion = doc.fusion
        new.record_file(target)
    new.training["inherited_from_base"] = [
        k for k, v in (("sgm", doc.sgm), ("occlusion", doc.occlusion), ("fusion", doc.fusion)) if v
    ]


def _refit_fusion(
    name: str,
    fusion_name: str,
    out: Path,
    base: registry.ModelCard,
    labelled: list[Path],
    middlebury: str | None,
    recipe: FusionRecipe,
    log=print,
) -> None:
    """Fit the fusion classifier again: ``base``'s input spec (the base model's own classifier,
    or the fusion model its ``fused`` moved to), its recipe's generated (and Middlebury) scenes,
    and the pseudo-labelled pairs. One that reads the cosine reads the adapted features and goes
    into the adapted card ``name``; one that reads none becomes the fusion model ``fusion_name``
    in ``out``, with the base fusion's SGM penalties and occlusion threshold."""
    from service.pipeline.matching_cost.fusion.spec import FusionSpec
    from training.fusion import fit

    spec = FusionSpec.from_card(base)
    hidden = int((base.card.get("fusion") or {}).get("hidden", [16])[0])
    t0 = time.perf_counter()
    entry = fit(
        name,
        out,
        spec,
        middlebury,
        recipe.scenes,
        recipe.minutes,
        hidden,
        recipe.pixels,
        check_scenes=recipe.check_scenes,
        middlebury_pixels=recipe.middlebury_pixels,
        extra=[pseudo.load(p) for p in labelled] if recipe.pseudo_pixels > 0 else [],
        extra_pixels=recipe.pseudo_pixels,
        command="python -m training adapt (training.adaptation.FusionRecipe)",
        fusion_name=None if spec.cosine else fusion_name,
        steps=recipe.steps,
        log=log,
    )
    stale = out / base.fusion.name if base.fusion else None  # the copy _inherit made, now replaced
    if stale is not None and base.fusion is not None and stale.resolve() != base.fusion.resolve() and stale.is_file():
        stale.unlink()
    doc = card_schema.load(card_schema.card_path(out, name))
    doc.training["inherited_from_base"] = [k for k in doc.training.get("inherited_from_base", []) if k != "fusion"]
    doc.training["adaptation"]["fusion_recipe"] = asdict(recipe)
    card_schema.save(doc, card_schema.card_path(out, name))
    if not spec.cosine:  # the fusion model of its own: the base fusion's penalties and threshold
        path = card_schema.card_path(out, fusion_name)
        fused = card_schema.load(path)
        source = card_schema.CardDocument.model_validate(base.card)
        fused.sgm = {k: v for k, v in source.sgm.items() if k == "fused"}
        fused.occlusion = {k: v for k, v in source.occlusion.items() if k == "fused"}
        fused.training["adaptation"] = {**doc.training["adaptation"], "refitted_from": base.name}
        card_schema.save(fused, path)
    log(f"fusion classifier refitted ({entry['cells']} cells, {time.perf_counter() - t0:.0f} s)")
