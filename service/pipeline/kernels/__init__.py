"""Compiled kernels (numba) beside the NumPy reference, and the switch between them.

``DEEPSIM_KERNELS=numpy|numba`` (or ``MatchConfig.kernels``) chooses; the default is numba when
it imports and its threading layer starts, else NumPy. Both give the same maps: the kernels keep
the reference's order of float32 operations (``tests/pipeline/test_kernels.py`` compares them bit
for bit). numba's threads follow the one thread budget (``DEEPSIM_THREADS``, else the CPUs this
process may use); its compiled code is cached on disk in ``NUMBA_CACHE_DIR`` (``deepsim warmup``
fills it, the Dockerfile runs that at image build).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache

import numpy as np

KERNELS = ("numpy", "numba")
#: the cost of a cell that is no candidate, and the threshold at or above which a cost is none
#: (aggregation adds up to 8 INVALIDs): ``volume.INVALID`` and ``volume.INVALID_THRESHOLD`` are
#: these, defined here, below both the reference and the kernels that must agree on them
INVALID = np.float32(1e30)
INVALID_THRESHOLD = np.float32(1e29)


class KernelsError(ValueError):
    """A kernels name that is not known, or numba asked for where it cannot run."""


@lru_cache(maxsize=1)
def numba_status() -> str | None:
    """None when the numba kernels can run here, else why not (one line)."""
    from service.core.settings import get_settings
    from service.inference.sessions import cpu_budget

    cache = get_settings().kernel_cache_dir
    if cache is not None:
        os.environ.setdefault("NUMBA_CACHE_DIR", str(cache))
    # numba sizes its pool once, from the environment, when its threading layer starts
    os.environ.setdefault("NUMBA_NUM_THREADS", str(cpu_budget()))
    try:
        import numba
    except ImportError as e:  # pragma: no cover - numba is a dependency; kept for slim installs
        return f"numba does not import: {e}"
    # the views of a level run in two threads, each calling parallel kernels: only the
    # threadsafe layers (tbb, OpenMP) take concurrent launches
    numba.config.THREADING_LAYER = "threadsafe"  # type: ignore[attr-defined]
    try:
        from service.pipeline.kernels.sgm import probe

        probe(1000)
    except Exception as e:  # noqa: BLE001 - any failure to start the layer means "not here"
        return f"numba has no threadsafe threading layer (tbb or OpenMP): {e}"
    return None


def _chosen(name: str | None) -> str | None:
    """``name``, else ``DEEPSIM_KERNELS``, checked; None where neither chooses."""
    chosen = name or os.environ.get("DEEPSIM_KERNELS") or None
    if chosen is not None and chosen not in KERNELS:
        raise KernelsError(f"kernels must be one of {', '.join(KERNELS)}, not {chosen!r}")
    return chosen


def resolve(name: str | None = None) -> str:
    """The kernels to run: ``name``, else ``DEEPSIM_KERNELS``, else numba where it runs, else
    numpy. An explicit numba that cannot run raises ``KernelsError`` with the reason."""
    chosen = _chosen(name)
    if chosen is None:
        return "numba" if numba_status() is None else "numpy"
    if chosen == "numba" and (why := numba_status()) is not None:
        raise KernelsError(why)
    return chosen


def expected(name: str | None = None) -> str:
    """The kernels ``resolve`` would choose, without starting numba where nothing has yet: a
    process that only plans (the API's estimates) loads no numba; a numba that imports but
    cannot start its threads is found by the workers, which then run NumPy."""
    chosen = _chosen(name)
    if chosen is not None:
        return chosen
    if numba_status.cache_info().currsize:
        return resolve(None)
    import importlib.util

    return "numba" if importlib.util.find_spec("numba") is not None else "numpy"


@contextmanager
def thread_share(parts: int, name: str | None = None) -> Iterator[None]:
    """Within it, the parallel kernels this thread launches use 1/``parts`` of numba's pool (at
    least one thread): ``parts`` threads that launch kernels at once then share the budget
    instead of each taking all of it (numba's thread count is per launching thread). Does
    nothing where the kernels are NumPy (``name`` as ``resolve`` takes it)."""
    if not compiled(name):
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(max(1, numba.config.NUMBA_NUM_THREADS // max(1, parts)))  # type: ignore[attr-defined]
    try:
        yield
    finally:
        numba.set_num_threads(before)


def compiled(name: str | None) -> bool:
    """Whether the numba kernels run for ``name`` (``resolve``'s choice)."""
    return resolve(name) == "numba"


def warmup() -> dict[str, float]:
    """Compile (or load from the disk cache) every kernel for the argument types the pipeline
    passes, on a tiny volume: after it no match pays a compilation. Returns seconds per step;
    nothing where the kernels are NumPy (then numba is not even imported)."""
    import time

    if expected() == "numpy" or numba_status() is not None:
        return {}
    from service.pipeline.sgm import (
        DIRECTIONS_4,
        DIRECTIONS_8,
        Penalties,
        aggregate_banded,
        aggregate_blocks,
        vertical_states,
    )
    from service.pipeline.volume import BandedVolume, to_blocks

    rng = np.random.default_rng(0)
    cost = rng.random((20, 12, 3), dtype=np.float32)
    grey = rng.random((20, 12), dtype=np.float32)
    out: dict[str, float] = {}
    for name, pen in (
        ("constant", Penalties()),
        ("adaptive", Penalties.edge_adaptive(0.4, 1.0)),
        ("edges", Penalties.two_image_edges(1.0, 4.0)),
    ):
        t = time.perf_counter()
        for directions in (DIRECTIONS_8, DIRECTIONS_4):
            blocks = to_blocks(BandedVolume(cost, np.zeros((20, 12), np.int32)))
            kept: dict = {}
            aggregate_blocks(blocks, pen, grey, directions, grey, 0, None, {1: {3}, -1: {17}}, kept, "numba")
            aggregate_blocks(blocks, pen, grey, directions, grey, 0, {1: kept[(1, 3)]}, None, None, "numba")
            vertical_states(blocks, pen, grey, directions, grey, 0, -1, None, {5}, "numba")
            if not pen.edges:  # each pixel's interval (``kernels.banded``), fresh and entering
                vol = BandedVolume(cost, np.zeros((20, 12), np.int32))
                top = np.full((20, 12), 2)
                aggregate_banded(vol, top, pen, grey, directions, 0, None, 0.5, "numba")
                aggregate_banded(vol, top, pen, grey, directions, 0, {1: kept[(1, 3)]}, 0.5, "numba")
        out[name] = round(time.perf_counter() - t, 3)
    from service.pipeline.matching_cost.fusion.inputs import pixel_stats

    t = time.perf_counter()
    blocks = to_blocks(BandedVolume(cost, np.zeros((20, 12), np.int32)), kernels="numba")
    lo = np.zeros((20, 12), np.int32)
    vol = BandedVolume.from_blocks(blocks, lo, lo + 2, "numba")
    pixel_stats([vol.cost, vol.cost], vol.offset, 3, "numba")
    from service.pipeline.disparity import winner_take_all_blocks

    sums = aggregate_blocks(blocks, Penalties(), grey, DIRECTIONS_4, grey, 0, None, None, None, "numba")
    winner_take_all_blocks(sums, (20, 12), "numba")
    out["gathers"] = round(time.perf_counter() - t, 3)
    from service.pipeline.matching_cost.census import Census
    from service.pipeline.matching_cost.ncc import ZeroMeanNCC
    from service.pipeline.matching_cost.pixelwise import BirchfieldTomasi

    t = time.perf_counter()
    holes = np.ones((20, 12), bool)
    holes[3, 4] = False
    for window_cost in (Census(5), BirchfieldTomasi(), ZeroMeanNCC(3)):
        window_cost.kernels = "numba"
        # with nodata: census's valid-neighbour codes, NCC's masked windows; a mirrored view's
        # reversed images and masks
        for valid in (np.ones((20, 12), bool), holes):
            for img, ok in ((grey, valid), (grey[:, ::-1], valid[:, ::-1])):
                window_cost.prepare(img, img, ok, ok)
                window_cost.blocks(slice(0, 20), lo, lo + 2)
                window_cost.volume(slice(0, 20), lo, lo + 2)
    out["window costs"] = round(time.perf_counter() - t, 3)
    from service.pipeline.filters import weighted_median

    t = time.perf_counter()
    weighted_median(np.where(holes, grey, np.nan), grey, 2, 0.05, 3.0, kernels="numba")
    from service.pipeline.validation import fill_invalid, left_right_check

    disp = grey * 4
    occ, mism = left_right_check(disp, disp, 1.0, "numba")
    fill_invalid(disp, occ, mism, holes, "numba")
    out["filters"] = round(time.perf_counter() - t, 3)
    return out
