"""The match request, defined once: fields, defaults, ranges and error messages.

The command line, the HTTP form (``POST /v1/match``, ``POST /v1/jobs``), the batch manifest, the
job store and ``service.run.run_match`` all use these models; a bad value is reported with the
name of its field in the caller's spelling (``--disp-min`` on the command line, ``disp_min``
in problem+json and in manifest lines).

Disparities are in pixels of the full-resolution images: left (x, y) matches right (x - d, y).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator
from pydantic_core import PydanticCustomError, PydanticUndefined

from service.core.choices import P2_MODES, PRECISIONS, SIMILARITIES, P2Mode, Precision, Similarity
from service.errors import InputError

#: how a caller spells a field: ``str`` (HTTP, manifest) or ``cli_flag``
Label = Callable[[str], str]


def cli_flag(field: str) -> str:
    """A field as the command line spells it: ``disp_min`` -> ``--disp-min``."""
    return "--" + field.replace("_", "-")


@dataclass(frozen=True)
class FieldError:
    field: str | None
    message: str
    #: the refusal's code where one entry of ``service.core.refusals.REFUSALS`` made it
    code: str | None = None


class RequestError(InputError):
    """Bad request fields; ``errors`` names each faulty field, ``field`` the first."""

    def __init__(self, errors: list[FieldError]):
        super().__init__("; ".join(e.message for e in errors))
        self.errors = errors
        self.field = errors[0].field if errors else None
        self.code = errors[0].code if errors else None

    @classmethod
    def one(cls, field: str | None, message: str) -> RequestError:
        return cls([FieldError(field, message)])


class MatchParams(BaseModel):
    """How to match a pair; every field is optional. Blank strings count as not given."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    disp_min: int | None = Field(
        None,
        description="smallest disparity, pixels (left x matches right x - d); "
        "give both or neither (default: -width/8 .. width/8)",
    )
    disp_max: int | None = Field(None, description="largest disparity, pixels")
    model: str | None = Field(
        None,
        max_length=128,
        description="ncc, fusion (hand-crafted costs fused by a classifier) or another shipped model "
        "(GET /v1/models, deepsim models); default: the model whose card says default, else ncc",
    )
    similarity: Similarity | None = Field(
        None,
        description="learned similarity: cosine or mlp (a feature network's), or fused (a fusion "
        "model's classifier over hand-crafted costs); default: the one the model's card names",
    )
    precision: Precision = Field(
        "fp32",
        description="learned feature graph: fp32, or int8 (statically quantised; faster); refused "
        "for a model that runs no feature graph (fusion)",
    )
    levels: int | None = Field(None, ge=1, le=16, description="pyramid levels (default: from the range and size)")
    learned_levels: tuple[int, ...] | None = Field(
        None,
        description="levels that use the learned model, e.g. 0,1,2 (0 = full resolution, k = 1/2^k); "
        "default: the model card's, else 1/4 to full resolution (the paper's split)",
    )
    p1: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="SGM penalty P1 (cost units) at every level; default: the "
        "NCC values, and at learned levels those tuned in the card",
    )
    p2: float | None = Field(
        None,
        gt=0,
        allow_inf_nan=False,
        description="SGM penalty P2 (cost units) at every level; adaptive: its "
        "alpha and gamma scale with it (the edge shape is kept)",
    )
    p2_mode: P2Mode | None = Field(
        None,
        description="adaptive (default): P2 from the image gradient, Pandora's "
        "inverseGradient; constant: P2 everywhere",
    )

    @field_validator("*", mode="before")
    @classmethod
    def _blank_is_unset(cls, v: Any, info: ValidationInfo) -> Any:
        """None or a blank string: the field's default."""
        if v is None or (isinstance(v, str) and not v.strip()):
            default = cls.model_fields[info.field_name or ""].default
            return v if default is PydanticUndefined else default
        return v

    @field_validator("learned_levels", mode="before")
    @classmethod
    def _level_list(cls, v: Any) -> Any:
        """``"0,1,2"``, ``["0,1", "2"]`` (repeated form fields) or ``[0, 1, 2]``: sorted, unique;
        blank: not given."""
        if v is None or (isinstance(v, str) and not v.strip()):
            return None
        items = v.split(",") if isinstance(v, str) else list(v) if isinstance(v, Iterable) else [v]
        flat = [p for item in items for p in (item.split(",") if isinstance(item, str) else [item])]
        flat = [p.strip() if isinstance(p, str) else p for p in flat if not (isinstance(p, str) and not p.strip())]
        if not flat:
            return None
        try:
            levels = sorted({int(p) for p in flat})
        except (TypeError, ValueError):
            raise PydanticCustomError("level_list", "give level numbers like 0,1,2") from None
        if any(k < 0 for k in levels):
            raise PydanticCustomError("level_list", "levels are 0 (full resolution) or more")
        return tuple(levels)

    @model_validator(mode="after")
    def _range(self) -> MatchParams:
        if (self.disp_min is None) != (self.disp_max is None):
            missing = "disp_min" if self.disp_min is None else "disp_max"
            raise PydanticCustomError(
                "range_pair", "give both disp_min and disp_max, or neither for the default range", {"field": missing}
            )
        if self.disp_min is not None and self.disp_max is not None and self.disp_min > self.disp_max:
            raise PydanticCustomError(
                "range_order",
                "inverted disparity range: disp_min {disp_min} is greater than disp_max {disp_max}",
                {"field": "disp_min", "disp_min": self.disp_min, "disp_max": self.disp_max},
            )
        return self

    @classmethod
    def parse(cls, data: Mapping[str, Any], label: Label = str):
        """Validate ``data``; raises RequestError with every faulty field spelt by ``label``."""
        try:
            return cls.model_validate(dict(data))
        except ValidationError as exc:
            raise RequestError([field_error(e, label) for e in exc.errors()]) from None

    def penalty_overrides(self) -> dict[str, Any]:
        """The SGM penalty fields given (p1, p2, p2_mode)."""
        return {k: v for k, v in (("p1", self.p1), ("p2", self.p2), ("p2_mode", self.p2_mode)) if v is not None}

    def wire(self) -> dict[str, str]:
        """The fields given, as strings for an HTTP form (learned levels as ``0,1,2``)."""
        out = {}
        for name, v in self.model_dump(exclude_defaults=True).items():
            if v is not None:
                out[name] = ",".join(map(str, v)) if isinstance(v, tuple | list) else str(v)
        return out


#: a request's image files: the pair and its optional masks (form fields, manifest columns)
FILE_FIELDS = ("left", "right", "left_mask", "right_mask")


class MatchRequest(MatchParams):
    """A pair of image files, its optional validity masks (non-zero = valid), the output folder
    and the match parameters."""

    left: str
    right: str
    out_dir: str
    left_mask: str | None = None
    right_mask: str | None = None
    #: also draw preview.png (left image, disparity, similarity, occlusion) beside the rasters
    preview: bool = True
    #: the inputs as the client named them (``upload:<file name>``, or a path as given), set by
    #: the service: the metadata shows these instead of the server's own paths, and no host name
    shown: dict[str, str] | None = None

    @classmethod
    def of(cls, params: MatchParams, shown: dict[str, str] | None = None, **files: str | None) -> MatchRequest:
        return cls.model_validate({**params.model_dump(), **files, "shown": shown})

    @property
    def params(self) -> MatchParams:
        return MatchParams.model_validate(self.model_dump(include=set(MatchParams.model_fields)))


#: the request fields that are parameters (not files): the HTTP form, manifest columns, CLI options
PARAM_FIELDS = tuple(MatchParams.model_fields)

_PHRASES = {
    "int_parsing": "is not an integer",
    "int_from_float": "is not an integer",
    "int_type": "is not an integer",
    "float_parsing": "is not a number",
    "float_type": "is not a number",
    "finite_number": "is not a finite number",
    "string_too_long": "is too long",
    "extra_forbidden": "is not a known field",
}


def field_error(err: Mapping[str, Any], label: Label = str) -> FieldError:
    """One pydantic (or FastAPI) error as our message: ``label(field) value phrase``."""
    loc = [p for p in err.get("loc", ()) if p not in ("body", "query", "form")]
    ctx = err.get("ctx") or {}
    field = str(loc[0]) if loc and isinstance(loc[0], str) else ctx.get("field")
    kind, value = err.get("type", ""), err.get("input")
    name = label(field) if field else "request"
    if kind in ("range_pair", "range_order"):  # refusals range-pair and range-order
        text = err.get("msg", "")
        for f in ("disp_min", "disp_max"):
            text = text.replace(f, label(f))
        return FieldError(field, text, kind.replace("_", "-"))
    if kind == "level_list":
        return FieldError(field, f"{name} {value!r}: {err.get('msg')}")
    if kind == "literal_error":
        return FieldError(field, f"unknown {field} {value!r}; choose one of {_choices(field, ctx)}")
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        bound = next(iter(ctx.values()), "?")
        word = {
            "greater_than": "greater than",
            "greater_than_equal": "at least",
            "less_than": "under",
            "less_than_equal": "at most",
        }[kind]
        return FieldError(field, f"{name} {value!r} must be {word} {bound}")
    if kind == "missing":
        return FieldError(field, f"{name} is required")
    phrase = _PHRASES.get(kind, err.get("msg", "is not valid").lower())
    return FieldError(field, f"{name} {value!r} {phrase}")


def _choices(field: str | None, ctx: Mapping[str, Any]) -> str:
    options = {"similarity": SIMILARITIES, "precision": PRECISIONS, "p2_mode": P2_MODES}
    if field in options:
        return ", ".join(options[field])
    return str(ctx.get("expected", "?")).replace("'", "")


def default_range(width: int) -> tuple[int, int]:
    """The range used when none is given: [-width/8, width/8] rounded, at least [-1, 1]."""
    r = max(1, width // 8)
    return -r, r
