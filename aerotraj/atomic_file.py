"""Files written whole or not at all: a temporary file beside the target, renamed over it.

One place for the products (LAZ, PLY, CityJSON, meshes, COPC), the report, the sweep's cells and
the drift thresholds' disk cache: a reader (another process, a user's tool, a rerun after a kill)
sees the old file or the new one, never half of one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

_UMASK = os.umask(0o022)  # read once, at import (setting it is process-wide: not from a thread)
os.umask(_UMASK)


def write_atomically(path, write: Callable[[str], object]) -> Path:
    """Call write(tmp_path), then rename over `path`. The file gets the mode a plain open() would
    (0666 less the umask), not mkstemp's owner-only 0600, so others' tools can read the products."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.fchmod(fd, 0o666 & ~_UMASK)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomically(path, text: str) -> Path:
    return write_atomically(path, lambda tmp: Path(tmp).write_text(text))
