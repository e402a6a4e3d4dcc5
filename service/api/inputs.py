"""Request inputs shared by /v1/match and /v1/jobs: form parameters, uploads saved to disk while
hashing them, path inputs confined to the data root, and the header-only checks made before
any work is queued."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from fastapi import Form, UploadFile

from service.api.problems import Problem
from service.errors import InputError, with_field_names
from service.inference.registry import ModelError
from service.io import images
from service.run import PRECISIONS, SIMILARITIES, resolve_model

IMAGE_FIELDS = ("left", "right", "left_mask", "right_mask")
_MAGIC = ((b"II*\x00", ".tif"), (b"MM\x00*", ".tif"), (b"II+\x00", ".tif"), (b"MM\x00+", ".tif"),
          (b"\x89PNG", ".png"), (b"\xff\xd8\xff", ".jpg"))
_CHUNK = 1 << 20


@dataclass
class MatchParams:
    disp_min: int | None
    disp_max: int | None
    model: str
    similarity: str
    precision: str = "fp32"


def match_params(
    disp_min: int | None = Form(None, description="smallest disparity, pixels (left x matches right x - d)"),
    disp_max: int | None = Form(None, description="largest disparity, pixels"),
    model: str | None = Form(None, description="ncc or a shipped model (GET /v1/models); default: the model "
                                               "whose card says default, else ncc"),
    similarity: str | None = Form(None, description="learned similarity: cosine, mlp or fused; default: the "
                                                    "model card's"),
    precision: str = Form("fp32", description="learned feature graph: fp32 or int8 (quantised, faster)"),
) -> MatchParams:
    """Form fields checked up front (the range again once the image width is known); the model
    and similarity left out take the cards' defaults."""
    if similarity is not None and similarity not in SIMILARITIES:
        raise Problem(422, f"unknown similarity {similarity!r}; choose one of {', '.join(SIMILARITIES)}",
                      field="similarity")
    try:
        model, similarity, card = resolve_model(model or None, similarity or None)
    except ModelError as exc:
        raise Problem(422, str(exc), field="model") from None
    except InputError as exc:
        raise Problem(422, str(exc), field="similarity") from None
    if card is not None:
        try:
            card.features_for(precision)
        except InputError as exc:
            raise Problem(422, str(exc), field="precision") from None
    elif precision not in PRECISIONS:
        raise Problem(422, f"unknown precision {precision!r}; choose fp32 or int8", field="precision")
    if (disp_min is None) != (disp_max is None):
        raise Problem(422, "give both disp_min and disp_max, or neither for the default range",
                      field="disp_min" if disp_min is None else "disp_max")
    if disp_min is not None and disp_max is not None and disp_min > disp_max:
        raise Problem(422, f"disp_min {disp_min} is greater than disp_max {disp_max}", field="disp_min")
    return MatchParams(disp_min, disp_max, model, similarity, precision)


def check_range(params: MatchParams, width: int) -> None:
    for name in ("disp_min", "disp_max"):
        v = getattr(params, name)
        if v is not None and abs(v) >= width:
            raise Problem(422, f"{name} {v} is not inside the image: |d| must be under the width {width}", field=name)


def save_upload(upload: UploadFile, dest_stem: Path, field: str, hasher: "hashlib._Hash") -> Path:
    """Copy an upload to ``dest_stem`` + a suffix sniffed from its first bytes; feeds ``hasher``."""
    upload.file.seek(0)
    head = upload.file.read(8)
    if not head:
        raise Problem(422, f"{field}: empty file", field=field)
    suffix = next((s for magic, s in _MAGIC if head.startswith(magic)), None)
    if suffix is None:
        raise Problem(422, f"{field}: not a TIFF, PNG or JPEG image", field=field, slug="not-an-image")
    dest = dest_stem.with_suffix(suffix)
    hasher.update(field.encode())
    with open(dest, "wb") as out:
        out.write(head)
        hasher.update(head)
        while block := upload.file.read(_CHUNK):
            out.write(block)
            hasher.update(block)
    return dest


def save_uploads(uploads: dict[str, UploadFile | None], directory: Path) -> tuple[dict[str, Path], str]:
    """Save the given uploads into ``directory``; returns their paths and a SHA-256 of all content."""
    directory.mkdir(parents=True, exist_ok=True)
    h = hashlib.sha256()
    paths = {}
    for field in IMAGE_FIELDS:
        up = uploads.get(field)
        if up is not None:
            paths[field] = save_upload(up, directory / field, field, h)
    return paths, h.hexdigest()


def hash_uploads(uploads: dict[str, UploadFile | None]) -> str:
    """The content SHA-256 that ``save_uploads`` would return, without writing anything."""
    h = hashlib.sha256()
    for field in IMAGE_FIELDS:
        up = uploads.get(field)
        if up is not None:
            up.file.seek(0)
            h.update(field.encode())
            while block := up.file.read(_CHUNK):
                h.update(block)
    return h.hexdigest()


def resolve_path(root: Path | None, given: str, field: str) -> Path:
    """A path input, relative to the data root; anything resolving outside it is refused."""
    if root is None:
        raise Problem(422, "path inputs are disabled on this server (DEEPSIM_INPUT_ROOT is not set); upload the file",
                      field=field)
    base = root.resolve()
    p = (base / given).resolve()
    if not p.is_relative_to(base):
        raise Problem(422, f"{field}: {given!r} is outside the data root", field=field, slug="path-outside-root")
    if not p.is_file():
        raise Problem(422, f"{field}: {given!r} does not exist under the data root", field=field)
    return p


def check_images(paths: dict[str, Path], max_pixels: int, too_big_hint: str = "") -> tuple[int, int]:
    """Header-only checks: readable images, pixel limit, equal sizes. Returns (height, width)."""
    shapes = {}
    for field, path in paths.items():
        try:
            shapes[field] = images.probe(path, None)
        except InputError as exc:
            raise Problem(422, with_field_names(str(exc), {field: path}), field=field, slug="not-an-image") from None
    h, w = shapes["left"]
    for field in ("left", "right"):
        fh, fw = shapes[field]
        if fh * fw > max_pixels:
            raise Problem(413, f"{field} is {fw}x{fh} ({fh * fw / 1e6:.1f} MP), over the limit of "
                               f"{max_pixels / 1e6:.1f} MP{too_big_hint}", field=field, slug="image-too-large")
    if shapes["right"] != (h, w):
        rh, rw = shapes["right"]
        raise Problem(422, f"right is {rw}x{rh} but left is {w}x{h}; the pair must have one size", field="right")
    for field in ("left_mask", "right_mask"):
        if field in shapes and shapes[field] != (h, w):
            mh, mw = shapes[field]
            raise Problem(422, f"{field} is {mw}x{mh} but the images are {w}x{h}", field=field)
    return h, w


def match_request(paths: dict[str, Path], params: MatchParams, out_dir: Path) -> dict:
    """The worker's MatchRequest as a dict."""
    return {
        "left": str(paths["left"]), "right": str(paths["right"]), "out_dir": str(out_dir),
        "disp_min": params.disp_min, "disp_max": params.disp_max, "model": params.model,
        "similarity": params.similarity, "precision": params.precision,
        "left_mask": str(paths["left_mask"]) if "left_mask" in paths else None,
        "right_mask": str(paths["right_mask"]) if "right_mask" in paths else None,
    }


def fingerprint(params: MatchParams, content_sha: str, path_inputs: dict[str, str]) -> str:
    blob = json.dumps({"params": asdict(params), "content": content_sha, "paths": path_inputs}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()
