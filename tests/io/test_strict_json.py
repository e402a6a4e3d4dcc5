"""Everything the service writes is strict JSON: no NaN or Infinity, which strict parsers refuse."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from service.core import strict_json
from service.io.outputs import write_json


def strict_loads(text: str):
    def refuse(name: str):
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_a_float_that_is_not_finite_is_written_as_null(tmp_path):
    obj = {
        "nan": math.nan,
        "inf": -math.inf,
        "f32": np.float32("nan"),
        "array": np.array([1.5, np.inf, 2.0], np.float32),
        "nested": [{"x": (1, math.inf)}],
        "path": Path("a/b"),
        "ok": 0.25,
    }
    with pytest.raises(ValueError):  # what Python's json would write, and strict parsers refuse
        strict_loads(json.dumps({"nan": math.nan}))
    write_json(tmp_path / "m.json", obj)
    back = strict_loads((tmp_path / "m.json").read_text())
    assert back == {
        "nan": None,
        "inf": None,
        "f32": None,
        "array": [1.5, None, 2.0],
        "nested": [{"x": [1, None]}],
        "path": "a/b",
        "ok": 0.25,
    }
    assert strict_loads(strict_json.dumps(obj)) == back


def test_what_json_cannot_hold_is_refused():
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        strict_json.dumps({"x": object()})
