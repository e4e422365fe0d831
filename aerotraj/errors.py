"""The one error type for bad input, so the CLI can print it without a traceback."""

from __future__ import annotations

from typing import Any


class InputError(ValueError):
    """Bad input: names the field, the value that was given and the limit that it broke."""

    def __init__(self, field: str, value: Any, limit: str):
        self.field = field
        self.value = value
        self.limit = limit
        super().__init__(f"{field} = {value!r}: {limit}")


def require(condition: bool, field: str, value: Any, limit: str) -> None:
    """Raise InputError(field, value, limit) unless condition holds."""
    if not condition:
        raise InputError(field, value, limit)


def require_finite(field: str, value: Any) -> None:
    import numpy as np

    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InputError(field, value if arr.size <= 12 else f"array{arr.shape}", "must be finite (no NaN or inf)")
