"""Compression: round trips of every codec and profile on simulated frames, the header, the
viewpoint filter, and bad bytes (CodecError, with a hypothesis fuzz over random and mutated data)."""

from __future__ import annotations

import math
import struct
import time
import zlib
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aerotraj.compress import PROFILES, CodecError, ViewpointFilter, codec_names, decode, encode, max_error, viewpoint_filter
from aerotraj.compress import codec as codec_mod
from aerotraj.eval.bench_compress import facade_frames, point_errors
from aerotraj.compress.rangeimage import ray_points
from aerotraj.errors import InputError
from aerotraj.frame import Frame
from aerotraj.lidar import preset

SPEC = preset("ouster-os1-64")


@pytest.fixture(scope="module")
def frame() -> Frame:
    return facade_frames(1)[0]


@pytest.fixture(scope="module")
def small(frame) -> Frame:
    """A few hundred returns of the facade frame: small payloads for the fuzz."""
    keep = (frame.ring >= 30) & (frame.ring < 34) & (frame.column < 200)
    return _subset(frame, keep)


def _subset(f: Frame, keep) -> Frame:
    return replace(f, points=f.points[keep], ring=f.ring[keep], column=f.column[keep], intensity=f.intensity[keep])


@pytest.mark.parametrize("codec", codec_names())
@pytest.mark.parametrize("profile", list(PROFILES))
def test_round_trip_within_stated_error(frame, codec, profile):
    data = encode(frame, profile, codec)
    out = decode(data)
    assert len(out) == len(frame) and out.points.dtype == np.float32
    err = point_errors(frame, out)
    assert err.max() <= max_error(codec, profile, SPEC)
    if codec.startswith("rangeimage") or codec == "draco":
        # Quantisation really happens: the error is near its bound, not zero (except lossless).
        assert profile == "lossless" or err.max() > 0.8 * max_error(codec, profile, SPEC) / (math.sqrt(3) if codec == "draco" else 1)
    assert out.profile == profile
    if out.ring is not None:
        w = SPEC.horizontal_samples
        assert np.array_equal(np.sort(out.ring.astype(int) * w + out.column), np.sort(frame.ring.astype(int) * w + frame.column))


@pytest.mark.parametrize("codec", ["rangeimage", "rangeimage-zstd"])
def test_lossless_is_bit_exact(frame, codec):
    out = decode(encode(frame, "lossless", codec))
    order = np.argsort(frame.ring.astype(int) * SPEC.horizontal_samples + frame.column)
    assert np.array_equal(out.points, frame.points[order])  # the simulator's points are 1 mm quantised


def test_shuffled_input_and_intensity(frame):
    perm = np.random.default_rng(1).permutation(len(frame))
    shuffled = replace(frame, points=frame.points[perm], ring=frame.ring[perm], column=frame.column[perm], intensity=frame.intensity[perm])
    out = decode(encode(shuffled, "high", "rangeimage", intensity=True))
    w = SPEC.horizontal_samples
    src = np.argsort(shuffled.ring.astype(int) * w + shuffled.column)
    assert np.array_equal(out.intensity, shuffled.intensity[src])  # intensity follows its point, exactly
    assert point_errors(shuffled, out).max() <= max_error("rangeimage", "high", SPEC)


def test_rates_order_and_beat_baselines(frame):
    size = {(c, p): len(encode(frame, p, c)) for c in ("rangeimage", "draco", "zstd-float") for p in ("lossless", "high")}
    assert size["rangeimage", "high"] < size["rangeimage", "lossless"] < size["zstd-float", "lossless"] / 5
    assert 2 * size["rangeimage", "high"] < size["draco", "high"]
    assert size["rangeimage", "high"] * 8 * SPEC.rate_hz / 1e6 < 1.27


def test_empty_and_unorganised_frames(frame):
    empty = Frame(seq=0, t=0.0, points=np.zeros((0, 3)), ring=np.zeros(0, int), column=np.zeros(0, int), sensor=SPEC.name)
    for codec in codec_names():
        assert len(decode(encode(empty, "medium", codec))) == 0
    loose = Frame(seq=0, t=0.0, points=frame.points[:500])
    out = decode(encode(loose, "medium", "draco"))
    assert len(out) == 500 and point_errors(loose, out).max() <= max_error("draco", "medium")
    with pytest.raises(InputError, match="intensity"):
        encode(frame, "medium", "draco", intensity=True)
    assert np.array_equal(decode(encode(loose, "high", "zstd-float")).points, loose.points)
    with pytest.raises(InputError, match="organised"):
        encode(loose, "high", "rangeimage")


def test_bad_frames_raise_input_error(frame):
    off_ray = replace(frame, points=frame.points + np.float32([0, 0, 0.01]))
    with pytest.raises(InputError, match="off their rays"):
        encode(off_ray, "high")
    dup = _subset(frame, np.arange(len(frame)) < 10)
    dup = replace(dup, ring=np.zeros(10, int), column=np.zeros(10, int))
    with pytest.raises(InputError):
        encode(dup, "high")
    with pytest.raises(InputError, match="profile"):
        encode(frame, "ultra")
    with pytest.raises(InputError, match="codec"):
        encode(frame, "high", "gzip")


def test_header_fields(frame):
    data = encode(frame, "high", "rangeimage")
    magic, version, codec_id, profile_id, flags, count, step, beams, cols, gcrc, nlen = codec_mod._FIXED.unpack_from(data)
    assert (magic, version, codec_id, profile_id) == (b"ATPC", 2, 2, PROFILES["high"].profile_id)
    assert flags == codec_mod.FLAG_ORGANISED and count == len(frame)
    assert step == PROFILES["high"].range_step and (beams, cols) == (64, 1024)
    assert gcrc == codec_mod.geometry_checksum(SPEC) and data[codec_mod._FIXED.size : codec_mod._FIXED.size + nlen] == SPEC.name.encode()
    assert codec_mod._FIXED.unpack_from(encode(frame, "lossless", "rangeimage"))[6] == SPEC.range_resolution


# ------------------------------------------------------------------------------------------------
# Viewpoint filter.


def _frame_from_ranges(rng_m: np.ndarray, mount=None) -> Frame:
    """An organised OS1-64 frame with the given range (metres) on every pixel (NaN = no return)."""
    flat = rng_m.ravel()
    pix = np.flatnonzero(np.isfinite(flat))
    steps = np.rint(flat[pix] / SPEC.range_resolution).astype(np.int64)
    return Frame(seq=0, t=0.0, points=ray_points(SPEC, pix, steps, SPEC.range_resolution), ring=pix // 1024, column=pix % 1024,
                 sensor=SPEC.name, mount=np.eye(4) if mount is None else mount)


def test_filter_keeps_ordinary_returns():
    f = _frame_from_ranges(np.full((64, 1024), 20.0))
    out, rep = viewpoint_filter(f)
    assert rep.kept == rep.total == len(out) == 65536 and rep.fraction_kept == 1.0


def test_filter_sky_beams_use_the_attitude():
    f = _frame_from_ranges(np.full((64, 1024), 20.0))
    # Spin axis horizontal (sensor x up): the sweep is a vertical circle, half of it above the horizon.
    tilt = np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])  # world <- sensor: sensor x -> world z
    out, rep = viewpoint_filter(f, ViewpointFilter(sky_elevation=math.radians(30)), world_from_sensor=tilt)
    elev = np.arcsin(np.clip((SPEC.ray_directions().reshape(-1, 3) @ tilt.T)[:, 2], -1, 1))
    assert rep.dropped["sky"] == int((elev > math.radians(30)).sum()) > 10000
    world_z = (out.points @ tilt.T)[:, 2] / np.linalg.norm(out.points, axis=1)
    assert world_z.max() <= math.sin(math.radians(30)) + 1e-6
    # The same tilt given as the frame's mount (level body) drops the same beams.
    mounted = replace(f, mount=np.block([[tilt, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    assert viewpoint_filter(mounted)[1].dropped["sky"] == rep.dropped["sky"]


def test_filter_zero_beyond_and_body():
    r = np.full((64, 1024), 20.0)
    r[0, :10] = 0.0  # zero returns
    r[1, :20] = 0.1  # closer than min_range 0.3
    r[2, :30] = 80.0  # beyond a 60 m limit
    r[3, :40] = 0.5  # inside the default body box (0.5 m: ring 3 points down 21 deg, so |z| = 0.18)
    f = _frame_from_ranges(r)
    f.points[:10] = 0.0
    out, rep = viewpoint_filter(f, ViewpointFilter(max_range=60.0))
    assert rep.dropped == {"zero": 30, "beyond": 30, "body": 40, "sky": 0}
    assert rep.kept == 65536 - 100 and np.linalg.norm(out.points, axis=1).min() > 19.9
    # The body box lives in the body frame: raise the sensor 1 m on its mount and the box misses.
    lifted = np.eye(4)
    lifted[2, 3] = 1.0
    assert viewpoint_filter(replace(f, mount=lifted), ViewpointFilter(max_range=60.0))[1].dropped["body"] == 0


def test_filtered_frame_round_trips(frame):
    out, rep = viewpoint_filter(frame, ViewpointFilter(max_range=30.0))
    assert 0 < rep.kept < rep.total
    dec = decode(encode(out, "medium"))
    assert len(dec) == rep.kept and point_errors(out, dec).max() <= max_error("rangeimage", "medium", SPEC)


# ------------------------------------------------------------------------------------------------
# Bad bytes.


def _resign(data: bytes) -> bytes:
    """Recompute the crc (over header and body; version 1: the body), so that a mutation reaches
    the codec's own parsing."""
    nlen = data[codec_mod._FIXED.size - 1]
    pos = codec_mod._FIXED.size + nlen
    body = data[pos + 8 :]
    head = data[:pos] + struct.pack("<I", len(body))
    return head + struct.pack("<I", zlib.crc32(body) if data[4] == 1 else zlib.crc32(body, zlib.crc32(head))) + body


def _patch(data: bytes, fmt: str, offset: int, value) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


@pytest.fixture(scope="module")
def payloads(small):
    """Every codec's payload of the small frame, its points at their columns' times (a rolling
    sweep's), so that the bad-bytes tests and the fuzz reach the time channel too."""
    timed = replace(small, point_time=SPEC.column_times()[small.column])
    return {c: encode(timed, "medium", c, intensity=c != "draco") for c in codec_names()}


def test_truncated_and_corrupted(payloads):
    for data in payloads.values():
        for n in (0, 3, 10, 30, len(data) // 2, len(data) - 1):
            with pytest.raises(CodecError):
                decode(data[:n])
        flipped = bytearray(data)
        flipped[len(data) // 2] ^= 0x40
        with pytest.raises(CodecError, match="checksum"):
            decode(bytes(flipped))
        with pytest.raises(CodecError):
            decode(data + b"\0")


def test_future_version_absurd_sizes_and_sensor(payloads):
    data = payloads["rangeimage"]
    with pytest.raises(CodecError, match="version 3"):
        decode(_patch(data, "<B", 4, 3))
    t0 = time.perf_counter()
    with pytest.raises(CodecError, match="point count"):
        decode(_patch(data, "<I", 8, 0xFFFFFFFF))
    with pytest.raises(CodecError):
        decode(_patch(data, "<I", 8, 1_000_000))  # plausible count, wrong for the body
    with pytest.raises(CodecError, match="pixels"):
        decode(_patch(_patch(data, "<H", 20, 0xFFFF), "<H", 22, 0xFFFF))
    with pytest.raises(CodecError, match="geometry"):
        decode(_resign(_patch(data, "<I", 24, 12345)))
    with pytest.raises(CodecError, match="step"):
        decode(_patch(data, "<d", 12, float("nan")))
    assert time.perf_counter() - t0 < 1.0
    with pytest.raises(CodecError):
        decode("not bytes")


def test_crc_covers_the_header(payloads):
    """A changed header field (here the quantisation step, which scales every range) is caught by
    the checksum; a version 1 payload (crc over the body only, as old session logs hold) still
    decodes to the same points."""
    data = payloads["rangeimage"]
    step = struct.unpack_from("<d", data, 12)[0]
    with pytest.raises(CodecError, match="checksum"):
        decode(_patch(data, "<d", 12, step * 1.5))
    v1 = _resign(_patch(data, "<B", 4, 1))
    np.testing.assert_array_equal(decode(v1).points, decode(data).points)
    with pytest.raises(CodecError, match="checksum"):  # a flipped version byte does not slip through
        decode(_patch(data, "<B", 4, 1))


def test_zstd_float_ring_column_bounds(small):
    """zstd-float's ring/column index the sensor's image: out of range is a CodecError."""
    data = encode(small, "medium", "zstd-float")
    header, body = codec_mod.Header.unpack(data)
    reader = codec_mod.Reader(body)
    points = bytes(reader.blob())
    rc = np.frombuffer(codec_mod.unzstd(reader.blob(), 4 * header.count), dtype="<u2").reshape(2, -1).copy()
    rc[0, 0] = header.beams  # one ring past the last beam
    bad = header.pack(codec_mod.blob(points) + codec_mod.blob(codec_mod.zstd(rc.tobytes())))
    with pytest.raises(CodecError, match="ring/column"):
        decode(bad)


def test_draco_declared_sizes_checked_before_decoding(payloads, small):
    """A Draco body declaring 2^31 points once made DracoPy allocate 25 GB (CI was OOM-killed).
    Both layouts: kd-tree (no point times) and sequential (with times, in order)."""
    for data, coder in ((encode(small, "medium", "draco"), "kd-tree"), (payloads["draco"], "sequential")):
        start = data.index(b"DRACO")
        for offset, fmt, value, match in [(11, "<i", 0x7F001388, "declares"), (7, "<B", 1, coder),
                                          (9, "<H", 0x8000, "metadata"), (19, "<B", 0xFF, "layout")]:
            bad = _resign(_patch(data, fmt, start + offset, value))
            with pytest.raises(CodecError, match=match):
                decode(bad)


@settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=4096))
def test_fuzz_random_bytes(data):
    with pytest.raises(CodecError):
        decode(data)
    with pytest.raises(CodecError):
        decode(b"ATPC\x01" + data)


_MUTATIONS = dict(
    codec=st.sampled_from(["rangeimage", "rangeimage-zstd", "draco", "zstd-float"]),
    edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=4),
    resign=st.booleans(), cut=st.floats(0, 1),
)


def _decode_mutated(payloads, codec, edits, resign, cut):
    data = bytearray(payloads[codec])
    for where, value in edits:
        data[int(where * len(data))] = value
    data = bytes(data[: max(1, int(len(data) * (0.9 + 0.1 * cut)))]) if cut < 0.3 else bytes(data)
    if resign and len(data) > codec_mod._FIXED.size + data[codec_mod._FIXED.size - 1] + 8:
        data = _resign(data)
    try:
        out = decode(data)
    except CodecError:
        return
    # A mutation that still decodes (e.g. inside a coded value) yields a well-formed frame.
    assert out.points.shape == (codec_mod._FIXED.unpack_from(data)[5], 3) and np.isfinite(out.points).all()
    assert out.point_time is None or (out.point_time.shape == (len(out),) and (np.abs(out.point_time) <= 0.3).all())


@settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(**_MUTATIONS)
def test_fuzz_mutated_payloads(payloads, codec, edits, resign, cut):
    _decode_mutated(payloads, codec, edits, resign, cut)


@pytest.mark.slow
@settings(max_examples=4000, deadline=2000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(**_MUTATIONS)
def test_fuzz_mutated_payloads_long(payloads, codec, edits, resign, cut):
    _decode_mutated(payloads, codec, edits, resign, cut)
