"""Model files: LAZ (laspy with the lazrs backend) and PLY; readers for both and for foreign LAS tiles.

LAZ: LAS 1.4, point format 6 (7 with colour), 1 mm scales, coordinates in a projected CRS (the
mission's UTM zone from aerotraj.geo.LocalFrame, or a given EPSG) stored as a WKT VLR; heights are
WGS84 ellipsoidal. Extra dimension `session_id` (uint16); gps_time holds mission seconds; intensity
in [0, 1] maps to the full uint16 range. The mission's ENU origin goes into an "aerotraj" VLR so
`read_laz` can return ENU again. The chunks are compressed on every core (lazrs' parallel
backend), and the CRS coordinates come from a quadratic polynomial fitted to the exact transform
over the model's box (`crs_coords`): pyproj's call per point was most of a large model's writing.
The polynomial and the records' integers are compiled loops filling laspy's record array straight
(its scale-aware setters copy and check field by field), and `write_laz` builds and compresses the
records a piece at a time through laspy's LasWriter (no whole copy of them; the GIL, which lazrs
holds while it compresses, is free between pieces for the threads writing the other files).

PLY: written by hand (a header plus one NumPy structured array, binary little endian) because
Open3D's writer cannot carry gps_time / session attributes; Open3D reads the files (tested).

Both writers go to a temporary file in the target folder and rename it into place, so a reader never
sees half a file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numba
import numpy as np

from aerotraj.atomic_file import write_atomically
from aerotraj.errors import InputError, require
from aerotraj.geo import LocalFrame
from aerotraj.model.assemble import PointModel

_ORIGIN_VLR = ("aerotraj", 1)
_PLY_TYPES = {"f8": "double", "f4": "float", "u2": "ushort", "u1": "uchar", "i4": "int"}
_PLY_DTYPES = {v: k for k, v in _PLY_TYPES.items()} | {"float64": "f8", "float32": "f4", "uint16": "u2", "uint8": "u1", "int32": "i4"}
_PIECE = 20 * 50_000  # points compressed per call: whole LAZ chunks (laspy's 50,000 points)
FIT_TOLERANCE_M = 1e-4  # crs_coords' polynomial is used where it is this close to the exact transform (a tenth of the files' 1 mm)


def _check_model(model: PointModel) -> None:
    require(len(model) > 0, "model", "0 points", "nothing to write")
    if not np.isfinite(model.xyz).all():
        raise InputError("model.xyz", "non-finite points", "must be finite (the assembler never lets NaN in)")


def height_colours(z: np.ndarray, cmap: str = "viridis") -> np.ndarray:
    """(N, 3) uint8 colours from the height, 2nd to 98th percentile stretched over a matplotlib map."""
    from matplotlib import colormaps

    lo, hi = np.percentile(z, [2, 98]) if len(z) else (0.0, 1.0)
    u = np.clip((z - lo) / max(hi - lo, 1e-9), 0, 1)
    return (colormaps[cmap](u)[:, :3] * 255).round().astype(np.uint8)


def projected_crs(frame: LocalFrame, epsg: int | None = None):
    """The pyproj CRS the products are written in: EPSG `epsg`, by default the origin's UTM zone."""
    from pyproj import CRS

    code = epsg or frame.utm_epsg
    try:
        crs = CRS.from_epsg(code)
    except Exception as exc:
        raise InputError("epsg", code, f"not a known EPSG code ({exc})") from None
    require(crs.is_projected, "epsg", code, "must be a projected CRS (metres east/north)")
    return crs


def _column_bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each column's minimum and maximum of an (N, 3) array: a column at a time is several times
    faster than NumPy's reduction over axis 0."""
    cols = [a[:, i] for i in range(a.shape[1])]
    return np.array([c.min() for c in cols]), np.array([c.max() for c in cols])


def _terms(enu: np.ndarray, centre: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """The quadratic's 10 terms, (N, 10), for the fit's few nodes (`_quadratic` evaluates the same
    terms point by point)."""
    x, y, z = ((enu - centre) / scale).T
    return np.stack([np.ones(len(x)), x, y, z, x * x, y * y, z * z, x * y, x * z, y * z], axis=1)


@numba.njit(cache=True, nogil=True)
def _quadratic(enu, centre, scale, coef, base, out):
    """out[i] = base + coef @ terms(enu[i]), one pass over the points (NumPy's 10 x N terms and
    their product were most of a large model's CRS conversion)."""
    for i in range(len(enu)):
        x, y, z = (enu[i, 0] - centre[0]) / scale[0], (enu[i, 1] - centre[1]) / scale[1], (enu[i, 2] - centre[2]) / scale[2]
        for r in range(3):
            c = coef[r]
            out[i, r] = base[r] + (c[0] + c[1] * x + c[2] * y + c[3] * z + c[4] * x * x + c[5] * y * y + c[6] * z * z + c[7] * x * y + c[8] * x * z + c[9] * y * z)


@numba.njit(cache=True, nogil=True)
def _scaled(coords, offsets, scales, X, Y, Z):
    """The LAS integers of CRS coordinates: round((c - offset) / scale), as laspy's setter rounds."""
    for i in range(len(coords)):
        X[i] = np.int32(np.round((coords[i, 0] - offsets[0]) / scales[0]))
        Y[i] = np.int32(np.round((coords[i, 1] - offsets[1]) / scales[1]))
        Z[i] = np.int32(np.round((coords[i, 2] - offsets[2]) / scales[2]))


def crs_coords(frame: LocalFrame, enu: np.ndarray, epsg: int) -> np.ndarray:
    """ENU (N, 3) -> EPSG `epsg` as `frame.enu_to_crs` gives it (`_crs_map` over the points' box)."""
    enu = np.asarray(enu, np.float64).reshape(-1, 3)
    return _crs_map(frame, *_column_bounds(enu), epsg)[0](enu)


def _crs_map(frame: LocalFrame, lo: np.ndarray, hi: np.ndarray, epsg: int):
    """ENU -> EPSG `epsg` for points in the box [lo, hi]: a quadratic polynomial least-squares
    fitted to the exact transform at 5 x 5 x 5 nodes over the box. The map is smooth at the scale of
    a site (third-order terms ~ d³/R²): the fit is checked at the nodes and the centres of their
    cells, and a box where it is further than half FIT_TOLERANCE_M from the exact transform there
    (one kilometres across) gets the exact transform point by point. Returns (the map, a CRS box
    that holds every point of the ENU box: `_enclosing`; None with the exact transform)."""
    centre, scale = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1.0)
    axes = [np.linspace(-1, 1, 5) * scale[i] + centre[i] for i in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    mids = np.stack(np.meshgrid(*[(a[1:] + a[:-1]) / 2 for a in axes], indexing="ij"), axis=-1).reshape(-1, 3)
    exact = frame.enu_to_crs(nodes, epsg)
    base = exact.mean(axis=0)
    coef = np.linalg.lstsq(_terms(nodes, centre, scale), exact - base, rcond=None)[0].T  # (3, 10)
    check = np.concatenate([nodes, mids])
    if np.abs(_terms(check, centre, scale) @ coef.T + base - frame.enu_to_crs(check, epsg)).max() > FIT_TOLERANCE_M / 2:  # a margin: the worst point lies between them
        return (lambda enu: frame.enu_to_crs(enu, epsg)), None
    coef = np.ascontiguousarray(coef)

    def fitted(enu: np.ndarray) -> np.ndarray:
        out = np.empty_like(enu)
        _quadratic(enu, centre, scale, coef, base, out)
        return out

    return fitted, _enclosing(coef, base)


def _enclosing(coef: np.ndarray, base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A box that holds the quadratic's values over its whole domain (its terms' variables within
    [-1, 1]: the constant, each term's coefficient at its worst sign, a square's no lower than 0):
    the LAZ's offsets and range check from it, without a pass over the points (laspy's writer
    records the points' own bounds as it writes them)."""
    c = np.asarray(coef)
    spread = np.abs(c[:, [1, 2, 3, 7, 8, 9]]).sum(axis=1)
    lo = base + c[:, 0] - spread + np.minimum(c[:, 4:7], 0).sum(axis=1)
    hi = base + c[:, 0] + spread + np.maximum(c[:, 4:7], 0).sum(axis=1)
    return lo, hi


def _header(frame: LocalFrame, crs, lo: np.ndarray, hi: np.ndarray, color_by_height: bool):
    """The LAS 1.4 header of points whose CRS coordinates lie within [lo, hi]."""
    import laspy

    require(float((hi - lo).max()) < 2**31 * 0.001, "model.xyz", f"{(hi - lo).max():.0f} m across", "must fit LAS's 32-bit integers at 1 mm (2147 km)")
    header = laspy.LasHeader(point_format=7 if color_by_height else 6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(lo)
    header.add_extra_dim(laspy.ExtraBytesParams(name="session_id", type=np.uint16, description="SLAM session"))
    header.add_crs(crs)
    origin = json.dumps({"lat0": frame.lat0, "lon0": frame.lon0, "alt0": frame.alt0}).encode()
    header.vlrs.append(laspy.VLR(user_id=_ORIGIN_VLR[0], record_id=_ORIGIN_VLR[1], description="ENU origin", record_data=origin))
    return header


def _records(header, coords: np.ndarray, model: PointModel, part: slice, rgb: np.ndarray | None):
    """The records of the model's points `part` (their CRS coordinates `coords`), the fields set
    straight (laspy's scale-aware setters check and copy each)."""
    import laspy

    points = laspy.ScaleAwarePointRecord.zeros(len(coords), header=header)  # sized once, not grown per field
    a = points.array
    _scaled(coords, header.offsets, header.scales, a["X"], a["Y"], a["Z"])
    a["gps_time"] = model.gps_time[part]
    a["session_id"] = model.session[part]
    if model.intensity is not None:
        a["intensity"] = np.clip(np.round(model.intensity[part] * 65535), 0, 65535)
    if rgb is not None:
        a["red"], a["green"], a["blue"] = (rgb[part, i].astype(np.uint16) * 257 for i in range(3))
    return points


def las_data(model: PointModel, frame: LocalFrame, epsg: int | None = None, color_by_height: bool = False):
    """The laspy.LasData of the model (ENU in `frame`) in EPSG `epsg` (default: the origin's UTM zone),
    as model.laz holds it (the COPC writer takes the same records)."""
    import laspy

    _check_model(model)
    crs = projected_crs(frame, epsg)
    xyz = np.asarray(model.xyz, np.float64)
    to_crs, box = _crs_map(frame, *_column_bounds(xyz), crs.to_epsg())
    coords = to_crs(xyz)
    header = _header(frame, crs, *(box if box is not None else _column_bounds(coords)), color_by_height)  # write_laz's header
    rgb = height_colours(model.xyz[:, 2]) if color_by_height else None
    return laspy.LasData(header, points=_records(header, coords, model, slice(None), rgb))


def write_laz(path, model: PointModel, frame: LocalFrame, epsg: int | None = None, color_by_height: bool = False) -> Path:
    """Write the model (ENU in `frame`) as LAZ in EPSG `epsg` (default: the origin's UTM zone):
    las_data's records, built and compressed a piece at a time."""
    import laspy

    _check_model(model)
    crs = projected_crs(frame, epsg)
    xyz = np.asarray(model.xyz, np.float64)
    to_crs, box = _crs_map(frame, *_column_bounds(xyz), crs.to_epsg())
    parts = [slice(a, a + _PIECE) for a in range(0, len(model), _PIECE)]
    if box is None:  # the offsets first: from the polynomial's box, or else a pass over the points
        bounds = np.array([_column_bounds(to_crs(xyz[p])) for p in parts])
        box = bounds[:, 0].min(axis=0), bounds[:, 1].max(axis=0)
    header = _header(frame, crs, *box, color_by_height)
    rgb = height_colours(model.xyz[:, 2]) if color_by_height else None

    def write(tmp):
        with laspy.open(tmp, mode="w", header=header, laz_backend=laspy.LazBackend.LazrsParallel) as out:
            for p in parts:
                out.write_points(_records(header, to_crs(xyz[p]), model, p, rgb))

    return write_atomically(path, write)


def read_laz(path, frame: LocalFrame | None = None) -> tuple[PointModel, LocalFrame, object]:
    """Read a file from write_laz back to ENU: (model, frame, pyproj CRS). frame defaults to the stored origin."""
    import laspy
    from pyproj import Transformer

    with laspy.open(path, laz_backend=laspy.LazBackend.Lazrs) as f:
        las = f.read()
    crs = las.header.parse_crs()
    require(crs is not None, "path", str(path), "file has no CRS")
    if frame is None:
        vlr = las.header.vlrs.get_by_id(_ORIGIN_VLR[0], [_ORIGIN_VLR[1]])
        require(bool(vlr), "frame", None, "file has no aerotraj ENU origin; pass the LocalFrame")
        frame = LocalFrame(**json.loads(vlr[0].record_data))
    lon, lat = Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(np.asarray(las.x), np.asarray(las.y))
    xyz = frame.to_enu(lat, lon, np.asarray(las.z))
    names = set(las.point_format.dimension_names)
    session = np.asarray(las.session_id, np.uint16) if "session_id" in names else np.zeros(len(xyz), np.uint16)
    intensity = np.asarray(las.intensity, np.float32) / 65535
    return PointModel(xyz, np.asarray(las.gps_time, float), session, intensity), frame, crs


def read_las_points(path) -> tuple[np.ndarray, object, np.ndarray]:
    """Any LAS/LAZ tile -> (points in metres, pyproj CRS, classification).

    Points are local: the header's minimum corner is subtracted (in the file's units), then the
    units become metres via the CRS's axis unit (feet for US state-plane tiles). z is taken to share
    the horizontal unit when the file names no vertical unit. Axes are the projection's grid axes
    (ENU-like: grid north differs from true north by the meridian convergence).
    """
    import laspy

    path = Path(path)
    require(path.is_file(), "path", str(path), "no such file")
    with laspy.open(path, laz_backend=laspy.LazBackend.Lazrs) as f:
        las = f.read()
    crs = las.header.parse_crs()
    factor = 1.0
    if crs is not None and crs.axis_info:
        factor = float(crs.axis_info[0].unit_conversion_factor)
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]) - las.header.mins
    return xyz * factor, crs, np.asarray(las.classification, np.uint8)


def write_ply(path, model: PointModel, color_by_height: bool = False) -> Path:
    """Binary little-endian PLY with x y z (double), gps_time, session, intensity, optional colour."""
    _check_model(model)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("gps_time", "<f8"), ("session", "<u2")]
    if model.intensity is not None:
        fields.append(("intensity", "<f4"))
    if color_by_height:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(model), dtype=fields)
    data["x"], data["y"], data["z"] = model.xyz.T
    data["gps_time"], data["session"] = model.gps_time, model.session
    if model.intensity is not None:
        data["intensity"] = model.intensity
    if color_by_height:
        rgb = height_colours(model.xyz[:, 2])
        data["red"], data["green"], data["blue"] = rgb.T
    props = "".join(f"property {_PLY_TYPES[np.dtype(t).str.lstrip('<|')]} {n}\n" for n, t in fields)
    head = f"ply\nformat binary_little_endian 1.0\ncomment aerotraj model, ENU metres\nelement vertex {len(model)}\n{props}end_header\n"

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(head.encode("ascii"))
            data.tofile(f)

    return write_atomically(path, write)


def read_ply(path) -> tuple[PointModel, np.ndarray | None]:
    """Read a binary little-endian vertex-only PLY (as write_ply makes): (model, colours or None)."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    require(raw.startswith(b"ply\n") and end > 0, "path", str(path), "not a PLY file")
    lines = raw[:end].decode("ascii").splitlines()
    require("format binary_little_endian 1.0" in lines, "path", str(path), "only binary little-endian PLY is read")
    n, fields = 0, []
    for ln in lines:
        parts = ln.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts and parts[0] == "property":
            require(parts[1] in _PLY_DTYPES, "ply property", ln, "list or unknown property types are not read")
            fields.append((parts[2], "<" + _PLY_DTYPES[parts[1]]))
        elif parts and parts[0] == "element" and parts[1] != "vertex":
            raise InputError("ply element", parts[1], "only a vertex element is read")
    data = np.frombuffer(raw, dtype=fields, count=n, offset=end + len(b"end_header\n"))
    names = data.dtype.names
    xyz = np.column_stack([data["x"], data["y"], data["z"]]).astype(float)
    model = PointModel(
        xyz,
        data["gps_time"].astype(float) if "gps_time" in names else np.zeros(n),
        data["session"].astype(np.uint16) if "session" in names else np.zeros(n, np.uint16),
        data["intensity"].astype(np.float32) if "intensity" in names else None,
    )
    rgb = np.column_stack([data["red"], data["green"], data["blue"]]) if "red" in names else None
    return model, rgb
