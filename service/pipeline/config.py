"""The matcher's configuration (``MatchConfig``) and its defaults: every field checked when built,
the fields a request may set by the request schema itself (``service.core.request``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from service.core.request import FieldError, MatchParams, RequestError
from service.pipeline.kernels import KERNELS
from service.pipeline.noise import check_ramp
from service.pipeline.sgm import Penalties

#: NCC levels' penalties, tuned on the four Middlebury pairs for the NCC cost
NCC_PENALTIES = Penalties.edge_adaptive(p1=0.4, p2=1.0, beta=0.1, floor=0.3)
#: an NCC full-resolution level's penalty factor against its pair's ``noise.noise_ratio``
#: (``noise.noise_scale``): 1 on every clean pair at hand, up to ``max`` where noise drowns the
#: texture (docs/history/status.md, "Noise-adaptive aggregation")
NCC_NOISE_ADAPTIVE = {"from": 0.55, "to": 0.75, "max": 4.0}
#: learned levels' penalties for a model whose card records none (the NCC values)
UNTUNED_LEARNED_PENALTIES = NCC_PENALTIES
#: occlusion threshold of a learned similarity whose card records none
UNCALIBRATED_OCCLUSION_SIMILARITY = 0.65


class ConfigError(RequestError):
    """A MatchConfig field out of its range; ``field`` names it."""


#: the fields a request sets (``MatchParams``), checked by its schema
REQUEST_FIELDS = ("similarity", "precision", "levels", "learned_levels", "p1", "p2", "p2_mode")


@dataclass(frozen=True)
class MatchConfig:
    """Parameters of the matcher (disparities in pixels of the level they apply to); checked
    when built (``ConfigError``). Derive variants with ``dataclasses.replace``."""

    model: str = "ncc"
    #: learned similarity: cosine, mlp, or fused (see ``service.core.choices``)
    similarity: str = "cosine"
    #: learned feature graph: fp32 (default) or int8 (static QDQ quantisation)
    precision: str = "fp32"
    #: MLP similarity through its split graphs (first layer once per pixel); no faster
    #: (``python -m benchmarks.learned_speed --methods msaff/mlp msaff/mlp+split``)
    mlp_split: bool = False
    #: pyramid levels (0 = full resolution, k = 1/2^k) that use the learned model; None: the
    #: paper's split, 0 .. fine_from (1/4 to full resolution), NCC above
    learned_levels: tuple[int, ...] | None = None
    #: onnxruntime threads (None: DEEPSIM_THREADS or the CPUs this process may use)
    threads: int | None = None
    #: match a level's two views in two threads (True) or one after the other (False); None:
    #: threads where they pay, on levels whose cost runs a network or at least
    #: ``level.THREADED_VIEWS_MIN_WIDTH`` wide (``python -m benchmarks.view_threads``)
    view_threads: bool | None = None
    #: NCC window at the coarse levels (index > ``fine_from``: 1/8 and coarser, the paper's NCC
    #: levels) and at the fine ones (where the learned cost goes; with SGM on top a 3 x 3 NCC
    #: measured best there: ``make eval``)
    window: int = 7
    fine_window: int = 3
    fine_from: int = 2
    penalties: Penalties = field(default_factory=lambda: NCC_PENALTIES)
    #: an NCC full-resolution level's penalties times ``noise.noise_scale`` of its pair's
    #: ``noise.noise_ratio`` under this ramp ({"from", "to", "max"}; None: as given whatever the
    #: pair); coarser levels, where downsampling averages the noise, keep theirs
    ncc_noise_adaptive: dict | None = field(default_factory=lambda: dict(NCC_NOISE_ADAPTIVE))
    #: penalties at the levels that use a learned cost; None: those tuned for the model and its
    #: similarity, recorded in its card (``sgm``), else ``UNTUNED_LEARNED_PENALTIES``
    learned_penalties: Penalties | None = None
    #: overrides of P1, P2 (the adaptive form's edge shape kept) and the P2 mode (adaptive or
    #: constant) at every level, on top of ``penalties`` and the learned levels' penalties
    p1: float | None = None
    p2: float | None = None
    p2_mode: str | None = None
    #: SGM paths (8 or 4); a cost may ask for its own (``sgm_directions``: the fused cost's card)
    directions: int = 8
    levels: int | None = None
    max_coarse_range: int = 32
    min_coarse_size: int = 64
    dilate_disp: int = 7
    dilate_plane: int = 3
    #: the interval's upper (nearer) bound takes the coarse maximum over this radius instead
    #: (px at the finer level; None: ``dilate_plane``): at a depth jump the coarse level pulls
    #: a foreground's edge in, and the truth of its fine pixels lies above their interval
    dilate_plane_up: int | None = 6
    #: the upper bound also takes the coarse level's raw winners (before the left-right fill)
    #: at the pixels whose check failed: the fill gives an occluded pixel the background and a
    #: mismatched one a median, and a foreground edge it took would otherwise fall out of the
    #: finer intervals (``intervals.propagate``'s ``flagged_raw``)
    upper_from_raw: bool = True
    lr_threshold: float = 1.0
    #: at learned levels, a pixel that passes the left-right check but whose similarity at the
    #: chosen disparity is under this is marked occluded too (0 turns it off). None: the
    #: threshold calibrated for the model and similarity (the card's ``occlusion`` entry, chosen
    #: by the occlusion F1 on a generated validation set that neither training nor evaluation
    #: uses: ``python -m benchmarks.calibrate_occlusion``), else ``UNCALIBRATED_OCCLUSION_SIMILARITY``
    learned_occlusion_similarity: float | None = None
    median_size: int = 5
    #: each level's final filter: a joint weighted median guided by the grey image
    #: (``filters.weighted_median``: window radius px, grey scale in 0..1 units, distance scale
    #: px) instead of the plain ``median_size`` median. Chosen on tsukuba, venus, teddy and the
    #: generated validation set, never cones (``python -m benchmarks.eval_middlebury``)
    weighted_median: bool = True
    wm_radius: int = 3
    wm_sigma_grey: float = 0.03
    wm_sigma_px: float = 4.0
    fill_occlusions: bool = True
    fill_mismatches: bool = True
    memory_budget_mb: float = 2048.0
    #: disk (MiB, both views) the costs of a level cut into strips may take between its upward
    #: pass and its strips (none are held in memory); what does not fit is computed twice (0:
    #: all of them). Half the temporary folder's free space at most
    cost_cache_mb: float = 8192.0
    #: rows computed above and below each strip's own (its filter's window; SGM's paths cross
    #: strips exactly): at least the filter's radius
    strip_margin: int = 16
    #: the widest search interval of a pixel, candidates at its level: wider ones (isolated
    #: pixels beside a large depth jump) are narrowed around their middle, and each level's
    #: metadata counts them (``capped_pixels``)
    max_band: int = 256
    #: the hot loops' implementation: numpy (the reference) or numba (compiled, the same maps);
    #: None: ``DEEPSIM_KERNELS``, else numba where it runs (``service.pipeline.kernels``)
    kernels: str | None = None

    def __post_init__(self) -> None:
        problems = []
        if self.kernels is not None and self.kernels not in KERNELS:
            problems.append(("kernels", f"kernels must be one of {', '.join(KERNELS)}, not {self.kernels!r}"))
        if self.directions not in (4, 8):
            problems.append(("directions", f"SGM directions must be 4 or 8, not {self.directions}"))
        for name in ("window", "fine_window", "median_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1 or v % 2 == 0:
                problems.append((name, f"{name} must be an odd number of pixels (1, 3, 5, ...), not {v!r}"))
        if self.memory_budget_mb is not None and not self.memory_budget_mb > 0:
            problems.append(
                ("memory_budget_mb", f"memory_budget_mb must be greater than 0, not {self.memory_budget_mb}")
            )
        for pen_name in ("penalties", "learned_penalties"):
            pen = getattr(self, pen_name)
            if pen is not None and not (pen.p1 >= 0 and pen.p2 >= 0):
                problems.append((pen_name, f"{pen_name}: P1 and P2 must be 0 or more"))
        if self.view_threads not in (None, True, False):
            problems.append(("view_threads", f"view_threads must be true, false or unset, not {self.view_threads!r}"))
        if self.max_band < 1:
            problems.append(("max_band", f"max_band must be at least 1, not {self.max_band}"))
        for name in (
            "dilate_disp",
            "dilate_plane",
            "dilate_plane_up",
            "strip_margin",
            "max_coarse_range",
            "min_coarse_size",
            "cost_cache_mb",
        ):
            value = getattr(self, name)
            if value is not None and value < 0:
                problems.append((name, f"{name} must be 0 or more"))
        if self.lr_threshold < 0:
            problems.append(("lr_threshold", "lr_threshold must be 0 or more"))
        if not isinstance(self.wm_radius, int) or not 1 <= self.wm_radius <= 15:
            problems.append(("wm_radius", f"wm_radius must be 1 to 15 pixels, not {self.wm_radius!r}"))
        for name in ("wm_sigma_grey", "wm_sigma_px"):
            if not getattr(self, name) > 0:
                problems.append((name, f"{name} must be greater than 0, not {getattr(self, name)}"))
        if self.ncc_noise_adaptive is not None:
            try:
                check_ramp(self.ncc_noise_adaptive)
            except ValueError as e:
                problems.append(("ncc_noise_adaptive", f"ncc_noise_adaptive: {e}"))
        errors = [FieldError(f, m) for f, m in problems]
        try:  # the fields a request may set are checked by the request schema, its messages too
            MatchParams.parse({name: getattr(self, name) for name in REQUEST_FIELDS})
        except RequestError as exc:
            errors += exc.errors
        if errors:
            raise ConfigError(errors)

    def ncc_window(self, level: int) -> int:
        """The NCC window (px) at pyramid ``level``: ``window`` above ``fine_from``, else
        ``fine_window``."""
        return self.window if level > self.fine_from else self.fine_window

    def as_dict(self) -> dict:
        return asdict(self)
