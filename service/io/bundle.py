"""A match's output files as one download: ZIP (the files as written, preview.png when the match
drew one) or NPZ (the arrays and the metadata)."""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np
import tifffile

from service.core import strict_json

FILES = ("disparity.tif", "similarity.tif", "occlusion.tif", "metadata.json")
PREVIEW = "preview.png"


def _write_zip(out_dir: Path, target) -> None:
    with zipfile.ZipFile(target, "w") as zf:
        for name in (*FILES, PREVIEW):
            if name == PREVIEW and not (out_dir / name).is_file():
                continue
            # the TIFFs and the PNG are deflated already: store them; compress the JSON
            method = zipfile.ZIP_DEFLATED if name.endswith(".json") else zipfile.ZIP_STORED
            zf.write(out_dir / name, name, compress_type=method)


def write_zip(out_dir: str | Path, name: str = "bundle.zip") -> Path:
    """Write ``out_dir/name`` atomically (temporary name, then rename)."""
    out = Path(out_dir)
    tmp = out / f".{name}.part"
    _write_zip(out, tmp)
    os.replace(tmp, out / name)
    return out / name


def zip_bytes(out_dir: str | Path) -> bytes:
    buf = io.BytesIO()
    _write_zip(Path(out_dir), buf)
    return buf.getvalue()


def npz_bytes(out_dir: str | Path) -> bytes:
    """disparity, similarity (float32), occlusion (uint8) and metadata (a JSON string)."""
    out = Path(out_dir)
    buf = io.BytesIO()
    meta = json.loads((out / "metadata.json").read_text())
    np.savez_compressed(
        buf,
        disparity=tifffile.imread(out / "disparity.tif"),
        similarity=tifffile.imread(out / "similarity.tif"),
        occlusion=tifffile.imread(out / "occlusion.tif"),
        metadata=np.array(strict_json.dumps(meta)),
    )
    return buf.getvalue()
