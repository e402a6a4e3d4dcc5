"""The web page: ``GET /`` and ``/ui`` (one HTML page, its script and style sheet; no build step).

The page uses the public API only, with the user's API key when one is given; the static files
themselves need no key.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from service.api.problems import Problem

UI_DIR = Path(__file__).resolve().parents[1] / "ui"
_FILES = {"app.js": "text/javascript", "style.css": "text/css"}

router = APIRouter(include_in_schema=False)


@router.get("/")
@router.get("/ui")
def page() -> FileResponse:
    return FileResponse(UI_DIR / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})


@router.get("/ui/{name}")
def asset(name: str) -> FileResponse:
    if name not in _FILES:
        raise Problem(404, f"no page asset {name!r}", field="name")
    return FileResponse(UI_DIR / name, media_type=_FILES[name], headers={"Cache-Control": "no-cache"})
