"""``preview.png``: one sheet to look at a match: the left image, the disparity in a perceptual
colour map with a colour bar in pixels, the similarity and the occlusion mask, each labelled.

Nodata (NaN) is drawn grey. Large images are decimated (every k-th pixel) to at most
``MAX_SIDE`` px on their long side before drawing; the sheet says so in its title.
Matplotlib renders off screen (the Agg canvas): no display, no pyplot state.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

MAX_SIDE = 1024
NODATA_GREY = "#9a9a9a"
DISPARITY_CMAP = "viridis"
SIMILARITY_CMAP = "magma"


def _decimate(a: np.ndarray, step: int) -> np.ndarray:
    return a[::step, ::step] if step > 1 else a


def render(
    path: str | Path,
    left: np.ndarray,
    disparity: np.ndarray,
    similarity: np.ndarray,
    occlusion: np.ndarray,
    title: str = "",
) -> Path:
    """Draw the sheet into ``path`` (PNG, written under a temporary name, then renamed).

    ``left`` is the grey left image (any numeric type, drawn between its 1st and 99th
    percentiles), ``disparity`` and ``similarity`` float32 with NaN at nodata, ``occlusion``
    uint8 (1 = occluded)."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    h, w = disparity.shape
    step = max(1, -(-max(h, w) // MAX_SIDE))
    grey = _decimate(left, step).astype(np.float32)
    disp = _decimate(disparity, step)
    sim = _decimate(similarity, step)
    occ = _decimate(occlusion, step)
    nodata = np.isnan(disp)

    finite = disp[~nodata]
    lo, hi = np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0)
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    g_lo, g_hi = np.percentile(grey, [1, 99]) if grey.size else (0.0, 1.0)

    aspect = grey.shape[0] / grey.shape[1]
    panel_w = 5.0
    fig = Figure(figsize=(2 * panel_w + 1.4, 2 * panel_w * aspect + 1.3), dpi=110, layout="constrained")
    axes = fig.subplots(2, 2)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])

    axes[0, 0].imshow(grey, cmap="gray", vmin=g_lo, vmax=max(g_hi, g_lo + 1e-6), interpolation="nearest")
    axes[0, 0].set_title("left image")

    dcmap = colormaps[DISPARITY_CMAP].with_extremes(bad=NODATA_GREY)
    im = axes[0, 1].imshow(np.ma.masked_invalid(disp), cmap=dcmap, vmin=lo, vmax=hi, interpolation="nearest")
    axes[0, 1].set_title("disparity (grey: nodata)")
    fig.colorbar(im, ax=axes[0, 1], label="disparity (px)", shrink=0.9)

    scmap = colormaps[SIMILARITY_CMAP].with_extremes(bad=NODATA_GREY)
    im = axes[1, 0].imshow(np.ma.masked_invalid(sim), cmap=scmap, vmin=0.0, vmax=1.0, interpolation="nearest")
    axes[1, 0].set_title("similarity")
    fig.colorbar(im, ax=axes[1, 0], label="similarity (0..1)", shrink=0.9)

    occ_rgb = np.empty((*occ.shape, 3), np.float32)
    occ_rgb[:] = 1.0
    occ_rgb[occ.astype(bool)] = (0.85, 0.15, 0.1)
    occ_rgb[nodata] = 0.6
    axes[1, 1].imshow(occ_rgb, interpolation="nearest")
    share = float(occ[~nodata].mean() * 100) if (~nodata).any() else 0.0
    axes[1, 1].set_title(f"occlusion (red: occluded, {share:.1f}% of valid)")

    scale = f"  (1 in {step} pixels shown)" if step > 1 else ""
    fig.suptitle(f"{title}  {w} x {h} px{scale}".strip())

    path = Path(path)
    tmp = path.with_name(f".{path.name}.part")
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
    return path
