"""A small reader for TSPLIB instances with EUC_2D coordinates (the solver's reference tests).

Written by hand because the format needed here is tiny (a header of ``KEY : VALUE`` lines and a
``NODE_COORD_SECTION``) and the TSPLIB ``nint`` rounding rule must be applied exactly:
``d_ij = nint(sqrt(dx^2 + dy^2))`` with ``nint(x) = int(x + 0.5)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aerotraj.errors import InputError


@dataclass
class TsplibInstance:
    name: str
    coords: np.ndarray  # (n, 2)
    comment: str = ""

    def distances(self) -> np.ndarray:
        """TSPLIB EUC_2D distance matrix: nint of the Euclidean distance."""
        diff = self.coords[:, None, :] - self.coords[None, :, :]
        return np.floor(np.sqrt((diff**2).sum(axis=-1)) + 0.5)


def read_tsplib(path: str | Path) -> TsplibInstance:
    """Read a TSPLIB file of TYPE TSP with EDGE_WEIGHT_TYPE EUC_2D."""
    path = Path(path)
    if not path.is_file():
        raise InputError("path", str(path), "TSPLIB file not found")
    header: dict[str, str] = {}
    coords: list[tuple[float, float]] = []
    in_coords = False
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line == "EOF":
            if line == "EOF":
                break
            continue
        if in_coords:
            parts = line.split()
            if len(parts) != 3:
                raise InputError("path", str(path), f"bad NODE_COORD_SECTION line {line!r}: want 'index x y'")
            coords.append((float(parts[1]), float(parts[2])))
        elif line.startswith("NODE_COORD_SECTION"):
            in_coords = True
        elif ":" in line:
            key, value = line.split(":", 1)
            header[key.strip().upper()] = value.strip()
    kind = header.get("EDGE_WEIGHT_TYPE", "")
    if kind != "EUC_2D":
        raise InputError("EDGE_WEIGHT_TYPE", kind, "only EUC_2D is supported")
    dim = int(header.get("DIMENSION", len(coords)))
    if len(coords) != dim:
        raise InputError("DIMENSION", dim, f"file lists {len(coords)} coordinates")
    return TsplibInstance(header.get("NAME", path.stem), np.asarray(coords, dtype=float), header.get("COMMENT", ""))
