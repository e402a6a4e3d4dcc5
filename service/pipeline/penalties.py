"""The SGM penalties and the occlusion threshold of a level: the configured ones, those tuned for
a learned model (its card) or the untuned defaults, then the request's overrides."""

from __future__ import annotations

from dataclasses import replace

from service.pipeline import matching_cost
from service.pipeline.config import UNCALIBRATED_OCCLUSION_SIMILARITY, UNTUNED_LEARNED_PENALTIES, MatchConfig
from service.pipeline.sgm import Penalties


def level_penalties(
    config: MatchConfig, matcher: str, cost: matching_cost.MatchingCost, noise_factor: float = 1.0
) -> Penalties:
    """The SGM penalties of a level: the configured NCC ones (times ``noise_factor``), or for a
    learned cost the configured ones, else those tuned for the model (its card), else the untuned
    default; then the config's P1, P2 and P2-mode overrides."""
    if matcher == "ncc":
        pen = config.penalties
        if noise_factor != 1.0:
            pen = pen.scaled(noise_factor)
    elif config.learned_penalties is not None:
        pen = config.learned_penalties
    else:
        pen = cardlevel_penalties(getattr(cost, "tuned_penalties", None))
    if config.p1 is not None:
        pen = replace(pen, p1=config.p1)
    if config.p2 is not None:
        pen = pen.with_p2(config.p2)
    if config.p2_mode is not None:
        pen = replace(pen, adaptive=config.p2_mode == "adaptive")
    return pen


def occlusion_similarity(config: MatchConfig, cost: matching_cost.MatchingCost) -> float:
    """The learned levels' occlusion threshold: the configured one, else the card's, else the
    uncalibrated default."""
    if config.learned_occlusion_similarity is not None:
        return config.learned_occlusion_similarity
    tau = getattr(cost, "occlusion_similarity", None)
    return UNCALIBRATED_OCCLUSION_SIMILARITY if tau is None else float(tau)


def cardlevel_penalties(tuned: dict | None) -> Penalties:
    """Learned levels' penalties from a card's tuned entry (``ModelCard.sgm_penalties``), or the
    untuned default when it has none."""
    return Penalties(**tuned) if tuned else UNTUNED_LEARNED_PENALTIES
