"""Losses of DeepSim-Nets: triplet margin on cosine similarities for the backbone, BCE for the
MLP, and their occlusion-aware forms (paper eq. 6 and 7).

Two backbone losses of ours train against every mined candidate (``Samples.cands``) rather than
the hardest alone: ``multi_triplet`` (the mean hinge over all candidates that break the margin)
and ``infonce`` (cross-entropy of the positive among the candidates, temperature ``t``). Both
take ``positive_weight``, a term ``w * (1 - S+)`` that pushes the positive's own similarity up,
which a gap-only loss leaves free to fall where the negatives are hard (near depth jumps)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from training.mining import Samples


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    n = mask.sum()
    return (x * mask).sum() / n.clamp(min=1)


def triplet(s: Samples, margin: float = 0.3, occlusion: bool = False) -> torch.Tensor:
    """mean over non-occluded pixels of max(S- - S+ + m, 0), plus (occlusion stage) the mean over
    occluded pixels of max(S1- + S2-, 0)."""
    mask = s.nocc if s.weight is None else s.weight * s.nocc  # weighted mean with boundary weights
    loss = _masked_mean(F.relu(s.neg - s.pos + margin), mask)
    if occlusion:
        loss = loss + _occlusion_term(s)
    return loss


def _occlusion_term(s: Samples) -> torch.Tensor:
    return _masked_mean(F.relu(s.occ_a + s.occ_b), s.occ)


def _candidates(s: Samples) -> tuple[torch.Tensor, torch.Tensor]:
    if s.cands is None or s.cand_ok is None:
        raise ValueError("this loss needs every candidate's similarity: mine(..., all_candidates=True)")
    return s.cands, s.cand_ok & s.nocc.unsqueeze(1)


def _pixel_mask(s: Samples) -> torch.Tensor:
    return s.nocc if s.weight is None else s.weight * s.nocc


def multi_triplet(
    s: Samples, margin: float = 0.3, occlusion: bool = False, positive_weight: float = 0.0
) -> torch.Tensor:
    """Per pixel, the mean of max(S-_k - S+ + m, 0) over its usable candidates k; weighted mean
    over non-occluded pixels, plus ``positive_weight`` * mean(1 - S+) and the occlusion term."""
    cands, ok = _candidates(s)
    hinge = F.relu(cands - s.pos.unsqueeze(1) + margin) * ok
    per_pixel = hinge.sum(1) / ok.sum(1).clamp(min=1)
    mask = _pixel_mask(s)
    loss = _masked_mean(per_pixel, mask) + positive_weight * _masked_mean(1 - s.pos, mask)
    return loss + _occlusion_term(s) if occlusion else loss


def infonce(
    s: Samples, temperature: float = 0.1, occlusion: bool = False, positive_weight: float = 0.0
) -> torch.Tensor:
    """-log softmax of S+ / t among {S+} and the usable candidates S-_k / t, weighted mean over
    non-occluded pixels, plus ``positive_weight`` * mean(1 - S+) and the occlusion term."""
    if temperature <= 0:
        raise ValueError("the InfoNCE temperature must be positive")
    cands, ok = _candidates(s)
    logits = torch.cat([s.pos.unsqueeze(1), cands.masked_fill(~ok, -torch.inf)], 1) / temperature
    nll = -torch.log_softmax(logits, 1)[:, 0]
    mask = _pixel_mask(s)
    loss = _masked_mean(nll, mask)
    loss = loss + positive_weight * _masked_mean(1 - s.pos, mask)
    return loss + _occlusion_term(s) if occlusion else loss


LOSSES = ("triplet", "multi_triplet", "infonce")


def backbone_loss(config: dict, s: Samples, occlusion: bool) -> torch.Tensor:
    """The backbone loss a training config names (``loss``, default the paper's triplet)."""
    kind = config.get("loss", "triplet")
    margin = float(config.get("margin_triplet", 0.3))
    pw = float(config.get("positive_weight", 0.0))
    if kind == "triplet":
        if pw:
            raise ValueError("positive_weight needs loss multi_triplet or infonce")
        return triplet(s, margin, occlusion)
    if kind == "multi_triplet":
        return multi_triplet(s, margin, occlusion, pw)
    if kind == "infonce":
        return infonce(s, float(config.get("temperature", 0.1)), occlusion, pw)
    raise ValueError(f"loss must be one of {', '.join(LOSSES)}, not {kind!r}")


def pair_input(left: torch.Tensor, right: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(N, 2F) MLP inputs [left, right] of the masked pixels of (B, F, H, W) feature maps."""
    cat = torch.cat([left, right], dim=1).permute(0, 2, 3, 1)
    return cat[mask]


def bce(
    mlp: torch.nn.Module,
    s: Samples,
    occlusion: bool = False,
    max_pairs: int = 16384,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """BCE of the MLP on detached features: positives 1, negatives 0, occluded pairs 0."""
    fl = s.left_feat.detach()

    def pick(mask):
        idx = mask.flatten().nonzero().squeeze(1)
        if idx.numel() > max_pairs:
            idx = idx[torch.randperm(idx.numel(), generator=generator)[:max_pairs]]
        sel = torch.zeros_like(mask.flatten())
        sel[idx] = True
        return sel.view_as(mask)

    m = pick(s.nocc)
    zp = mlp(pair_input(fl, s.pos_feat.detach(), m))
    zn = mlp(pair_input(fl, s.neg_feat.detach(), m))
    loss = F.binary_cross_entropy_with_logits(zp, torch.ones_like(zp)) + F.binary_cross_entropy_with_logits(
        zn, torch.zeros_like(zn)
    )
    if occlusion and s.occ.any():
        mo = pick(s.occ)
        za = mlp(pair_input(fl, s.occ_feat_a.detach(), mo))
        zb = mlp(pair_input(fl, s.occ_feat_b.detach(), mo))
        loss = (
            loss
            + F.binary_cross_entropy_with_logits(za, torch.zeros_like(za))
            + F.binary_cross_entropy_with_logits(zb, torch.zeros_like(zb))
        )
    return loss
