"""Similarity quality as the paper's Table 1: JP, InterA and AUC.

For every evaluated left pixel (known disparity, not occluded, both samples inside the right
image) one positive at the true disparity D and one negative at D +- U[b1, b2] are drawn; each
method scores both on the same samples:

- JP: share of pixels whose positive similarity beats the negative one (%);
- InterA: intersection of the positive and negative similarity histograms (%, lower is better);
- AUC: area under the ROC curve of positives against negatives (%).

Methods: our network's cosine, its MLP, and zero-mean NCC on 3 x 3 and 5 x 5 windows (the
right image linearly interpolated at the same fractional positions).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from training import models
from training.data.sample import StereoSample
from training.data.tiles import INPUT_MEAN, INPUT_STD
from training.models.mlp import DecisionMLP

INTERVALS = ((1, 4), (2, 6), (2, 40))


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """ROC AUC by the Mann-Whitney statistic (ties count one half)."""
    scores = np.concatenate([pos, neg])
    order = scores.argsort(kind="mergesort")
    ranks = np.empty(scores.size)
    # 1-based ranks, ties sharing their average rank
    _, start, counts = np.unique(scores[order], return_index=True, return_counts=True)
    ranks[order] = np.repeat(start + (counts + 1) / 2.0, counts)
    r_pos = ranks[: pos.size].sum()
    return float((r_pos - pos.size * (pos.size + 1) / 2) / (pos.size * neg.size))


def inter_area(pos: np.ndarray, neg: np.ndarray, bins: int = 100) -> float:
    lo, hi = float(min(pos.min(), neg.min())), float(max(pos.max(), neg.max()))
    hp, _ = np.histogram(pos, bins=bins, range=(lo, hi))
    hn, _ = np.histogram(neg, bins=bins, range=(lo, hi))
    return float(np.minimum(hp / hp.sum(), hn / hn.sum()).sum())


def metrics(pos: np.ndarray, neg: np.ndarray) -> dict[str, float]:
    return {
        "JP": round(100 * float((pos > neg).mean()), 2),
        "InterA": round(100 * inter_area(pos, neg), 2),
        "AUC": round(100 * auc(pos, neg), 2),
        "n": int(pos.size),
    }


def draw_positions(s: StereoSample, b1: float, b2: float, rng: np.random.Generator, limit: int = 30000):
    """(rows, cols, positive x, negative x) of the evaluated pixels (x in right-image columns),
    at most ``limit`` of them, drawn at random."""
    h, w = s.shape
    x = np.arange(w)[None, :] - np.nan_to_num(s.disparity, nan=-1e9)
    sign = np.where(rng.random((h, w)) < 0.5, -1.0, 1.0)
    neg = x + sign * rng.uniform(b1, b2, (h, w))
    ok = np.isfinite(s.disparity) & ~s.occluded & (x >= 2) & (x <= w - 3) & (neg >= 2) & (neg <= w - 3)
    rows, cols = np.nonzero(ok)
    if rows.size > limit:
        pick = np.sort(rng.choice(rows.size, limit, replace=False))
        rows, cols = rows[pick], cols[pick]
    return rows, cols, x[rows, cols].astype(np.float32), neg[rows, cols].astype(np.float32)


def ncc_scores(s: StereoSample, rows, cols, xs, window: int) -> np.ndarray:
    """Zero-mean NCC of the left window at (row, col) and the right window at fractional xs."""
    half = window // 2
    lp = np.pad(s.left, half, mode="symmetric")
    rp = np.pad(s.right, half, mode="symmetric")
    lw, rw = [], []
    for dy in range(-half, half + 1):
        for dx in range(-half, half + 1):
            lw.append(lp[rows + half + dy, cols + half + dx])
            xr = xs + dx + half
            x0 = np.floor(xr).astype(np.int64)
            t = xr - x0
            row = rp[rows + half + dy]
            rw.append(
                row[np.arange(rows.size), x0] * (1 - t)
                + row[np.arange(rows.size), np.minimum(x0 + 1, rp.shape[1] - 1)] * t
            )
    a, b = np.stack(lw, 1), np.stack(rw, 1)
    a -= a.mean(1, keepdims=True)
    b -= b.mean(1, keepdims=True)
    den = np.sqrt((a**2).sum(1) * (b**2).sum(1)) + 1e-9
    return (a * b).sum(1) / den


@torch.no_grad()
def features(model: torch.nn.Module, img: np.ndarray) -> torch.Tensor:
    """Normalised features (1, F, H, W) of a 0..1 grey image (padded to the model's multiple)."""
    x = torch.from_numpy(((img - INPUT_MEAN) / INPUT_STD).astype(np.float32))[None, None]
    xp, (h, w) = models.pad_to_multiple(x, getattr(model, "multiple", 8))
    return F.normalize(model(xp)[..., :h, :w], dim=1)


@torch.no_grad()
def network_scores(
    model, mlp, s: StereoSample, rows, cols, xs_list
) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
    fl, fr = features(model, s.left), features(model, s.right)
    r = torch.from_numpy(rows)
    c = torch.from_numpy(cols)
    left = fl[0, :, r, c].T  # (N, F)
    cos_out, mlp_out = [], []
    for xs in xs_list:
        xt = torch.from_numpy(xs)
        x0 = xt.floor().long()
        t = (xt - x0).unsqueeze(1)
        right = fr[0, :, r, x0].T * (1 - t) + fr[0, :, r, (x0 + 1).clamp(max=fr.shape[-1] - 1)].T * t
        cos_out.append((left * F.normalize(right, dim=1)).sum(1).numpy())
        mlp_out.append(
            torch.sigmoid(mlp(torch.cat([left, F.normalize(right, dim=1)], 1))).numpy() if mlp is not None else None
        )
    return cos_out, mlp_out


def evaluate_samples(model, mlp, samples: list[StereoSample], seed: int = 0) -> dict:
    """Metrics per interval for network cosine, MLP and NCC 3x3 / 5x5 on the same samples."""
    model.eval()
    if mlp is not None:
        mlp.eval()
    out: dict = {}
    for b1, b2 in INTERVALS:
        rng = np.random.default_rng(seed)
        acc: dict[str, list] = {k: [[], []] for k in ("cosine", "mlp", "ncc3", "ncc5")}
        for s in samples:
            rows, cols, xp, xn = draw_positions(s, b1, b2, rng)
            if rows.size == 0:
                continue
            cos, mlps = network_scores(model, mlp, s, rows, cols, [xp, xn])
            for i in range(2):
                acc["cosine"][i].append(cos[i])
                if mlp is not None:
                    acc["mlp"][i].append(mlps[i])
                acc["ncc3"][i].append(ncc_scores(s, rows, cols, (xp, xn)[i], 3))
                acc["ncc5"][i].append(ncc_scores(s, rows, cols, (xp, xn)[i], 5))
        out[f"{b1}-{b2}"] = {k: metrics(np.concatenate(v[0]), np.concatenate(v[1])) for k, v in acc.items() if v[0]}
        out[f"{b1}-{b2}"]["_scores"] = {k: (np.concatenate(v[0]), np.concatenate(v[1])) for k, v in acc.items() if v[0]}
    return out


def plot(result: dict, path: Path, title: str) -> None:
    """Joint distribution (negative vs positive similarity) and ROC curves, one PNG per interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    for key, block in result.items():
        scores = block["_scores"]
        fig, axes = plt.subplots(1, len(scores) + 1, figsize=(4 * (len(scores) + 1), 4))
        for ax, (name, (pos, neg)) in zip(axes, scores.items()):
            ax.hist2d(neg, pos, bins=60, cmap="viridis", norm=LogNorm())
            lo, hi = min(neg.min(), pos.min()), max(neg.max(), pos.max())
            ax.plot([lo, hi], [lo, hi], "w--", lw=1)
            ax.set_xlabel("negative similarity")
            ax.set_ylabel("positive similarity")
            ax.set_title(f"{name}: JP {block[name]['JP']:.1f}")
        ax = axes[-1]
        for name, (pos, neg) in scores.items():
            thr = np.quantile(np.concatenate([pos, neg]), np.linspace(0, 1, 200))
            tpr = [(pos >= t).mean() for t in thr]
            fpr = [(neg >= t).mean() for t in thr]
            ax.plot(fpr, tpr, label=f"{name} AUC {block[name]['AUC']:.1f}")
        ax.plot([0, 1], [0, 1], "k:", lw=1)
        ax.set_xlabel("false positive rate")
        ax.set_ylabel("true positive rate")
        ax.legend(loc="lower right")
        fig.suptitle(f"{title}, negatives at D +- U[{key.replace('-', ', ')}]")
        fig.tight_layout()
        fig.savefig(path / f"{title.replace(' ', '_')}_{key}.png", dpi=80)
        plt.close(fig)


def strip_scores(result: dict) -> dict:
    return {k: {m: v for m, v in block.items() if m != "_scores"} for k, block in result.items()}


def load_checkpoint(path: str | Path) -> tuple[torch.nn.Module, DecisionMLP, dict]:
    state = torch.load(path, weights_only=False, map_location="cpu")
    model = models.create(state["name"])
    model.load_state_dict(state["model"])
    mlp = models.create("mlp")
    assert isinstance(mlp, DecisionMLP)
    mlp.load_state_dict(state["mlp"])
    return model.eval(), mlp.eval(), state


def held_out_aerial(seed: int = 12345, count: int = 6) -> list[StereoSample]:
    """A synthetic aerial set drawn with a seed no training run uses."""
    from training.data.procedural import AerialSceneConfig, aerial_scene

    rng = np.random.default_rng(seed)
    return [aerial_scene(rng, AerialSceneConfig(size=(256, 320))) for _ in range(count)]


def evaluate_checkpoint(checkpoint: str, middlebury_root: str | None, out: str | None) -> dict:
    model, mlp, state = load_checkpoint(checkpoint)
    report: dict = {"checkpoint": str(checkpoint), "step": state["step"], "model": state["name"]}
    sets: dict[str, list[StereoSample]] = {"aerial_heldout": held_out_aerial()}
    if middlebury_root:
        from training.data import middlebury as mb

        sets["cones"] = [mb.load(middlebury_root, "cones")]
    out_dir = Path(out) if out else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    for name, samples in sets.items():
        res = evaluate_samples(model, mlp, samples)
        if out_dir:
            plot(res, out_dir, name)
        report[name] = strip_scores(res)
    text = json.dumps(report, indent=2)
    print(text)
    if out_dir:
        (out_dir / "similarity_report.json").write_text(text + "\n")
    return report
