"""What ``python -m training fuse`` does, as one validated recipe: checked before any work, and
written to the card as it is (``fusion.recipe``), with the command line that gives it
(``fusion.command``, made from the recipe rather than written out by hand)."""

from __future__ import annotations

import argparse
import shlex
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from service.pipeline.matching_cost.fusion.inputs import RANGE_WINDOW
from service.pipeline.matching_cost.fusion.spec import FUSION_WINDOWS
from service.pipeline.noise import ramp
from training.fusion.scenes import MIDDLEBURY_TRAINING, check_middlebury_scenes

#: options of ``fuse`` that are not recipe fields, or are spelt otherwise on the command line
_FLAG = {"cosine": "--without-cosine"}
#: fields recorded in the card but not in the command (machine paths)
_NOT_IN_COMMAND = ("middlebury",)


class FuseRecipe(BaseModel):
    """A fusion classifier's training: its model, inputs (``FusionSpec``'s fields), scenes and
    samples, and the classifier's budget; every field as ``python -m training fuse`` takes it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: str = "msaff"
    #: Middlebury root (None: no Middlebury scenes)
    middlebury: str | None = None
    middlebury_scenes: tuple[str, ...] = MIDDLEBURY_TRAINING
    scenes: int = Field(24, ge=0)
    saturated: int = Field(0, ge=0)
    steep: int = Field(0, ge=0)
    noisy: int = Field(0, ge=0)
    pseudo: tuple[str, ...] = ()
    pseudo_pixels: int | None = Field(None, ge=0)
    weak_features: tuple[str, ...] = ()
    pixels: int = Field(20000, ge=1)
    middlebury_pixels: int | None = Field(None, ge=0)
    check_scenes: int = Field(4, ge=0)
    seed: int = 0
    # the inputs
    windows: tuple[int, ...] = FUSION_WINDOWS
    census: tuple[int, ...] = ()
    bt: bool = False
    aggregated: tuple[int, ...] = (0,)
    directions: Literal[4, 8] = 8
    aggregate_cosine: bool = False
    cross_check: bool = False
    noise_input: bool = False
    aggregation_scale: float = Field(1.0, gt=0)
    noise_adaptive: tuple[float, float, float] | None = None
    range_window: int = RANGE_WINDOW
    cosine: bool = True
    prune: float = 0.2
    sgm_directions: Literal[4, 8] = 4
    # the classifier
    hidden: int = Field(16, ge=1)
    members: int = Field(1, ge=1)
    minutes: float = Field(3.0, ge=0)
    steps: int | None = Field(None, ge=1)
    schedule: Literal["step", "cosine"] = "step"
    #: the fusion model written (with ``cosine`` False; default ``fusion``)
    name: str | None = None

    @field_validator("middlebury_scenes")
    @classmethod
    def _held_out(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        return check_middlebury_scenes(v)

    @field_validator("noise_adaptive")
    @classmethod
    def _ramp(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is not None:
            ramp(*v)
        return v

    @model_validator(mode="after")
    def _name_needs_no_cosine(self) -> FuseRecipe:
        if self.name is not None and self.cosine:
            raise ValueError("name names a fusion model of its own, which only a classifier without the cosine is")
        return self

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> FuseRecipe:
        """The recipe of parsed ``python -m training fuse`` options."""
        given: dict[str, Any] = {}
        for name in cls.model_fields:
            if name == "cosine":
                given["cosine"] = not args.without_cosine
            elif getattr(args, name, None) is not None:
                value = getattr(args, name)
                given[name] = tuple(value) if isinstance(value, list) else value
        given["middlebury"] = args.middlebury or None
        return cls.model_validate(given)

    def recorded(self) -> dict[str, Any]:
        """The fields that differ from the defaults, as the card records them (no machine path)."""
        return self.model_dump(mode="json", exclude_defaults=True, exclude=set(_NOT_IN_COMMAND))

    def command(self) -> str:
        """The ``python -m training fuse`` command line that gives this recipe."""
        words = ["python", "-m", "training", "fuse"]
        for name, value in self.model_dump(exclude_defaults=True, exclude=set(_NOT_IN_COMMAND)).items():
            flag = _FLAG.get(name, "--" + name.replace("_", "-"))
            if isinstance(value, bool):
                words += [flag] if value != (name == "cosine") else []
            elif isinstance(value, tuple | list):
                words += [flag, *map(str, value)]
            else:
                words += [flag, str(value)]
        if self.middlebury is None:
            words += ["--middlebury", ""]
        return shlex.join(words)
