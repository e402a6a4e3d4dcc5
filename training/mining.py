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
either side of a nearby jump), and a loss weight ``1 + boundary_weight`` on pixels near a jump.
"Near a jump" is, with ``jumps="window"`` (the shipped runs), a disparity range of more than
2 px in the window, which also fires on slants; with ``jumps="steps"`` a step of more than
2 px between adjacent pixels, dilated by ``boundary`` px.

With ``all_candidates`` every candidate keeps its similarity with gradients (``Samples.cands``),
for losses that train against all of them rather than the hardest alone.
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


#: The shipped runs' curriculum. Its third and fourth stages (alpha 1, b1 1) draw positives up to
#: 1 px from the truth and negatives from 1 px: they contradict each other; new configs give
#: their own ``curriculum`` (``check_curriculum``).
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


def check_curriculum(stages: list) -> tuple[Stage, ...]:
    """Stages from a config's ``curriculum`` ([alpha, b1, b2] or [alpha, b1, b2, occlusion] each);
    refuses a stage whose negatives can fall among its positives (b1 < alpha + 1) or whose
    interval is empty."""
    out = []
    for i, row in enumerate(stages):
        if len(row) not in (3, 4):
            raise ValueError(f"curriculum stage {i}: expected [alpha, b1, b2(, occlusion)], got {row!r}")
        st = Stage(float(row[0]), float(row[1]), float(row[2]), bool(row[3]) if len(row) == 4 else False)
        if st.alpha < 0 or st.b1 < st.alpha + 1 or st.b2 < st.b1:
            raise ValueError(
                f"curriculum stage {i} {row!r}: need 0 <= alpha, alpha + 1 <= b1 <= b2 "
                "(negatives at least 1 px beyond the positives' jitter)"
            )
        out.append(st)
    if not out:
        raise ValueError("the curriculum has no stage")
    return tuple(out)


class RightColumns:
    """Right features (B, F, H, Wr) read at fractional columns by linear interpolation, one
    (B, H, W) array of columns per read; rows are kept channel-last so that a read copies
    whole feature vectors (``index_select``, whose backward is an ``index_add``)."""

    def __init__(self, fr: torch.Tensor) -> None:
        self.b, self.f, self.h, self.wr = fr.shape
        self.rows = fr.permute(0, 2, 3, 1).reshape(-1, self.f)
        self._base: torch.Tensor | None = None

    def at(self, x: torch.Tensor) -> torch.Tensor:
        """Features at columns x (B, H, W) -> (B, H, W, F); columns are clamped to the tile."""
        b, h, w = x.shape
        if self._base is None or self._base.shape[-1] != w:
            rows = torch.arange(b * h, device=x.device).view(b, h, 1) * self.wr
            self._base = rows.expand(b, h, w)
        x = x.clamp(0, self.wr - 1)
        x0 = x.floor().long().clamp(0, self.wr - 1)
        x1 = (x0 + 1).clamp(max=self.wr - 1)
        t = (x - x0.to(x.dtype)).unsqueeze(-1)
        g0 = self.rows.index_select(0, (self._base + x0).flatten()).view(b, h, w, self.f)
        g1 = self.rows.index_select(0, (self._base + x1).flatten()).view(b, h, w, self.f)
        return g0 * (1 - t) + g1 * t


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
    #: with ``all_candidates``: similarity of every negative candidate (B, K, H, W), with
    #: gradients, and where each is usable
    cands: torch.Tensor | None = None
    cand_ok: torch.Tensor | None = None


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


def jump_mask(match_x: torch.Tensor, radius: int, step: float = 2.0) -> torch.Tensor:
    """Pixels within ``radius`` px (Chebyshev) of a depth jump, (B, H, W) bool: a jump is a
    disparity step of more than ``step`` px between two known horizontally or vertically
    adjacent pixels (both sides marked)."""
    cols = torch.arange(match_x.shape[-1], dtype=match_x.dtype, device=match_x.device)
    d = cols - match_x
    jump = torch.zeros_like(d, dtype=torch.bool)
    for dim in (1, 2):
        a, b = d.narrow(dim, 0, d.shape[dim] - 1), d.narrow(dim, 1, d.shape[dim] - 1)
        j = (a - b).abs() > step  # NaN (unknown) compares False
        jump.narrow(dim, 0, d.shape[dim] - 1).logical_or_(j)
        jump.narrow(dim, 1, d.shape[dim] - 1).logical_or_(j)
    k = 2 * radius + 1
    return F.max_pool2d(jump.float().unsqueeze(1), k, 1, radius).squeeze(1) > 0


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
    jumps: str = "window",
    all_candidates: bool = False,
) -> Samples:
    """Mine positives and negatives for every pixel of the left tiles; with ``negatives`` > 1
    the hardest of that many candidates (odd ones drawn up to ``far`` pixels away) is kept, and
    with ``boundary`` > 0 the disparities of the surfaces within that many px compete too."""
    if jumps not in ("window", "steps"):
        raise ValueError(f"jumps must be 'window' or 'steps', not {jumps!r}")
    fl = F.normalize(fl.float(), dim=1)
    fr = F.normalize(fr.float(), dim=1)
    b, _, h, w = fl.shape
    wr = fr.shape[-1]
    right = RightColumns(fr)
    flc = fl.permute(0, 2, 3, 1)  # (B, H, W, F), as the reads come

    def sim(x: torch.Tensor) -> torch.Tensor:
        return (flc * right.at(x)).sum(-1)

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

    pos_f = right.at(pos_x)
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
        if jumps == "window":
            near = known & torch.isfinite(hi) & torch.isfinite(lo) & (hi - lo > 2)
        else:
            near = known & jump_mask(match_x, boundary)
        weight = 1.0 + boundary_weight * near.float()
    cands: list[torch.Tensor] = []
    cand_ok: list[torch.Tensor] = []
    if all_candidates:
        cands.append(sim(neg_x))
        cand_ok.append(neg_ok)
    if negatives > 1 or extra:
        with torch.no_grad():
            best = torch.where(neg_ok, sim(neg_x), torch.full_like(mx, -2.0))
        draws = [None] * (negatives - 1) + extra
        for k, draw in enumerate(draws, start=1):
            if draw is None:
                b2 = far if (far is not None and k % 2 == 1) else stage.b2
                s_k = torch.where(rnd() < 0.5, -1.0, 1.0)
                x_k = mx + s_k * (stage.b1 + rnd() * (b2 - stage.b1))
                ok_k = inside(x_k)
            else:
                x_k, ok_k = draw[0], draw[1] & inside(draw[0])
            if all_candidates:
                sim_k = sim(x_k)
                cands.append(sim_k)
                cand_ok.append(ok_k)
                sim_k = sim_k.detach()
            else:
                with torch.no_grad():
                    sim_k = sim(x_k)
            with torch.no_grad():
                c_k = torch.where(ok_k, sim_k, torch.full_like(mx, -2.0))
                harder = c_k > best
            best = torch.where(harder, c_k, best)
            neg_x = torch.where(harder, x_k, neg_x)
            neg_ok = neg_ok | harder
    neg_f = right.at(neg_x)  # the chosen negatives, gathered once with gradients
    nocc = known & ~occluded & inside(pos_x) & neg_ok
    # occluded pixels: one negative near the (hidden) match, one further along the line
    occ_ax = mx + (2 * rnd() - 1) * (stage.b1 + 1)
    occ_bx = mx + sign * (stage.b1 + rnd() * (stage.b2 - stage.b1))
    occ_fa, occ_fb = right.at(occ_ax), right.at(occ_bx)
    occ = known & occluded & inside(occ_ax) & inside(occ_bx)

    def chw(a: torch.Tensor) -> torch.Tensor:  # (B, F, H, W) views, as Samples documents
        return a.permute(0, 3, 1, 2)

    return Samples(
        (flc * pos_f).sum(-1),
        (flc * neg_f).sum(-1),
        nocc,
        (flc * occ_fa).sum(-1),
        (flc * occ_fb).sum(-1),
        occ,
        fl,
        chw(pos_f),
        chw(neg_f),
        chw(occ_fa),
        chw(occ_fb),
        weight,
        torch.stack(cands, 1) if cands else None,
        torch.stack(cand_ok, 1) if cands else None,
    )
