"""The structure-aware codec: a LiDAR frame as an organised range image (beams x columns).

Each return is reduced to one integer, its range quantised to the profile's step *along its own
ray* (the sensor's nominal ray for its ring and column), so the point error is the range error:
at most step/2, exactly (plus float32 rounding, and the off-ray distance of the input, which
`encode` checks is below `RAY_TOLERANCE`). With the sensor's range resolution as the step the
codec is lossless: points already quantised at that resolution come back bit for bit.

Coding, per frame:
* the valid-return mask as run lengths of the row-major image;
* per block of 64 columns of a row, one of three predictors from already decoded neighbours
  (chosen by the encoder for the fewest estimated bits): LEFT (previous return in the row), UP
  (the last return above in the same column) and PLANAR (left + up - up-left, i.e. LEFT applied
  to the vertical differences), each a sum along the row or the column, so prediction and its
  inverse are one pass over the pixels (numba loops: each pixel needs its decoded neighbours, and
  whole-image NumPy passes were slower; docs/measurements.md, "Compression");
* per block also an activity class (quartile of its residual cost), sent with the predictor: the
  ANS coder keeps one symbol histogram per class (forward-adaptive context modelling, so that
  decoding stays one vectorised call per class);
* the integers (run lengths, residuals zig-zag mapped) as symbols of a < 128 alphabet (small
  values direct, large ones as bit length + 2 mantissa bits, their low bits raw as bit planes;
  aerotraj.compress.symbols), entropy coded either by an ANS coder with the frame's own symbol
  histogram (`constriction`, the default) or by zstd (kept to show what the entropy coder buys);
  the mask runs always by zstd.

Why by hand: no library codes organised LiDAR range images (Draco and PCL's octree coder see
unordered points); constriction and zstandard do the entropy coding, numba the per-pixel loops.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numba
import numpy as np

from aerotraj.compress.codec import (
    FLAG_ORGANISED,
    CodecError,
    DecodedFrame,
    Header,
    Profile,
    Reader,
    blob,
    unzstd,
    zstd,
)
from aerotraj.compress.symbols import decode_symbols, encode_symbols, unzigzag, zigzag
from aerotraj.errors import InputError
from aerotraj.frame import Frame
from aerotraj.lidar import LidarSpec

LEFT, UP, PLANAR = 0, 1, 2
RAY_TOLERANCE = 2e-5  # metres off the nominal ray that float32 points may lie (120 m * 2^-23 ~ 1.4e-5)
MAX_STEPS = 1 << 23  # range / step must fit; also bounds every residual
BACKENDS = ("ans", "zstd")
BLOCK = 64  # columns per predictor / context block
CLASSES = 4  # activity classes, each with its own symbol histogram

_DIRS: dict[str, np.ndarray] = {}
_UNIT: dict[str, np.ndarray] = {}


def ray_directions(spec: LidarSpec) -> np.ndarray:
    """(beams * columns, 3) float32 unit rays, row-major; cached per sensor."""
    if spec.name not in _DIRS:
        _DIRS[spec.name] = spec.ray_directions().reshape(-1, 3).astype(np.float32)
    return _DIRS[spec.name]


def unit_rays(spec: LidarSpec) -> np.ndarray:
    """The same rays in float64, renormalised to exactly unit length (for the encoder's checks)."""
    if spec.name not in _UNIT:
        d = ray_directions(spec).astype(np.float64)
        _UNIT[spec.name] = d / np.linalg.norm(d, axis=1, keepdims=True)
    return _UNIT[spec.name]


def ray_points(spec: LidarSpec, pixel: np.ndarray, steps: np.ndarray, step: float) -> np.ndarray:
    """float32 points at `steps * step` metres along the rays of flat pixel indices `pixel`.

    float32 throughout, the same arithmetic as the simulator (aerotraj.sim.raycast: float32 rays
    times float32 quantised range), so lossless round trips of its frames are bit-exact."""
    r = steps.astype(np.float32) * np.float32(step)
    out = np.take(ray_directions(spec), pixel, axis=0)  # np.take: faster than fancy indexing here
    out *= r[:, None]
    return out


# ---------------------------------------------------------------------------------------------
# The valid-return mask as run lengths.


def _mask_runs(mask: np.ndarray) -> np.ndarray:
    """Alternating run lengths of the flat mask, starting with invalid (possibly a zero run)."""
    flat = mask.ravel().astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(edges)
    return np.concatenate([[0], runs]) if flat[0] else runs


def _mask_from_runs(runs: np.ndarray, pixels: int, count: int) -> np.ndarray:
    if runs.sum() != pixels:
        raise CodecError(f"mask runs cover {runs.sum()} pixels, the image has {pixels}")
    if runs[1::2].sum() != count:
        raise CodecError(f"mask has {runs[1::2].sum()} returns, header says {count}")
    return np.repeat(np.arange(len(runs)) % 2 == 1, runs)


# ---------------------------------------------------------------------------------------------
# Prediction.


@dataclass
class _Layout:
    """Where the valid pixels are, computed once per frame from the mask."""

    rows: np.ndarray  # row of each valid pixel (row-major order)
    cols: np.ndarray
    blk: np.ndarray  # its block: row * blocks_per_row + column // BLOCK
    bounds: np.ndarray  # (H + 1,) start of each row in the valid-pixel list
    blocks: int  # H * blocks_per_row

    @classmethod
    def of(cls, mask: np.ndarray) -> "_Layout":
        h, w = mask.shape
        nb = -(-w // BLOCK)
        return cls(*_layout_arrays(np.ascontiguousarray(mask), nb), h * nb)


# The per-pixel passes over the image are numba loops, one pass over the valid pixels in row-major
# order each, where NumPy needed a dozen whole-image passes (nonzero, a cumulative maximum down the
# columns, gathers, shifted copies).


@numba.njit(cache=True, nogil=True)
def _layout_arrays(mask, nb):
    h, w = mask.shape
    n = 0
    for r in range(h):
        for c in range(w):
            n += mask[r, c]
    rows, cols, blk = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    bounds = np.zeros(h + 1, np.int64)
    k = 0
    for r in range(h):
        for c in range(w):
            if mask[r, c]:
                rows[k], cols[k], blk[k] = r, c, r * nb + c // BLOCK
                k += 1
        bounds[r + 1] = k
    return rows, cols, blk, bounds


@numba.njit(cache=True, nogil=True)
def _predictions(image, cols, bounds):
    """(3, n) residuals of the LEFT, UP and PLANAR predictors for each valid pixel. U is the last
    valid value above in the column (0 where none); at a row's first pixel LEFT starts from U and
    PLANAR from a zero vertical step, so all three are the vertical residual there."""
    out = np.empty((3, len(cols)), np.int64)
    col_last = np.zeros(image.shape[1], np.int64)
    for r in range(len(bounds) - 1):
        v_prev, vert_prev = np.int64(0), np.int64(0)
        for i in range(bounds[r], bounds[r + 1]):
            c = cols[i]
            v = image[r, c]
            vert = v - col_last[c]
            first = i == bounds[r]
            out[0, i] = vert if first else v - v_prev
            out[1, i] = vert
            out[2, i] = vert if first else vert - vert_prev
            col_last[c] = v  # a row holds each column once: the next pixel reads another
            v_prev, vert_prev = v, vert
    return out


def _residuals(image: np.ndarray, mask: np.ndarray, lay: _Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-block predictor and activity class (blocks,) and each valid pixel's residual."""
    blk, nblk = lay.blk, lay.blocks
    cands = _predictions(np.ascontiguousarray(image, np.int64), lay.cols, lay.bounds)  # indexed by LEFT, UP, PLANAR
    # log2(1 + |d|) tracks a residual's coded bits: pick the predictor with the fewest per block.
    cost = np.log2(1.0 + np.abs(cands).astype(np.float32))
    per_block = np.stack([np.bincount(blk, weights=c, minlength=nblk) for c in cost])
    modes = per_block.argmin(axis=0).astype(np.uint8)
    pick = modes[blk]
    at = np.arange(len(blk))
    resid = cands[pick, at]
    # Activity class: quartile of the block's mean cost, so that each class gets its own histogram.
    n = np.bincount(blk, minlength=nblk)
    mean = per_block[modes, np.arange(nblk)] / np.maximum(n, 1)
    edges = np.quantile(mean[n > 0], np.linspace(0, 1, CLASSES + 1)[1:-1]) if n.any() else np.zeros(CLASSES - 1)
    classes = np.searchsorted(edges, mean).astype(np.uint8)
    return modes, classes, resid


def _reconstruct(modes: np.ndarray, mask: np.ndarray, lay: _Layout, resid: np.ndarray) -> np.ndarray:
    """Inverse of `_residuals`: the valid pixels' values, row-major."""
    out = np.empty(len(resid), np.int64)
    _reconstruct_rows(modes, lay.blk, lay.cols, lay.bounds, np.ascontiguousarray(resid, np.int64), mask.shape[1], out)
    return out


@numba.njit(cache=True, nogil=True)
def _reconstruct_rows(modes, blk, cols, bounds, resid, w, out):
    """Pixel by pixel, row by row: the row's first pixel and UP pixels are U + d, LEFT adds d to
    the previous pixel, PLANAR adds d and the step of U between the two columns (U: the last value
    decoded in the column). A loop because each row needs the row above: the vectorised form was a
    64-step loop of NumPy calls, an order of magnitude slower. int64 sums wrap alike in any
    order, so corrupt residuals give the same values (and the same range error) as before."""
    col_last = np.zeros(w, np.int64)
    for r in range(len(bounds) - 1):
        x, u_prev = np.int64(0), np.int64(0)
        for i in range(bounds[r], bounds[r + 1]):
            c = cols[i]
            u = col_last[c]
            m = modes[blk[i]]
            if i == bounds[r] or m == UP:
                x = u + resid[i]
            elif m == PLANAR:
                x = x + resid[i] + (u - u_prev)
            else:
                x = x + resid[i]
            col_last[c] = x  # a row holds each column once: the next pixel reads another
            u_prev = u
            out[i] = x


# ---------------------------------------------------------------------------------------------


class RangeImageCodec:
    name = "rangeimage"
    codec_id = 2

    def __init__(self, backend: str = "ans"):
        if backend not in BACKENDS:
            raise InputError("backend", backend, f"one of {BACKENDS}")
        self.backend = backend

    def max_error(self, prof: Profile, spec: LidarSpec | None) -> float:
        return prof.step(spec) / 2 + RAY_TOLERANCE

    def encode(self, frame: Frame, prof: Profile, spec: LidarSpec | None, header: Header) -> tuple[bytes, np.ndarray | None]:
        if spec is None or not header.flags & FLAG_ORGANISED:
            raise InputError("frame", frame.seq, "rangeimage needs an organised frame: ring, column and a sensor preset")
        step = prof.step(spec)
        if spec.max_range / step >= MAX_STEPS:
            raise InputError("step", step, f"too fine for {spec.max_range} m in {MAX_STEPS} steps")
        header.step = step
        h, w = spec.beams, spec.horizontal_samples
        pixel = np.asarray(frame.ring, np.int64) * w + np.asarray(frame.column, np.int64)
        if (np.diff(pixel) > 0).all():  # already in image order (the sensor's): no reordering copies
            order, pts = None, np.asarray(frame.points, np.float64)  # None: the frame's own order
        else:
            order = np.argsort(pixel, kind="stable")
            pixel = pixel[order]
            if len(pixel) > 1 and (np.diff(pixel) == 0).any():
                raise InputError("ring/column", "duplicate", "an organised frame has at most one return per pixel")
            pts = np.asarray(frame.points)[order].astype(np.float64)
        dirs = np.take(unit_rays(spec), pixel, axis=0)
        along = np.einsum("ij,ij->i", pts, dirs)
        off2 = np.einsum("ij,ij->i", pts, pts) - along**2  # exact unit rays: no cancellation beyond 1e-6 m
        if len(off2) and off2.max() > RAY_TOLERANCE**2:
            off = np.sqrt(off2.max())
            raise InputError("points", f"{off:.2e} m off their rays",
                             "rangeimage needs points on the sensor's nominal rays (use draco or zstd-float)")
        steps = np.rint(along / step).astype(np.int64)
        if len(steps) and (steps.min() < 0 or steps.max() >= MAX_STEPS):
            raise InputError("points", "range", f"ranges must be in [0, {MAX_STEPS * step:g}) m")
        mask = np.zeros(h * w, bool)
        mask[pixel] = True
        mask = mask.reshape(h, w)
        image = np.zeros(h * w, np.int64)
        image[pixel] = steps
        lay = _Layout.of(mask)
        modes, classes, resid = _residuals(image.reshape(h, w), mask, lay)
        runs = _mask_runs(mask)
        side = blob(zstd((modes | classes << 2).tobytes()))
        body = (bytes([self.backend == "ans"]) + struct.pack("<I", len(runs)) + encode_symbols(runs, "zstd") + side
                + encode_symbols(zigzag(resid), self.backend, classes[lay.blk]))
        return body, order

    def decode(self, header: Header, reader: Reader, spec: LidarSpec | None) -> DecodedFrame:
        if spec is None or not header.organised or header.step <= 0:
            raise CodecError("rangeimage frame without sensor geometry or step")
        h, w = spec.beams, spec.horizontal_samples
        backend = {0: "zstd", 1: "ans"}.get(reader.take(1)[0])
        if backend is None:
            raise CodecError("unknown entropy backend")
        n_runs = reader.u32()
        if n_runs > h * w + 1:
            raise CodecError(f"{n_runs} mask runs in a {h} x {w} image")
        runs = decode_symbols(reader, n_runs, "zstd")
        mask = _mask_from_runs(runs, h * w, header.count).reshape(h, w)
        lay = _Layout.of(mask)
        side = np.frombuffer(unzstd(reader.blob(), lay.blocks), np.uint8)
        modes, classes = side & 3, side >> 2
        if (modes > PLANAR).any() or (classes >= CLASSES).any():
            raise CodecError("unknown predictor or class")
        zz = decode_symbols(reader, header.count, backend, classes[lay.blk])
        steps = _reconstruct(modes, mask, lay, unzigzag(zz))
        if len(steps) and (steps.min() < 0 or steps.max() >= MAX_STEPS):
            raise CodecError("decoded range out of bounds")
        return DecodedFrame(ray_points(spec, lay.rows * w + lay.cols, steps, header.step), lay.rows.astype(np.int32),
                            lay.cols.astype(np.int32), None, "rangeimage" if backend == "ans" else "rangeimage-zstd", "",
                            header.step, header.sensor)


class RangeImageZstd(RangeImageCodec):
    """The same codec with zstd as its entropy coder (reads back with `decode` like the other)."""

    name = "rangeimage-zstd"

    def __init__(self):
        super().__init__("zstd")
