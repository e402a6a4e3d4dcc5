"""The request schema: one set of rules and messages for the CLI, the HTTP form and the manifest."""

import dataclasses

import pytest

from service.core.request import MatchParams, MatchRequest, RequestError, cli_flag, default_range
from service.pipeline.config import ConfigError, MatchConfig


def errors_of(data, label=str):
    with pytest.raises(RequestError) as info:
        MatchParams.parse(data, label)
    return info.value


def test_blank_and_missing_fields_take_the_defaults():
    p = MatchParams.parse({"disp_min": "", "model": "  ", "precision": "", "similarity": None, "learned_levels": ""})
    assert p == MatchParams()
    assert p.precision == "fp32" and p.model is None and p.disp_min is None


def test_strings_are_converted_as_the_cli_and_forms_send_them():
    p = MatchParams.parse({"disp_min": "-4", "disp_max": "12", "p1": "0.5", "learned_levels": "2, 0,0", "levels": "3"})
    assert (p.disp_min, p.disp_max, p.p1, p.learned_levels, p.levels) == (-4, 12, 0.5, (0, 2), 3)
    assert MatchParams.parse({"learned_levels": ["0,1", "3"]}).learned_levels == (0, 1, 3)  # repeated form fields


@pytest.mark.parametrize(
    "data, field, fragment",
    [
        ({"disp_min": 3}, "disp_max", "give both disp_min and disp_max"),
        ({"disp_max": 3}, "disp_min", "give both"),
        ({"disp_min": 5, "disp_max": -5}, "disp_min", "inverted disparity range: disp_min 5 is greater than"),
        ({"disp_min": "a", "disp_max": 3}, "disp_min", "disp_min 'a' is not an integer"),
        ({"disp_min": 1.5, "disp_max": 3}, "disp_min", "is not an integer"),
        ({"similarity": "sad"}, "similarity", "unknown similarity 'sad'; choose one of cosine, mlp, fused"),
        ({"precision": "fp16"}, "precision", "choose one of fp32, int8"),
        ({"p2_mode": "steep"}, "p2_mode", "choose one of adaptive, constant"),
        ({"p1": 0}, "p1", "p1 0 must be greater than 0"),
        ({"p1": "inf"}, "p1", "p1 'inf' is not a finite number"),
        ({"p2": "nan"}, "p2", "p2 'nan' is not a finite number"),
        ({"p2": float("inf")}, "p2", "is not a finite number"),
        ({"p2": "1e400"}, "p2", "is not a finite number"),
        ({"levels": 0}, "levels", "at least 1"),
        ({"learned_levels": "0,x"}, "learned_levels", "give level numbers like 0,1,2"),
        ({"learned_levels": "-1"}, "learned_levels", "0 (full resolution) or more"),
        ({"colour": "red"}, "colour", "is not a known field"),
    ],
)
def test_each_bad_field_is_named(data, field, fragment):
    err = errors_of(data)
    assert err.field == field, err.errors
    assert fragment in str(err), str(err)


def test_the_command_line_spells_fields_as_options():
    err = errors_of({"disp_min": 3}, cli_flag)
    assert "give both --disp-min and --disp-max" in str(err)
    err = errors_of({"disp_min": "x", "disp_max": 1}, cli_flag)
    assert str(err).startswith("--disp-min 'x'")


def test_every_fault_is_reported_at_once():
    err = errors_of({"similarity": "x", "precision": "y", "p1": -1})
    assert {e.field for e in err.errors} == {"similarity", "precision", "p1"}


def test_wire_round_trips_through_the_schema():
    p = MatchParams(disp_min=-3, disp_max=9, model="msaff", learned_levels=(0, 2), p2_mode="constant", p2=1.5)
    form = p.wire()
    assert form == {
        "disp_min": "-3",
        "disp_max": "9",
        "model": "msaff",
        "learned_levels": "0,2",
        "p2": "1.5",
        "p2_mode": "constant",
    }
    assert MatchParams.parse(form) == p


def test_request_carries_files_and_parameters():
    params = MatchParams(disp_min=-1, disp_max=1)
    req = MatchRequest.of(params, left="l.png", right="r.png", out_dir="o")
    assert req.params == params and req.left == "l.png" and req.left_mask is None
    assert MatchRequest.model_validate(req.model_dump(mode="json")) == req  # the job store's JSON
    with pytest.raises(RequestError) as info:
        MatchRequest.parse({"left": "l.png", "out_dir": "o"})
    assert info.value.field == "right" and "required" in str(info.value)


def test_the_default_range_is_an_eighth_of_the_width():
    assert default_range(100) == (-12, 12) and default_range(4) == (-1, 1)


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"directions": 6}, "directions"),
        ({"window": 4}, "window"),
        ({"fine_window": 0}, "fine_window"),
        ({"median_size": 2}, "median_size"),
        ({"levels": 0}, "levels"),
        ({"learned_levels": (0, -1)}, "learned_levels"),
        ({"p1": -0.1}, "p1"),
        ({"memory_budget_mb": 0}, "memory_budget_mb"),
        ({"p2_mode": "steep"}, "p2_mode"),
        ({"similarity": "sad"}, "similarity"),
        ({"precision": "fp16"}, "precision"),
        ({"lr_threshold": -1}, "lr_threshold"),
    ],
)
def test_match_config_checks_itself(changes, field):
    with pytest.raises(ConfigError) as info:
        MatchConfig(**changes)
    assert info.value.field == field
    with pytest.raises(ConfigError):  # derived configurations are checked too
        dataclasses.replace(MatchConfig(), **changes)


def test_match_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        MatchConfig().levels = 3  # type: ignore[misc]
