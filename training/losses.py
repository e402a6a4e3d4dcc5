"""Losses of DeepSim-Nets: triplet margin on cosine similarities for the backbone, BCE for the
MLP, and their occlusion-aware forms (paper eq. 6 and 7)."""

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
        loss = loss + _masked_mean(F.relu(s.occ_a + s.occ_b), s.occ)
    return loss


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
