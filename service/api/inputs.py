"""Request inputs shared by /v1/match and /v1/jobs: form parameters, uploads saved to disk while
hashing them, path inputs confined to the data root, and the plan step made before any work is
queued."""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated

from fastapi import Form, Request, UploadFile
from pydantic import ConfigDict

from service.api.problems import Problem
from service.core import request
from service.core.failures import FailureKind, describe
from service.core.refusals import Refused
from service.core.request import MatchParams, MatchRequest
from service.core.settings import Settings
from service.errors import InputError, with_field_names
from service.io import gdal
from service.plan import Limits, MatchPlan, plan_files

IMAGE_FIELDS = request.FILE_FIELDS
_MAGIC = (
    (b"II*\x00", ".tif"),
    (b"MM\x00*", ".tif"),
    (b"II+\x00", ".tif"),
    (b"MM\x00+", ".tif"),
    (b"\x89PNG", ".png"),
    (b"\xff\xd8\xff", ".jpg"),
    (b"\x00\x00\x00\x0cjP", ".jp2"),
    (b"\xffO\xffQ", ".j2k"),
)
#: read through GDAL, so only with the geo extra
_GDAL_MAGIC = ((b"NITF", ".ntf"), (b"NSIF", ".ntf"))
log = logging.getLogger(__name__)

_CHUNK = 1 << 20


class FormParams(MatchParams):
    """The match parameters as form fields, beside the uploads and path fields of the same form."""

    model_config = ConfigDict(extra="ignore", frozen=True)


#: the form fields a match or a job takes besides the request schema's
FORM_FIELDS = (*IMAGE_FIELDS, *(f"{f}_path" for f in IMAGE_FIELDS), "format")
#: the fields that may be given more than once (their values are merged: ``0,1`` and ``2``)
REPEATABLE = ("learned_levels",)


def check_form_fields(fields: Iterable[str], known: Iterable[str]) -> None:
    """422 for a field the form does not take (``dispmin`` for ``disp_min``) and for one given
    twice (which value would be meant?): both used to be passed over in silence."""
    names = list(fields)
    known = set(known)
    for name in names:
        if name not in known:
            raise Problem(422, f"unknown field {name!r}; the fields are {', '.join(sorted(known))}", field=name)
    for name in dict.fromkeys(names):
        if names.count(name) > 1 and name not in REPEATABLE:
            raise Problem(422, f"field {name!r} is given {names.count(name)} times; give it once", field=name)


async def match_params(request: Request, form: Annotated[FormParams, Form()]) -> MatchParams:
    """The form's match parameters, read by the request schema (a bad field answers 422 through
    the validation handler). A field the form does not take, or one given twice, is refused
    (``check_form_fields``); the rest is the plan step's (``plan_match``)."""
    raw = await request.form()  # parsed already for ``form``; starlette keeps it
    check_form_fields([k for k, _ in raw.multi_items()], (*MatchParams.model_fields, *FORM_FIELDS))
    return MatchParams.model_validate(form.model_dump())


def plan_match(params: MatchParams, paths: dict[str, Path], settings: Settings, limits: Limits) -> MatchPlan:
    """The plan step (``service.plan``) on the saved inputs: a refusal answers its status
    (422, 413) as problem+json with its code as the slug, and names no server path; a broken
    models folder is the server's fault (500), never the client's 422."""
    try:
        plan = plan_files(params, paths, settings=settings, limits=limits)
    except Refused as exc:
        raise Problem(
            exc.status, with_field_names(str(exc), paths), field=exc.field, slug=exc.code, **exc.extra
        ) from None
    except InputError as exc:
        failure = describe(exc)
        if failure.kind == FailureKind.CONFIG:
            log.error("the models cannot be read: %s", exc)
            raise Problem(500, "the service's models cannot be read; it is logged", slug="models-broken") from None
        raise
    if plan.deprecated:
        log.warning("deprecated spelling: %s", plan.deprecated)
    return plan


def ran(params: MatchParams, plan: MatchPlan) -> MatchParams:
    """``params`` with the model and similarity the plan runs (ncc: no similarity), as the job
    and its workers keep them."""
    return params.model_copy(update={"model": plan.model, "similarity": plan.similarity})


def save_upload(upload: UploadFile, dest_stem: Path, field: str, hasher: hashlib._Hash) -> Path:
    """Copy an upload to ``dest_stem`` + a suffix sniffed from its first bytes; feeds ``hasher``."""
    upload.file.seek(0)
    head = upload.file.read(8)
    if not head:
        raise Problem(422, f"{field}: empty file", field=field)
    with_gdal = gdal.available()
    known = _MAGIC + (_GDAL_MAGIC if with_gdal else ())
    suffix = next((s for magic, s in known if head.startswith(magic)), None)
    if suffix is None:
        what = (
            "a TIFF, PNG, JPEG, JPEG 2000 or NITF image"
            if with_gdal
            else f"a TIFF, PNG, JPEG or JPEG 2000 image ({gdal.HINT})"
        )
        raise Problem(422, f"{field}: not {what}", field=field, slug="not-an-image")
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
        raise Problem(
            422, "path inputs are disabled on this server (DEEPSIM_INPUT_ROOT is not set); upload the file", field=field
        )
    base = root.resolve()
    p = (base / given).resolve()
    if not p.is_relative_to(base):
        raise Problem(422, f"{field}: {given!r} is outside the data root", field=field, slug="path-outside-root")
    if not p.is_file():
        raise Problem(422, f"{field}: {given!r} does not exist under the data root", field=field)
    return p


def shown_inputs(uploads: dict[str, UploadFile | None], given: dict[str, str | None]) -> dict[str, str]:
    """How the client named each input: ``upload:<its file name>``, or the path it gave."""
    out = {}
    for f in IMAGE_FIELDS:
        upload = uploads.get(f)
        if given.get(f):
            out[f] = str(given[f])
        elif upload is not None:
            out[f] = f"upload:{Path(upload.filename or '').name}"
    return out


def match_request(paths: dict[str, Path], params: MatchParams, out_dir: Path, shown: dict[str, str]) -> dict:
    """The worker's MatchRequest, as the JSON the job store and the workers keep; ``shown``: the
    inputs as the client named them (``shown_inputs``), which the metadata gives instead of the
    server's paths."""
    files = {f: str(paths[f]) for f in IMAGE_FIELDS if f in paths}
    return MatchRequest.of(params, out_dir=str(out_dir), shown=shown, **files).model_dump(mode="json")


def fingerprint(params: MatchParams, content_sha: str, path_inputs: dict[str, str]) -> str:
    blob = json.dumps(
        {"params": params.model_dump(mode="json"), "content": content_sha, "paths": path_inputs}, sort_keys=True
    )
    return hashlib.sha256(blob.encode()).hexdigest()
