"""Every refusal of a match request, in one table.

A request is refused before any compute, in four steps, each of which makes its own refusals
and no other: the request schema reads the fields (``schema``: ``service.core.request``), the
plan checks them against the models and the pyramid (``plan``: ``service.plan``), the image
headers are read (``headers``), and once the pixels are decoded the pair is checked (``data``,
like Pandora's ``check_dataset``). A refusal is raised as ``Refused(code, field, message)``: the
code is problem+json's slug, the table says which fields it may name and its HTTP status; the
command line exits 2 on every one. ``docs/service.md`` lists the table.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from service.core.request import FILE_FIELDS, FieldError, RequestError

Step = Literal["schema", "plan", "headers", "data"]


@dataclass(frozen=True)
class Refusal:
    #: the slug of its problem+json and the name tests and logs use
    code: str
    step: Step
    #: the request fields it may name (none: the request as a whole)
    fields: tuple[str, ...]
    #: its HTTP status
    status: int
    #: what it refuses, in a user's words
    what: str


_RANGE = ("disp_min", "disp_max")

REFUSALS: dict[str, Refusal] = {
    r.code: r
    for r in (
        Refusal("range-pair", "schema", _RANGE, 422, "one end of the disparity range given without the other"),
        Refusal("range-order", "schema", ("disp_min",), 422, "disp_min greater than disp_max"),
        Refusal("range-outside", "plan", _RANGE, 422, "a disparity as large as the image width, or larger"),
        Refusal("range-too-wide", "plan", ("disp_max",), 422, "a disparity range as wide as the image, or wider"),
        Refusal("unknown-model", "plan", ("model",), 422, "a model that no model card describes"),
        Refusal("similarity-not-shipped", "plan", ("similarity",), 422, "a similarity the model does not ship"),
        Refusal("precision-not-shipped", "plan", ("precision",), 422, "a precision the model does not ship"),
        Refusal(
            "precision-without-graph",
            "plan",
            ("precision",),
            422,
            "int8 for a model that runs no feature graph (ncc, fusion): it would change nothing",
        ),
        Refusal("image-too-small", "plan", ("left",), 422, "images under 8 px on a side"),
        Refusal("too-many-levels", "plan", ("levels",), 422, "more pyramid levels than the image is large enough for"),
        Refusal("learned-level-outside", "plan", ("learned_levels",), 422, "a learned level the pyramid does not have"),
        Refusal("too-much-memory", "plan", (), 413, "a match whose estimated peak memory is over a worker's memory"),
        Refusal("not-an-image", "headers", FILE_FIELDS, 422, "a file whose header is not an image's"),
        Refusal("image-too-large", "headers", ("left", "right"), 413, "an image over the pixel limit"),
        Refusal("size-mismatch", "headers", ("right",), 422, "left and right images of different sizes"),
        Refusal("mask-size", "headers", ("left_mask", "right_mask"), 422, "a mask of another size than the images"),
        Refusal("sample-type-mismatch", "data", ("right",), 422, "left and right images of different sample types"),
        Refusal("no-valid-pixel", "data", ("left", "right"), 422, "an image (with its mask) with no valid pixel"),
    )
}


class Refused(RequestError):
    """A request refused by one entry of ``REFUSALS``; ``code``, ``field``, ``status`` and
    ``extra`` (more members for its problem+json: the estimate of a match that cannot fit)."""

    def __init__(self, code: str, field: str | None, message: str, **extra: Any):
        refusal = REFUSALS[code]
        if field not in refusal.fields and not (field is None and not refusal.fields):
            raise ValueError(f"refusal {code} names {field!r}, not one of its fields {refusal.fields}")
        super().__init__([FieldError(field, message, code)])
        self.code: str = code
        self.status, self.extra = refusal.status, extra
