"""Ensemble sample mining (DeepSim-Nets): whole tiles, positives at D + U[-a, a], negatives at
D +- U[b1, b2] along the epipolar line, gathered from the right feature map by linear
interpolation; samples outside the right image are masked; occluded pixels give negatives only.

Hard-negative option (ours, for short CPU runs where the single random negative soon stops
giving gradient): ``negatives`` candidates per pixel, half at D +- U[b1, b2] and half at
D +- U[b1, far] (distant look-alikes along the line, which the cost volume sees but the
curriculum's intervals never reach); the one the network scores highest is the negative.

Boundary option (ours, against foreground fattening, which the shipped CPU model showed: on
cones nearly all its errors lie within 8 px of a depth jump, too large): two more candidates
per pixel, the largest and the smallest true disparity within ``boundary`` px (the surfaces on
either side of a nearby jump), and a loss weight ``1 + boundary_weight`` on pixels that have a
jump of more than 2 px that close.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class Stage:
    """One curriculum stage: positive jitter ``alpha``, negative interval [b1, b2], occlusion term."""

    alpha: float
    b1: float
    b2: float
    occlusion: bool = False


CURRICULUM = (
    Stage(1, 2, 8),
    Stage(1, 2, 6),
    Stage(1, 1, 5),
    Stage(1, 1, 4),
    Stage(0, 2, 8),
    Stage(0, 2, 6),
    Stage(0, 1, 5),
    Stage(0, 1, 4),
    Stage(0, 1, 4, occlusion=True),
)


def gather_columns(fr: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Right features (B, F, H, Wr) at fractional columns x (B, H, W) -> (B, F, H, W)."""
    b, f, h, wr = fr.shape
    x = x.clamp(0, wr - 1)
    x0 = x.floor().long().clamp(0, wr - 1)
    x1 = (x0 + 1).clamp(max=wr - 1)
    t = (x - x0.to(x.dtype)).unsqueeze(1)
    idx0 = x0.unsqueeze(1).expand(b, f, h, -1)
    idx1 = x1.unsqueeze(1).expand(b, f, h, -1)
    return torch.gather(fr, 3, idx0) * (1 - t) + torch.gather(fr, 3, idx1) * t


@dataclass
class Samples:
    """Cosine similarities and features of the mined pairs, with their masks (B, H, W)."""

    pos: torch.Tensor
    neg: torch.Tensor
    nocc: torch.Tensor  # mask of usable non-occluded pixels
    occ_a: torch.Tensor  # occluded pixels: two negatives
    occ_b: torch.Tensor
    occ: torch.Tensor
    left_feat: torch.Tensor  # normalised (B, F, H, W)
    pos_feat: torch.Tensor
    neg_feat: torch.Tensor
    occ_feat_a: torch.Tensor
    occ_feat_b: torch.Tensor
    #: per-pixel loss weight (B, H, W); None: uniform
    weight: torch.Tensor | None = None


def neighbour_disparities(match_x: torch.Tensor, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Largest and smallest known disparity (left column - match_x) within ``radius`` px of each
    pixel, (B, H, W) each; -inf / +inf where none is known."""
    cols = torch.arange(match_x.shape[-1], dtype=match_x.dtype, device=match_x.device)
    d = cols - match_x
    known = torch.isfinite(d)
    k = 2 * radius + 1
    hi = F.max_pool2d(torch.where(known, d, -torch.inf).unsqueeze(1), k, 1, radius).squeeze(1)
    lo = -F.max_pool2d(torch.where(known, -d, -torch.inf).unsqueeze(1), k, 1, radius).squeeze(1)
    return hi, lo


def mine(
    fl: torch.Tensor,
    fr: torch.Tensor,
    match_x: torch.Tensor,
    occluded: torch.Tensor,
    right_real: torch.Tensor,
    stage: Stage,
    generator: torch.Generator | None = None,
    negatives: int = 1,
    far: float | None = None,
    boundary: int = 0,
    boundary_weight: float = 0.0,
) -> Samples:
    """Mine positives and negatives for every pixel of the left tiles; with ``negatives`` > 1
    the hardest of that many candidates (odd ones drawn up to ``far`` pixels away) is kept, and
    with ``boundary`` > 0 the disparities of the surfaces within that many px compete too."""
    fl = F.normalize(fl.float(), dim=1)
    fr = F.normalize(fr.float(), dim=1)
    b, _, h, w = fl.shape
    wr = fr.shape[-1]
    known = torch.isfinite(match_x)
    mx = torch.where(known, match_x, torch.zeros_like(match_x))
    rnd = lambda: torch.rand(mx.shape, generator=generator, device=mx.device)  # noqa: E731
    sign = torch.where(rnd() < 0.5, -1.0, 1.0)
    pos_x = mx + (2 * rnd() - 1) * stage.alpha
    neg_x = mx + sign * (stage.b1 + rnd() * (stage.b2 - stage.b1))

    def inside(x):
        xi = x.round().long().clamp(0, wr - 1)
        real = torch.gather(right_real, 2, xi)
        return (x >= 0) & (x <= wr - 1) & real

    pos_f = gather_columns(fr, pos_x)
    neg_ok = inside(neg_x)
    weight = None
    extra: list[tuple[torch.Tensor, torch.Tensor]] = []
    if boundary > 0:
        cols = torch.arange(w, dtype=mx.dtype, device=mx.device)
        hi, lo = neighbour_disparities(match_x, boundary)
        for dn in (hi, lo):
            x_n = cols - torch.where(torch.isfinite(dn), dn, torch.zeros_like(dn))
            ok_n = known & torch.isfinite(dn) & ((x_n - mx).abs() >= stage.b1)
            extra.append((x_n, ok_n))
        near = known & torch.isfinite(hi) & torch.isfinite(lo) & (hi - lo > 2)
        weight = 1.0 + boundary_weight * near.float()
    if negatives > 1 or extra:
        with torch.no_grad():
            best = torch.where(neg_ok, (fl * gather_columns(fr, neg_x)).sum(1), torch.full_like(mx, -2.0))
        draws = [None] * (negatives - 1) + extra
        for k, draw in enumerate(draws, start=1):
            if draw is None:
                b2 = far if (far is not None and k % 2 == 1) else stage.b2
                s_k = torch.where(rnd() < 0.5, -1.0, 1.0)
                x_k = mx + s_k * (stage.b1 + rnd() * (b2 - stage.b1))
                ok_k = inside(x_k)
            else:
                x_k, ok_k = draw[0], draw[1] & inside(draw[0])
            with torch.no_grad():
                c_k = torch.where(ok_k, (fl * gather_columns(fr, x_k)).sum(1), torch.full_like(mx, -2.0))
                harder = c_k > best
            best = torch.where(harder, c_k, best)
            neg_x = torch.where(harder, x_k, neg_x)
            neg_ok = neg_ok | harder
    neg_f = gather_columns(fr, neg_x)  # the chosen negatives, gathered once with gradients
    nocc = known & ~occluded & inside(pos_x) & neg_ok
    # occluded pixels: one negative near the (hidden) match, one further along the line
    occ_ax = mx + (2 * rnd() - 1) * (stage.b1 + 1)
    occ_bx = mx + sign * (stage.b1 + rnd() * (stage.b2 - stage.b1))
    occ_fa, occ_fb = gather_columns(fr, occ_ax), gather_columns(fr, occ_bx)
    occ = known & occluded & inside(occ_ax) & inside(occ_bx)
    cos = lambda a: (fl * a).sum(1)  # noqa: E731
    return Samples(
        cos(pos_f), cos(neg_f), nocc, cos(occ_fa), cos(occ_fb), occ, fl, pos_f, neg_f, occ_fa, occ_fb, weight
    )
