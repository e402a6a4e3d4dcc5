"""What a fusion classifier reads (``FusionSpec``), as its model card records it."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from service.inference.registry import ModelCard
from service.pipeline.config import NCC_PENALTIES
from service.pipeline.matching_cost.census import check_window
from service.pipeline.matching_cost.fusion.inputs import RANGE_WINDOW, input_count
from service.pipeline.noise import check_ramp

#: the fields of an adaptive penalty (``sgm.Penalties``) a card records
ADAPTIVE_FIELDS = ("p1", "p2", "adaptive", "alpha", "beta", "gamma")
#: NCC windows fused with the learned cosine (odd, pixels)
FUSION_WINDOWS = (3,)
#: SGM penalties of the aggregated NCC inputs: the NCC levels' (``config.NCC_PENALTIES``)
AGGREGATION_PENALTIES: dict = {k: v for k, v in asdict(NCC_PENALTIES).items() if k in ADAPTIVE_FIELDS}
#: SGM penalties of the aggregated cosine input (those tuned for the shipped msaff cosine:
#: Penalties.edge_adaptive(0.4, 2.0, 0.02, 0.1))
COSINE_AGGREGATION_PENALTIES = {"p1": 0.4, "p2": 2.0, "adaptive": True, "alpha": 0.04, "beta": 0.02, "gamma": 0.2}


@dataclass(frozen=True)
class FusionSpec:
    """What a fusion classifier reads (recorded in the card's ``fusion`` entry): NCC at
    ``windows``, census at ``census`` windows, then for each of ``aggregated`` (an index into
    those raw costs, NCC windows first) that volume aggregated by SGM with ``penalties`` and
    divided by the number of paths, then the cosine."""

    windows: tuple[int, ...] = FUSION_WINDOWS
    #: census windows (odd, 3 to 7 px), after the NCC windows among the raw costs
    census: tuple[int, ...] = ()
    #: Birchfield and Tomasi's one-pixel dissimilarity (``pixelwise``), after the census among
    #: the raw costs: the one expert no window carries across a depth jump
    bt: bool = False
    aggregated: tuple[int, ...] = ()
    penalties: dict = field(default_factory=lambda: dict(AGGREGATION_PENALTIES))
    #: SGM paths of the aggregated inputs (8 or 4)
    directions: int = 8
    #: also the cosine volume aggregated by SGM (with ``cosine_penalties``), before the cosine
    aggregate_cosine: bool = False
    cosine_penalties: dict = field(default_factory=lambda: dict(COSINE_AGGREGATION_PENALTIES))
    #: cells whose aggregated and cosine costs both exceed their pixel's best by more than this
    #: skip the classifier (``fusion_inputs``); inf keeps every cell
    prune: float = np.inf
    #: SGM paths of the matcher over the fused cost (None: the matcher's own): the aggregated
    #: inputs already carry 8 paths of smoothing
    sgm_directions: int | None = None
    #: one more input per cell: its left-right cross-check against the right view's cosine
    #: winners (``fusion_inputs``)
    cross_check: bool = False
    #: window (px, odd) of the winner-range inputs: how far from a depth jump a cell still sees
    #: both surfaces' cosine winners
    range_window: int = RANGE_WINDOW
    #: the model's cosine among the costs; without it the classifier fuses NCC alone (its winner
    #: ranges from the last aggregated NCC) and the feature network never runs
    cosine: bool = True
    #: one more context input per pixel: the share of its 5 x 5 grey deviation the pair's noise
    #: explains (``context_features``)
    noise_input: bool = False
    #: the aggregated inputs' penalties follow the pair's ``noise_ratio`` (``noise_scale``:
    #: ``{"from": r0, "to": r1, "max": s}``); None: as given whatever the pair
    noise_adaptive: dict | None = None

    def __post_init__(self) -> None:
        for w in self.census:
            check_window(w)
        if any(not 0 <= i < self.raw for i in self.aggregated):
            raise ValueError(
                f"aggregated {self.aggregated} must index the {self.raw} raw costs (NCC windows, then census)"
            )
        if self.range_window < 1 or self.range_window % 2 == 0:
            raise ValueError(f"range_window must be odd and positive, not {self.range_window}")
        if not self.cosine and (self.aggregate_cosine or self.cross_check):
            raise ValueError("aggregate_cosine and cross_check read the cosine, which this spec leaves out")
        if not self.cosine and not self.aggregated:
            raise ValueError("a spec without the cosine needs an aggregated NCC (its winner ranges and pruning)")
        if self.noise_adaptive is not None:
            try:
                check_ramp(self.noise_adaptive)
            except ValueError as e:
                raise ValueError(f"noise_adaptive: {e}") from None

    @classmethod
    def from_card(cls, card: ModelCard) -> FusionSpec:
        entry = card.card.get("fusion") or {}
        prune = entry.get("prune")
        return cls(
            windows=tuple(entry.get("windows", FUSION_WINDOWS)),
            census=tuple(entry.get("census", ())),
            bt=bool(entry.get("bt", False)),
            aggregated=tuple(entry.get("aggregated", ())),
            penalties=dict(entry.get("aggregation_penalties", AGGREGATION_PENALTIES)),
            directions=int(entry.get("aggregation_directions", 8)),
            prune=float(prune) if prune is not None else np.inf,
            aggregate_cosine=bool(entry.get("aggregate_cosine", False)),
            cosine_penalties=dict(entry.get("cosine_aggregation_penalties", COSINE_AGGREGATION_PENALTIES)),
            sgm_directions=entry.get("sgm_directions"),
            cross_check=bool(entry.get("cross_check", False)),
            range_window=int(entry.get("range_window", RANGE_WINDOW)),
            cosine=card.fusion_reads_features,
            noise_input=bool(entry.get("noise_input", False)),
            noise_adaptive=dict(entry["noise_adaptive"]) if entry.get("noise_adaptive") else None,
        )

    @property
    def raw(self) -> int:
        """The raw costs: NCC windows, then census windows, then BT."""
        return len(self.windows) + len(self.census) + int(self.bt)

    @property
    def costs(self) -> int:
        return self.raw + len(self.aggregated) + int(self.aggregate_cosine) + int(self.cosine)

    @property
    def inputs(self) -> int:
        """Classifier inputs per cell."""
        return input_count(self.costs, self.cross_check, self.noise_input)

    @property
    def prune_costs(self) -> tuple[int, ...]:
        """The costs a pruned cell must be hopeless in: the aggregated ones and the cosine (when
        the spec has it)."""
        return tuple(range(self.raw, self.costs)) if np.isfinite(self.prune) else ()

    def as_card(self) -> dict:
        return {
            "windows": list(self.windows),
            "census": list(self.census),
            # only when set, so that the cards and sample caches written before it still match
            **({"bt": True} if self.bt else {}),
            "aggregated": list(self.aggregated),
            "aggregation_penalties": dict(self.penalties),
            "aggregation_directions": self.directions,
            "aggregate_cosine": self.aggregate_cosine,
            "cosine_aggregation_penalties": dict(self.cosine_penalties),
            "prune": self.prune if np.isfinite(self.prune) else None,
            "cross_check": self.cross_check,
            "range_window": self.range_window,
            "cosine": self.cosine,
            # only when set, so that the cards and sample caches written before it still match
            **({"noise_input": True} if self.noise_input else {}),
            **({"noise_adaptive": dict(self.noise_adaptive)} if self.noise_adaptive else {}),
            "inputs": self.inputs,
        }
