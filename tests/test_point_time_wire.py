"""Per-point times (`Frame.point_time`) from the drone's codecs through the wire to the cloud's
pipeline: bit-exact round trips of every codec and profile on simulated rolling sweeps and on
frames whose times differ within a column, the time channel's bounds and corruption
(CodecError), the viewpoint filter, and the real loopback service."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from aerotraj.cloud.pipeline import ReconstructionPipeline
from aerotraj.compress import PROFILES, CodecError, codec_names, decode, encode, max_error, viewpoint_filter, viewpoint_mask
from aerotraj.compress import codec as codec_mod
from aerotraj.compress.filter import ViewpointFilter
from aerotraj.compress.times import MAX_OFFSET_NS, encode_times
from aerotraj.errors import InputError
from aerotraj.lidar import preset

SPEC = preset("ouster-os1-64")
W = SPEC.horizontal_samples


@pytest.fixture(scope="module")
def flight():
    """The first frames of a simulated flight: rolling sweeps, each point at its column's time."""
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.world.presets import scene_preset

    world = scene_preset("small-rect")
    return list(fly(world, standin_plan(world), SPEC, config=SimConfig(duration=0.3, nthreads=1)).frames())


@pytest.fixture(scope="module")
def rolling(flight):
    return flight[1]


@pytest.fixture(scope="module")
def staggered(rolling):
    """Times that differ within a column (beams fired one after another, 2.304 us apart, as a
    Velodyne's are), points in no particular order: the per-point layout and the codecs' reordering."""
    ns = np.rint(rolling.point_time * 1e9).astype(np.int64) + np.asarray(rolling.ring, np.int64) * 2304
    f = replace(rolling, point_time=ns / 1e9)
    f.subset(np.random.default_rng(3).permutation(len(f)))
    return f


def _in_decoded_order(frame, out) -> np.ndarray:
    """The frame's times in the order the decoder gives its points: matched by pixel when it
    gives ring / column, else the frame's own order."""
    if out.ring is None:
        return frame.point_time
    src = np.asarray(frame.ring, np.int64) * W + frame.column
    dec = out.ring.astype(np.int64) * W + out.column
    a, b = np.argsort(src), np.argsort(dec)
    assert np.array_equal(src[a], dec[b])
    expected = np.empty(len(dec))
    expected[b] = frame.point_time[a]
    return expected


@pytest.mark.parametrize("kind", ["rolling", "staggered"])
@pytest.mark.parametrize("codec", codec_names())
@pytest.mark.parametrize("profile", list(PROFILES))
def test_every_codec_keeps_times_bit_exact(request, kind, codec, profile):
    frame = request.getfixturevalue(kind)
    out = decode(encode(frame, profile, codec))
    assert out.point_time.dtype == np.float64
    assert np.array_equal(out.point_time, _in_decoded_order(frame, out))  # whole ns: bit for bit
    if out.ring is None:  # Draco and zstd-float without ring / column: the times follow their points
        err = np.linalg.norm(out.points.astype(np.float64) - frame.points, axis=1)
        assert err.max() <= max_error(codec, profile, SPEC)


def test_column_times_nearly_free_in_the_range_image(rolling, staggered):
    """A rolling sweep's times cost the range-image codec one time per column; times that differ
    within a column fall back to one per point, still exact."""
    extra = {k: len(encode(f, "high")) - len(encode(replace(f, point_time=None), "high")) for k, f in
             (("rolling", rolling), ("staggered", staggered))}
    assert 0 < extra["rolling"] < 300
    assert extra["staggered"] > 10 * extra["rolling"]


def test_times_quantised_to_whole_nanoseconds(rolling):
    off = replace(rolling, point_time=rolling.point_time + 0.3e-9)
    out = decode(encode(off, "high", "zstd-float"))
    assert np.array_equal(out.point_time, rolling.point_time)
    late = replace(rolling, point_time=rolling.point_time - 0.1)  # stamped at the sweep's end
    assert np.array_equal(decode(encode(late, "high")).point_time, np.rint(late.point_time * 1e9) / 1e9)


def test_frames_without_times_decode_without(rolling):
    plain = replace(rolling, point_time=None)
    for codec in codec_names():
        data = encode(plain, "medium", codec)
        assert not codec_mod.Header.unpack(data)[0].has_time and decode(data).point_time is None
        assert codec_mod.Header.unpack(encode(rolling, "medium", codec))[0].has_time


def test_bad_times_refused_when_encoding(rolling):
    n = len(rolling)
    for bad, match in [(np.full(n, np.nan), "finite"), (np.full(n, 0.31), "0.3"), (np.zeros(n - 1), "one entry")]:
        with pytest.raises(InputError, match="point_time"):
            encode(replace(rolling, point_time=bad), "high")


def _forged(frame, codec: str, channel: bytes, organised: bool = True) -> bytes:
    """A payload of `frame`'s points (encoded without times) whose header says it has times and
    whose time channel is `channel`, correctly checksummed: it reaches the channel's own parsing."""
    plain = replace(frame, point_time=None) if organised else replace(frame, point_time=None, ring=None, column=None)
    header, body = codec_mod.Header.unpack(encode(plain, "medium", codec))
    header.flags |= codec_mod.FLAG_TIME
    return header.pack(bytes(body) + channel)


def test_corrupt_time_channel_is_a_codec_error(rolling):
    n = len(rolling)
    ns = np.rint(rolling.point_time * 1e9).astype(np.int64)
    good = encode_times(ns, rolling.column, W)
    assert np.array_equal(decode(_forged(rolling, "rangeimage", good)).point_time, rolling.point_time)  # the forgery works
    cases = [
        (encode_times(np.full(n, MAX_OFFSET_NS + 1), None, W), "beyond"),  # out of range, per point
        (encode_times(np.where(rolling.column == 5, -MAX_OFFSET_NS - 1, ns), rolling.column, W), "beyond"),  # per column
        (encode_times(ns[:-1], None, W), "zstd"),  # one time short
        (bytes([7]) + good[1:], "layout"),
        (good[:-3], "truncated"),
        (b"", "truncated"),
    ]
    for codec in ("rangeimage", "zstd-float"):
        for channel, match in cases:
            with pytest.raises(CodecError, match=match):
                decode(_forged(rolling, codec, channel))
    with pytest.raises(CodecError, match="without columns"):  # per-column times, but no columns decoded
        decode(_forged(rolling, "zstd-float", good, organised=False))
    with pytest.raises(CodecError, match="sequential"):  # a reordering Draco stream cannot carry times
        decode(_forged(rolling, "draco", encode_times(ns, None, W)))
    data = bytearray(encode(rolling, "high"))
    data[-1] ^= 1  # the crc covers the channel
    with pytest.raises(CodecError, match="checksum"):
        decode(bytes(data))


def test_viewpoint_filter_keeps_times_in_step(rolling):
    config = ViewpointFilter(max_range=25.0)
    keep, _ = viewpoint_mask(rolling, config)
    out, report = viewpoint_filter(rolling, config)
    assert 0 < report.kept < report.total and len(rolling.point_time) == report.total  # the input is untouched
    assert np.array_equal(out.point_time, rolling.point_time[keep])
    assert np.array_equal(out.point_time, SPEC.column_times()[out.column])  # each time still with its point's column
    assert np.array_equal(decode(encode(out, "high")).point_time, out.point_time)


class TimeProbe(ReconstructionPipeline):
    """The real collection pipeline, saving the times of each frame its frame loop receives
    (`<seq>.npy` in the session folder; none when the frame came without times)."""

    def __init__(self, session_dir: Path, config: dict):
        super().__init__(session_dir, config)
        step = self.loop.step

        def probe(frame, index):
            if frame.point_time is not None:
                np.save(self.dir / f"times.{frame.seq}.npy", frame.point_time)
            return step(frame, index)

        self.loop.step = probe


def test_times_reach_the_cloud_pipeline(running, flight):
    """Frames streamed by the drone side (drone.Streamer, the codec it picks) through the loopback
    service arrive in the session's pipeline with the drone's times, bit for bit."""
    from aerotraj.cloud.client import DroneClient
    from aerotraj.cloud.server import ServiceConfig
    from aerotraj.drone import Streamer

    r = running(ServiceConfig(pipelines={"collection": "test_point_time_wire:TimeProbe"}))
    frames = [flight[0], flight[1], replace(flight[2], point_time=None)]
    client = DroneClient(r.url, "d1", r.add("d1"), "s1").start()
    try:
        assert client.wait_connected(60)
        Streamer(client, "high").stream((f, 0) for f in frames)
        summary = client.finish(len(frames) - 1, timeout=120)
    finally:  # the service first: a client closed first sometimes keeps its stop waiting ~10 s
        r.stop()
        client.close()
    assert "error" not in summary and summary["odometry"]["frames"] == len(frames)
    folder = r.data / "sessions" / "s1"
    for f in frames[:2]:
        assert np.array_equal(np.load(folder / f"times.{f.seq}.npy"), f.point_time)  # the sensor's image order: kept
    assert not (folder / f"times.{frames[2].seq}.npy").exists()
