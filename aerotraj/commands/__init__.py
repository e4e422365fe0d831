"""CLI commands, one module per area. Each command is a module-level function (importable and
callable from Python: its typer options are `Annotated`, its defaults real values) decorated by
`friendly_errors`; each module's `register(app)` only adds its functions to the app."""

from __future__ import annotations

import functools
import sys

import typer


def error_line(exc: Exception) -> str | None:
    """The one-line message for bad input (InputError, pydantic ValidationError), else None."""
    from aerotraj.errors import InputError

    if isinstance(exc, InputError):
        return f"error: {exc}"
    from pydantic import ValidationError

    if isinstance(exc, ValidationError):
        errors = exc.errors(include_url=False)
        first = errors[0]
        field = ".".join(str(p) for p in first["loc"]) or exc.title
        value = repr(first.get("input"))
        if len(value) > 80:
            value = value[:77] + "..."
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        return f"error: {field} = {value}: {first['msg']}{more}"
    return None


def friendly_errors(fn):
    """Turn bad input (aerotraj's InputError, a pydantic ValidationError) into a one-line message
    naming the field and the value, and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:
            line = error_line(exc)
            if line is None:
                raise
            typer.secho(line, err=True, fg=typer.colors.RED)
            sys.exit(2)

    return wrapper


def given(ctx, fn, values: dict) -> dict:
    """The options among `values` (a command's arguments by name) that the user gave: run from the
    command line (`ctx`, the command's typer.Context), those whose parameter source is not a
    default; called from Python (`ctx` None), those that differ from `fn`'s defaults."""
    import inspect

    if ctx is not None:
        return {k: v for k, v in values.items()
                if getattr(ctx.get_parameter_source(k), "name", "DEFAULT") not in ("DEFAULT", "DEFAULT_MAP")}
    defaults = inspect.signature(fn).parameters
    return {k: v for k, v in values.items() if k not in defaults or v != defaults[k].default}


def parse_origin(text: str | None) -> list[float] | None:
    """`--origin LAT,LON,ALT` as three floats (None when not given); range checks are resolve_origin's,
    but a latitude beyond +-90 whose longitude is a valid latitude is named as swapped here."""
    from aerotraj.errors import InputError, require

    if text is None:
        return None
    try:
        where = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError("origin", text, "LAT,LON,ALT in degrees and metres") from None
    require(not (len(where) >= 2 and abs(where[0]) > 90 and abs(where[1]) <= 90), "origin", text,
            "its latitude (1st number) is not one but its 2nd number is: it looks like LON,LAT; --origin is LAT,LON,ALT")
    return where
