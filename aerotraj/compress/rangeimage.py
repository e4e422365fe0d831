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
  to the vertical differences). All three decode with one segmented cumulative sum per row, so
  decoding is a 64-step loop of vectorised NumPy;
* per block also an activity class (quartile of its residual cost), sent with the predictor: the
  ANS coder keeps one symbol histogram per class (forward-adaptive context modelling, so that
  decoding stays one vectorised call per class);
* the integers (run lengths, residuals zig-zag mapped) as symbols of a < 128 alphabet (small
  values direct, large ones as bit length + 2 mantissa bits, their low bits raw as bit planes), entropy coded
  either by an ANS coder with the frame's own symbol histogram (`constriction`, the default) or
  by zstd (kept to show what the entropy coder buys); the mask runs always by zstd.

Why by hand: no library codes organised LiDAR range images (Draco and PCL's octree coder see
unordered points); constriction and zstandard do the entropy coding.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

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
    return ray_directions(spec)[pixel] * r[:, None]


# ---------------------------------------------------------------------------------------------
# Integers as symbols: values below DIRECT are their own symbol; a larger value becomes a bucket
# symbol (its bit length and the MANTISSA bits after its leading one) plus its remaining low
# bits sent raw (they are near-uniform noise). The alphabet stays under 128 whatever the step,
# so depth edges (residuals of metres) cost tens of bits, not an escape to 32-bit words.

DIRECT = 32
MANTISSA = 2
MAX_BITS = 25  # every coded value is < 2^25 (residuals are bounded by 2 * MAX_STEPS)
_LOW = MAX_BITS - 1 - MANTISSA  # most raw bits of one value
ALPHABET = DIRECT + (MAX_BITS - DIRECT.bit_length() + 1) * (1 << MANTISSA)


def _zigzag(v: np.ndarray) -> np.ndarray:
    return np.where(v >= 0, 2 * v, -2 * v - 1).astype(np.int64)


def _unzigzag(u: np.ndarray) -> np.ndarray:
    return (u >> 1) ^ -(u & 1)


def _categorical(counts: np.ndarray):
    import constriction

    return constriction.stream.model.Categorical(counts / counts.sum(), perfect=False)


def _raw_bits(sym: np.ndarray) -> np.ndarray:
    """Raw low-bit count of each symbol."""
    return np.where(sym < DIRECT, 0, (sym - DIRECT) // (1 << MANTISSA) + DIRECT.bit_length() - 1 - MANTISSA)


def _pack_low_bits(v: np.ndarray, low: np.ndarray) -> bytes:
    """The `low[i]` low bits of each v[i]: values grouped by bit count k (ascending), each group
    as k bit planes (np.packbits), so the work is one vectorised pass per group."""
    out = []
    for k in np.unique(low):
        g = v[low == k]
        out.append(np.packbits(((g[None, :] >> np.arange(k)[:, None]) & 1).astype(np.uint8), axis=1).tobytes())
    return b"".join(out)


def _unpack_low_bits(reader: Reader, low: np.ndarray) -> np.ndarray:
    rest = np.zeros(len(low), np.int64)
    for k in np.unique(low):
        sel = np.flatnonzero(low == k)
        row = (len(sel) + 7) // 8
        planes = np.frombuffer(reader.take(int(k) * row), np.uint8).reshape(int(k), row)
        bits = np.unpackbits(planes, axis=1, count=len(sel)).astype(np.int64)
        rest[sel] = (bits << np.arange(k)[:, None]).sum(axis=0)
    return rest


def encode_symbols(values: np.ndarray, backend: str, classes: np.ndarray | None = None) -> bytes:
    """Non-negative integers < 2^MAX_BITS -> bytes; `decode_symbols` needs their count.

    With `classes` (one small int per value, known to the decoder beforehand) the ANS backend
    keeps one histogram per class: forward-adaptive context modelling. zstd ignores them."""
    values = np.asarray(values, dtype=np.int64)
    sym = values.copy()
    big = values >= DIRECT
    v = values[big]
    nbits = np.frexp(v.astype(np.float64))[1]  # bit length, exact for integers < 2^53
    low = nbits - 1 - MANTISSA
    sym[big] = DIRECT + (nbits - DIRECT.bit_length()) * (1 << MANTISSA) + ((v >> low) & ((1 << MANTISSA) - 1))
    raw = _pack_low_bits(v, low)
    sym = sym.astype(np.int32)
    if backend == "zstd":
        return blob(zstd(sym.astype(np.uint8).tobytes())) + raw
    import constriction

    classes = np.zeros(len(sym), np.int64) if classes is None else np.asarray(classes, np.int64)
    k = int(classes.max()) + 1 if len(classes) else 1
    groups = [sym[classes == c] for c in range(k)]
    head = bytes([k])
    models = []
    for g in groups:
        counts = np.bincount(g, minlength=1).astype("<u4")
        head += struct.pack("<H", len(counts)) + blob(zstd(counts.tobytes()))
        models.append(_categorical(counts.astype(np.float64)) if len(g) else None)
    coder = constriction.stream.stack.AnsCoder()
    for g, model in zip(reversed(groups), reversed(models)):  # a stack: the first class decodes first
        if len(g):
            coder.encode_reverse(g, model)
    return head + blob(coder.get_compressed().astype("<u4").tobytes()) + raw


def decode_symbols(reader: Reader, count: int, backend: str, classes: np.ndarray | None = None) -> np.ndarray:
    if backend == "zstd":
        sym = np.frombuffer(unzstd(reader.blob(), count), dtype=np.uint8).astype(np.int64)
        if len(sym) and sym.max() >= ALPHABET:
            raise CodecError("symbol outside the alphabet")
    else:
        import constriction

        classes = np.zeros(count, np.int64) if classes is None else classes
        k = reader.take(1)[0]
        if k < 1 or (len(classes) and classes.max() >= k):
            raise CodecError(f"{k} symbol classes")
        hists = []
        for c in range(k):
            size = struct.unpack("<H", reader.take(2))[0]
            if not 1 <= size <= ALPHABET:
                raise CodecError(f"symbol alphabet of {size}")
            counts = np.frombuffer(unzstd(reader.blob(), 4 * size), dtype="<u4").astype(np.float64)
            if counts.sum() != (classes == c).sum():
                raise CodecError(f"class {c} histogram sums to {counts.sum():.0f}, expected {(classes == c).sum()}")
            hists.append(counts)
        words = reader.blob()
        if len(words) % 4:
            raise CodecError("ANS stream is not whole 32-bit words")
        sym = np.zeros(count, np.int64)
        coder = constriction.stream.stack.AnsCoder(np.frombuffer(words, dtype="<u4").astype(np.uint32))
        for c, counts in enumerate(hists):
            n = int(counts.sum())
            if not n:
                continue
            try:
                got = coder.decode(_categorical(counts), n).astype(np.int64)
            except (ValueError, RuntimeError, AssertionError) as exc:
                raise CodecError(f"corrupt ANS stream: {exc}") from exc
            if got.min() < 0 or got.max() >= len(counts) or (np.bincount(got, minlength=len(counts)) != counts).any():
                raise CodecError("ANS stream does not match its histogram")
            sym[classes == c] = got
    big = sym >= DIRECT
    low = _raw_bits(sym[big])
    rest = _unpack_low_bits(reader, low)
    head = (1 << MANTISSA) | ((sym[big] - DIRECT) & ((1 << MANTISSA) - 1))
    out = sym.copy()
    out[big] = (head << low) | rest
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


def _previous_in_row(rows: np.ndarray, values: np.ndarray, first: np.ndarray) -> np.ndarray:
    """For each valid pixel (row-major order) the value of the previous valid pixel in its row;
    `first` where it starts its row."""
    prev = np.empty_like(values)
    prev[1:] = values[:-1]
    start = np.ones(len(rows), bool)
    start[1:] = rows[1:] != rows[:-1]
    return np.where(start, first, prev)


def _up_fill(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """U[r, c]: the last valid value in column c strictly above row r (0 where none)."""
    h = image.shape[0]
    last = np.maximum.accumulate(np.where(mask, np.arange(h)[:, None], -1), axis=0)
    filled = np.where(last >= 0, np.take_along_axis(image, np.maximum(last, 0), axis=0), 0)
    up = np.zeros_like(image)
    up[1:] = filled[:-1]
    return up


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
        rows, cols = np.nonzero(mask)
        nb = -(-w // BLOCK)
        bounds = np.zeros(h + 1, np.int64)
        np.cumsum(mask.sum(axis=1), out=bounds[1:])
        return cls(rows, cols, rows * nb + cols // BLOCK, bounds, h * nb)


def _residuals(image: np.ndarray, mask: np.ndarray, lay: _Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-block predictor and activity class (blocks,) and each valid pixel's residual."""
    rows, blk, nblk = lay.rows, lay.blk, lay.blocks
    vals = image[mask]
    up = _up_fill(image, mask)[mask]
    left = vals - _previous_in_row(rows, vals, up)
    vert = vals - up
    planar = vert - _previous_in_row(rows, vert, np.zeros_like(vert))
    cands = np.stack([left, vert, planar])  # indexed by LEFT, UP, PLANAR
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
    """Inverse of `_residuals`: the valid pixels' values, row-major. Per row, a segmented
    cumulative sum: UP pixels and the row's first pixel restart the chain at U + d, LEFT adds d
    to the previous pixel, PLANAR adds d and the step of U between the two columns. Everything
    that does not depend on the row above is computed once, outside the row loop."""
    h, w = mask.shape
    n = len(resid)
    m = modes[lay.blk]
    reset = m == UP
    starts = lay.bounds[:-1][lay.bounds[:-1] < lay.bounds[1:]]
    reset[starts] = True
    planar = (m == PLANAR) & ~reset
    idx = np.arange(n)
    last = np.maximum.accumulate(np.where(reset, idx, 0))
    chain = np.cumsum(np.where(reset, 0, resid))
    base = resid[last] + chain - chain[last]  # the d part of every pixel's chain
    row_has_planar = np.bincount(lay.rows[planar], minlength=h) > 0
    out = np.empty(n, np.int64)
    col_last = np.zeros(w, np.int64)
    inc = np.zeros(n, np.int64)
    for r in range(h):
        a, b = int(lay.bounds[r]), int(lay.bounds[r + 1])
        if a == b:
            continue
        c = lay.cols[a:b]
        up = col_last[c]
        x = out[a:b]
        lr = last[a:b] - a
        if row_has_planar[r]:
            seg = inc[a:b]
            np.subtract(up[1:], up[:-1], out=seg[1:])
            seg *= planar[a:b]
            cs = np.cumsum(seg)
            np.add((up - cs)[lr], cs, out=x)
            x += base[a:b]
        else:  # LEFT / UP only: the chains start from U and add d
            np.add(up[lr], base[a:b], out=x)
        col_last[c] = x
    return out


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

    def encode(self, frame: Frame, prof: Profile, spec: LidarSpec | None, header: Header) -> tuple[bytes, np.ndarray]:
        if spec is None or not header.flags & FLAG_ORGANISED:
            raise InputError("frame", frame.seq, "rangeimage needs an organised frame: ring, column and a sensor preset")
        step = prof.step(spec)
        if spec.max_range / step >= MAX_STEPS:
            raise InputError("step", step, f"too fine for {spec.max_range} m in {MAX_STEPS} steps")
        header.step = step
        h, w = spec.beams, spec.horizontal_samples
        pixel = np.asarray(frame.ring, np.int64) * w + np.asarray(frame.column, np.int64)
        order = np.arange(len(pixel)) if (np.diff(pixel) > 0).all() else np.argsort(pixel, kind="stable")
        pixel = pixel[order]
        if len(pixel) > 1 and (np.diff(pixel) == 0).any():
            raise InputError("ring/column", "duplicate", "an organised frame has at most one return per pixel")
        pts = frame.points[order].astype(np.float64)
        dirs = unit_rays(spec)[pixel]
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
                + encode_symbols(_zigzag(resid), self.backend, classes[lay.blk]))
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
        zz = decode_symbols(reader, header.count, backend, classes[lay.blk].astype(np.int64))
        steps = _reconstruct(modes, mask, lay, _unzigzag(zz))
        if len(steps) and (steps.min() < 0 or steps.max() >= MAX_STEPS):
            raise CodecError("decoded range out of bounds")
        pixel = np.flatnonzero(mask)
        return DecodedFrame(ray_points(spec, pixel, steps, header.step), (pixel // w).astype(np.int32),
                            (pixel % w).astype(np.int32), None, "rangeimage" if backend == "ans" else "rangeimage-zstd", "",
                            header.step, header.sensor)


class RangeImageZstd(RangeImageCodec):
    """The same codec with zstd as its entropy coder (reads back with `decode` like the other)."""

    name = "rangeimage-zstd"

    def __init__(self):
        super().__init__("zstd")
