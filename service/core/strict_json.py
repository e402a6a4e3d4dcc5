"""Strict JSON (RFC 8259) for everything the service writes: metadata, job records, answers,
the batch client's files. Python's ``json`` writes ``NaN`` and ``Infinity`` by default, which
strict parsers (browsers' ``JSON.parse``, jq, Go, Java) refuse; here a float that is not finite is
written as null, and NumPy values and paths as their plain JSON forms."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def strict(o: Any) -> Any:
    """``o`` with NumPy scalars and arrays as Python values, paths as strings and every float
    that is not finite as None: what ``json.dumps(..., allow_nan=False)`` accepts."""
    if isinstance(o, dict):
        return {str(k): strict(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [strict(v) for v in o]
    if isinstance(o, np.ndarray):
        return strict(o.tolist())
    if isinstance(o, np.generic):
        return strict(o.item())
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, Path):
        return str(o)
    if o is None or isinstance(o, str | int | bool):
        return o
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(o: Any, **kw: Any) -> str:
    """``json.dumps`` of ``strict(o)``, refusing anything strict JSON cannot hold."""
    return json.dumps(strict(o), allow_nan=False, **kw)
