"""Batch manifests: CSV (header row) or JSON Lines, one pair per row.

Columns: ``id`` (letters, digits, ``._-``; unique), ``left``, ``right`` (paths relative to the
manifest), optional ``left_mask``, ``right_mask``, ``output`` (folder under --out, default the
id), and any field of the match request (``service.core.request.MatchParams``: ``disp_min``,
``disp_max``, ``model``, ``similarity``, ``precision``, ``levels``, ``learned_levels``, ``p1``,
``p2``, ``p2_mode``), checked by the same schema as the CLI and the HTTP API. Every row is
checked before anything is sent.
"""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass
from pathlib import Path

from service.core.request import PARAM_FIELDS, MatchParams, RequestError

FILE_COLUMNS = ("left", "right", "left_mask", "right_mask")
COLUMNS = ("id", *FILE_COLUMNS, *PARAM_FIELDS, "output")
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
    params: MatchParams = MatchParams()
    output: str = ""
    line: int = 0

    def form(self) -> dict[str, str]:
        """The form fields sent with the job (those the row gives)."""
        return self.params.wire()

    def files(self) -> dict[str, Path]:
        return {
            k: v
            for k, v in (
                ("left", self.left),
                ("right", self.right),
                ("left_mask", self.left_mask),
                ("right_mask", self.right_mask),
            )
            if v is not None
        }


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


def load(path: str | Path, check_files: bool = True) -> list[Row]:
    """Read and check a manifest; raises ManifestError naming every faulty row."""
    path = Path(path)
    if not path.is_file():
        raise ManifestError(f"{path}: no such manifest")
    base = path.resolve().parent
    rows: list[Row] = []
    errors: list[str] = []
    seen_ids: dict[str, int] = {}
    seen_out: dict[str, int] = {}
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
        for name in FILE_COLUMNS:
            value = str(rec.get(name) or "").strip()
            if not value:
                if name in ("left", "right"):
                    errors.append(f"{where}: {name} is missing")
                continue
            p = (base / value).resolve()
            if check_files and not p.is_file():
                errors.append(f"{where}: {name} {value!r} not found (paths are relative to the manifest)")
            files[name] = p
        try:
            params = MatchParams.parse({k: rec[k] for k in PARAM_FIELDS if k in rec})
        except RequestError as exc:
            errors.extend(f"{where}: {e.message}" for e in exc.errors)
            params = None
        output = str(rec.get("output") or rid).strip()
        if Path(output).is_absolute() or ".." in Path(output).parts:
            errors.append(f"{where}: output {output!r} must be a relative folder inside --out")
        elif output in seen_out:
            errors.append(f"{where}: output {output!r} already used on line {seen_out[output]}")
        seen_out.setdefault(output, line)
        if "left" in files and "right" in files and params is not None:
            rows.append(
                Row(
                    rid,
                    files["left"],
                    files["right"],
                    files.get("left_mask"),
                    files.get("right_mask"),
                    params,
                    output,
                    line,
                )
            )
    if errors:
        shown = errors[:50] + ([f"... and {len(errors) - 50} more"] if len(errors) > 50 else [])
        raise ManifestError(f"{path}: {len(errors)} problem(s), nothing was sent:\n  " + "\n  ".join(shown))
    return rows
