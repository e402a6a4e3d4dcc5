"""Errors raised for bad user input; the command line prints them on one line."""

from __future__ import annotations

import os
from collections.abc import Mapping


class InputError(ValueError):
    """The user's input cannot be matched (unreadable file, wrong size, bad range...)."""


def with_field_names(message: str, paths: Mapping[str, str | os.PathLike]) -> str:
    """An error message for an HTTP client: the server's paths of its uploads replaced by the
    names of the form fields they came in (``{"left": "/data/jobs/<id>/inputs/left.png"}``)."""
    for field, path in paths.items():
        message = message.replace(os.fspath(path), field)
    return message
