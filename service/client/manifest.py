"""Batch manifests: CSV (header row) or JSON Lines, one pair per row.

Columns: ``id`` (letters, digits, ``._-``; unique), ``left``, ``right`` (paths relative to the
manifest), optional ``left_mask``, ``right_mask``, ``disp_min``, ``disp_max`` (both or neither,
pixels; left x matches right x - d), ``model``, ``similarity``, ``output`` (folder under --out,
default the id), ``precision`` (fp32 or int8). Every row is checked before anything is sent.
"""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass
from pathlib import Path

from service.core.choices import PRECISIONS, SIMILARITIES

COLUMNS = ("id", "left", "right", "left_mask", "right_mask", "disp_min", "disp_max", "model", "similarity",
           "precision", "output")
_ID = re.compile(r"^[A-Za-z0-9._-]{1,128}$")


class ManifestError(ValueError):
    """The manifest cannot be used; the message lists every faulty row."""


@dataclass(frozen=True)
class Row:
    id: str
    left: Path
    right: Path
    left_mask: Path | None = None
    right_mask: Path | None = None
    disp_min: int | None = None
    disp_max: int | None = None
    model: str | None = None
    similarity: str | None = None
    precision: str | None = None
    output: str = ""
    line: int = 0

    def form(self) -> dict[str, str]:
        """The form fields sent with the job."""
        out = {}
        for name in ("disp_min", "disp_max", "model", "similarity", "precision"):
            v = getattr(self, name)
            if v is not None:
                out[name] = str(v)
        return out

    def files(self) -> dict[str, Path]:
        return {k: v for k, v in (("left", self.left), ("right", self.right), ("left_mask", self.left_mask),
                                  ("right_mask", self.right_mask)) if v is not None}


def _records(path: Path) -> list[tuple[int, dict]]:
    text = path.read_text(encoding="utf-8-sig")
    if path.suffix.lower() in (".jsonl", ".ndjson", ".json"):
        out = []
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ManifestError(f"{path}:{n}: not JSON ({exc.msg})") from None
            if not isinstance(rec, dict):
                raise ManifestError(f"{path}:{n}: each line must be a JSON object")
            out.append((n, rec))
        return out
    reader = csv.DictReader(text.splitlines())
    if reader.fieldnames is None:
        raise ManifestError(f"{path}: empty manifest")
    return [(n + 2, {k.strip(): v for k, v in rec.items() if k is not None}) for n, rec in enumerate(reader)]


def _int(value, name: str, errors: list[str], where: str) -> int | None:
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    try:
        if isinstance(value, float) and not value.is_integer():
            raise ValueError
        return int(str(value).strip()) if not isinstance(value, (int, float)) else int(value)
    except ValueError:
        errors.append(f"{where}: {name} {value!r} is not an integer")
        return None


def load(path: str | Path, check_files: bool = True) -> list[Row]:
    """Read and check a manifest; raises ManifestError naming every faulty row."""
    path = Path(path)
    if not path.is_file():
        raise ManifestError(f"{path}: no such manifest")
    base = path.resolve().parent
    rows, errors, seen_ids, seen_out = [], [], {}, {}
    records = _records(path)
    if not records:
        raise ManifestError(f"{path}: no rows")
    for line, rec in records:
        where = f"{path.name}:{line}"
        unknown = sorted(set(rec) - set(COLUMNS))
        if unknown:
            errors.append(f"{where}: unknown column(s) {', '.join(unknown)}; known: {', '.join(COLUMNS)}")
        rid = str(rec.get("id") or "").strip()
        if not _ID.match(rid):
            errors.append(f"{where}: id {rid!r} must be 1-128 letters, digits, '.', '_' or '-'")
        elif rid in seen_ids:
            errors.append(f"{where}: id {rid!r} already used on line {seen_ids[rid]}")
        seen_ids.setdefault(rid, line)
        files = {}
        for name in ("left", "right", "left_mask", "right_mask"):
            value = str(rec.get(name) or "").strip()
            if not value:
                if name in ("left", "right"):
                    errors.append(f"{where}: {name} is missing")
                continue
            p = (base / value).resolve()
            if check_files and not p.is_file():
                errors.append(f"{where}: {name} {value!r} not found (paths are relative to the manifest)")
            files[name] = p
        dmin = _int(rec.get("disp_min"), "disp_min", errors, where)
        dmax = _int(rec.get("disp_max"), "disp_max", errors, where)
        if (dmin is None) != (dmax is None):
            errors.append(f"{where}: give both disp_min and disp_max, or neither")
        elif dmin is not None and dmax is not None and dmin > dmax:
            errors.append(f"{where}: disp_min {dmin} is greater than disp_max {dmax}")
        output = str(rec.get("output") or rid).strip()
        if Path(output).is_absolute() or ".." in Path(output).parts:
            errors.append(f"{where}: output {output!r} must be a relative folder inside --out")
        elif output in seen_out:
            errors.append(f"{where}: output {output!r} already used on line {seen_out[output]}")
        seen_out.setdefault(output, line)
        model = str(rec.get("model") or "").strip() or None
        similarity = str(rec.get("similarity") or "").strip() or None
        if similarity is not None and similarity not in SIMILARITIES:
            errors.append(f"{where}: similarity {similarity!r} must be one of {', '.join(SIMILARITIES)}")
        precision = str(rec.get("precision") or "").strip() or None
        if precision is not None and precision not in PRECISIONS:
            errors.append(f"{where}: precision {precision!r} must be one of {', '.join(PRECISIONS)}")
        if "left" in files and "right" in files:
            rows.append(Row(rid, files["left"], files["right"], files.get("left_mask"), files.get("right_mask"),
                            dmin, dmax, model, similarity, precision, output, line))
    if errors:
        shown = errors[:50] + ([f"... and {len(errors) - 50} more"] if len(errors) > 50 else [])
        raise ManifestError(f"{path}: {len(errors)} problem(s), nothing was sent:\n  " + "\n  ".join(shown))
    return rows
