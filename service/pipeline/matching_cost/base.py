"""The interface every matching cost implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np

from service.pipeline.volume import BandedVolume, RowBlock, to_blocks


class MatchingCost(ABC):
    """A cost for matching left (x, y) with right (x - d, y), in [0, 1] (0 = identical).

    ``prepare`` sees whole images of one pyramid level once; ``volume`` then fills a banded
    volume for a band of rows, only inside each pixel's interval [lo, hi].
    """

    name: str = "abstract"
    #: memory the cost holds per image row and column while a strip is matched (bytes)
    bytes_per_pixel: int = 0
    #: memory the cost holds per candidate cell of a strip, besides the volume it returns (bytes)
    bytes_per_cell: int = 0
    #: the kernels of any SGM the cost runs itself (``service.pipeline.kernels``; None: the
    #: default there); the matcher sets the run's
    kernels: str | None = None
    #: told (fraction 0..1 of the rows asked for, step name) as a long ``volume`` goes, so that
    #: progress moves inside it; the matcher sets it for one view while a strip runs
    on_step: Callable[[float, str], None] | None = None

    def step(self, fraction: float, name: str) -> None:
        """Report a step of the current ``volume`` to ``on_step``, when set."""
        if self.on_step is not None:
            self.on_step(min(1.0, max(0.0, fraction)), name)

    @property
    def feature_seconds(self) -> float:
        """Seconds spent so far in network inference (learned costs; the "features" stage)."""
        return 0.0

    @abstractmethod
    def prepare(self, left: np.ndarray, right: np.ndarray, left_valid: np.ndarray, right_valid: np.ndarray) -> None:
        """Per-level set-up on float32 grey images (H, W) in about 0..1 and boolean masks."""

    @abstractmethod
    def volume(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> BandedVolume:
        """Costs for image rows ``rows``; ``lo``/``hi`` (n_rows, W) int32, inclusive."""

    def plan_rows(
        self,
        lo: np.ndarray,
        hi: np.ndarray,
        requests: list[slice],
        chunks: list[slice],
        budget_bytes: float,
        disk_bytes: float = 0.0,
    ) -> None:
        """Told before a level cut into row strips: its intervals ``lo``/``hi`` (H, W), the row
        ranges ``volume`` will be asked for and ``chunks``, consecutive row ranges covering the
        level, each within the strip budget. A cost whose value at a row reads other rows (the
        fused cost's aggregated inputs) prepares here, so that each request gives the costs one
        request of the whole level would; the others need nothing. ``disk_bytes``: what it may
        keep in the temporary folder while it prepares."""
        return None

    def end_rows(self) -> None:
        """Release what ``plan_rows`` kept."""
        return None

    def blocks(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> list[RowBlock]:
        """The costs of ``volume`` as row blocks, each on one band (what SGM works on); costs
        that can fill blocks directly override this."""
        return to_blocks(self.volume(rows, lo, hi), kernels=self.kernels)

    @abstractmethod
    def mirror(self) -> MatchingCost:
        """An unprepared cost for the right view, which the matcher prepares with the mirrored
        pair (mirrored right as left, mirrored left as right)."""

    def similarity(self, cost: np.ndarray) -> np.ndarray:
        """Similarity in [0, 1] for a cost of this matcher (default 1 - cost)."""
        return 1.0 - cost
