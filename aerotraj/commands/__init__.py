"""CLI command groups, one module per area, each with register(app). Shared helpers below."""

from __future__ import annotations

import functools
import sys

import typer


def friendly_errors(fn):
    """Turn aerotraj's InputError into a one-line message and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from aerotraj.errors import InputError

        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
            sys.exit(2)

    return wrapper
