"""`aerotraj bench compress`: rate, error and speed of every codec and profile, next to the goals.

Frames (`flight_frames`): simulated OS1-64 sweeps (aerotraj.sim: Embree ray casting, 1.5 cm
Gaussian range noise, 1 mm range quantisation, 1 % dropout) of the textured "small-rect" scene
(50 x 50 x 20 m building with facade detail, terrain, trees), flown by `standin_plan` 20 m from
the facades at mid-height, spin axis vertical, 1 m/s, 10 Hz; consecutive frames from a third of
the way round. The sweeps roll (each point at its column's firing time, `Frame.point_time`), and
every payload carries those times; `point_time_bytes_per_frame` is what they cost (the payload with
them less the payload without). Each frame goes through the viewpoint filter first. Errors are
point errors in metres against the filtered input points; times are per frame on one core (best of
3 runs, median over frames). `facade_frames` is a faster stand-in for tests: a plain box building and a balcony.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import replace

import numpy as np

from aerotraj.defaults import DEFAULT_DISTANCE, DEFAULT_LIDAR
from aerotraj.frame import Frame
from aerotraj.lidar import preset
from aerotraj.world.mesh import FACADE_DETAIL, ROOF, TERRAIN, WALL, SceneMesh

GOALS = {
    "high_mbps": 1.27, "high_rms_m": 0.01, "low_mbps": 3.8, "low_rms_m": 0.002,
    "encode_ms": 5.0, "decode_ms": 3.0, "draco_over_rangeimage_at_same_rms": 2.0,
}
PAPER_MBPS = {"viewpoint": 42.7, "lossless": 7.86, "low": 3.80, "medium": 2.50, "high": 1.27}
CODECS = ("rangeimage", "rangeimage-zstd", "draco", "zstd-float")


def _box(lo, hi, label: int) -> SceneMesh:
    """An axis-aligned box as 12 outward triangles."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return SceneMesh(v, tris, [label] * len(tris))


def facade_scene() -> SceneMesh:
    """Ground, a 50 x 50 x 20 m building (facade at x = 0) and a 10 m balcony on that facade."""
    ground = SceneMesh([[-150, -150, 0], [150, -150, 0], [150, 150, 0], [-150, 150, 0]], [[0, 1, 2], [0, 2, 3]], [TERRAIN] * 2)
    walls = _box((0, 0, 0), (50, 50, 20), WALL)
    roof = _box((0, 0, 19.9), (50, 50, 20), ROOF)
    balcony = _box((-1.5, 20, 8), (0, 30, 9), FACADE_DETAIL)
    return SceneMesh.concatenate([ground, walls, roof, balcony])


def facade_frames(n: int = 10, distance: float = DEFAULT_DISTANCE, height: float = 10.0, seed: int = 0,
                  sensor: str = DEFAULT_LIDAR) -> list[Frame]:
    """`n` simulated sweeps flown along the facade at `distance`, 1 m/s, the sensor's rate."""
    from aerotraj.sim.raycast import Raycaster

    spec = preset(sensor)
    caster = Raycaster(facade_scene(), nthreads=1)
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        pose = np.eye(4)
        pose[:3, 3] = (-distance, 15.0 + k / spec.rate_hz, height)
        scan = caster.scan(pose, spec, rng)
        frames.append(Frame(seq=k, t=k / spec.rate_hz, points=scan.points, ring=scan.ring.astype(np.int32),
                            column=scan.column.astype(np.int32), intensity=scan.intensity, pose_true=pose, sensor=sensor))
    return frames


def flight_frames(n: int = 10, distance: float = DEFAULT_DISTANCE, seed: int = 0, sensor: str = DEFAULT_LIDAR) -> list[Frame]:
    """`n` consecutive frames of a simulated flight `distance` from the small-rect scene's facades."""
    from aerotraj.sim.flight import fly, standin_plan
    from aerotraj.world.presets import scene_preset

    scene = scene_preset("small-rect")
    flight = fly(scene, standin_plan(scene, distance=distance), preset(sensor), seed=seed)
    start = len(flight) // 3
    return [flight.simulate(k)[0] for k in range(start, start + n)]


def point_errors(frame: Frame, decoded) -> np.ndarray:
    """Distance of each decoded point to its source point: matched by pixel when the decoded
    frame is organised, by position in the list otherwise, and for Draco (which reorders points)
    from each source point to the nearest decoded point (MPEG's D1, a lower bound)."""
    src = frame.points
    if decoded.codec == "draco":
        from scipy.spatial import cKDTree

        return cKDTree(decoded.points.astype(np.float64)).query(src.astype(np.float64))[0] if len(src) else np.zeros(0)
    if decoded.ring is not None and frame.ring is not None:
        w = preset(frame.sensor).horizontal_samples
        src = src[np.argsort(np.asarray(frame.ring, np.int64) * w + frame.column, kind="stable")]
        dec_order = np.argsort(decoded.ring.astype(np.int64) * w + decoded.column, kind="stable")
        decoded_pts = decoded.points[dec_order]
    else:
        decoded_pts = decoded.points
    return np.linalg.norm(decoded_pts.astype(np.float64) - src.astype(np.float64), axis=1)


def _timed(fn, *args, repeat: int = 3):
    """Best of `repeat` in CPU time of the calling thread: the codecs are single-threaded, and
    thread CPU time is what one core spends, even when other processes share the machine (and
    without the spin time of idle BLAS helper threads that process time would add)."""
    best = math.inf
    for _ in range(repeat):
        t0 = time.thread_time()
        out = fn(*args)
        best = min(best, time.thread_time() - t0)
    return out, best


def measure(frames: list[Frame], codec: str, profile_name: str) -> dict:
    from aerotraj.compress.codec import decode, encode, max_error

    spec = preset(frames[0].sensor)
    sizes, enc_t, dec_t, errs, time_bytes = [], [], [], [], []
    for f in frames:
        data, te = _timed(encode, f, profile_name, codec)
        dec, td = _timed(decode, data)
        sizes.append(len(data))
        if f.point_time is not None:
            time_bytes.append(len(data) - len(encode(replace(f, point_time=None), profile_name, codec)))
        enc_t.append(te)
        dec_t.append(td)
        errs.append(point_errors(f, dec))
    e = np.concatenate(errs)
    points = sum(len(f) for f in frames)
    mean_bytes = float(np.mean(sizes))
    return {
        "codec": codec, "profile": profile_name,
        "bits_per_point": 8 * sum(sizes) / points,
        "mbps_at_rate": mean_bytes * 8 * spec.rate_hz / 1e6,
        "bytes_per_frame": mean_bytes,
        "point_time_bytes_per_frame": float(np.mean(time_bytes)) if time_bytes else 0.0,
        "encode_ms": 1e3 * float(np.median(enc_t)), "decode_ms": 1e3 * float(np.median(dec_t)),
        "rms_error_m": float(np.sqrt(np.mean(e**2))), "max_error_m": float(e.max()),
        "stated_max_error_m": max_error(codec, profile_name, spec),
    }


def _reference_ms() -> float:
    """CPU ms of a fixed NumPy workload (cumsum of 1 M int64) on this core, to scale the times by:
    on a shared or throttled machine everything, this included, runs several times slower."""
    a = np.arange(1_000_000)
    return 1e3 * min(_timed(np.cumsum, a)[1] for _ in range(3))


def run(n_frames: int = 10, cut_range: float = 80.0) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from aerotraj.compress.codec import PROFILES
    from aerotraj.compress.filter import ViewpointFilter, viewpoint_filter

    spec = preset("ouster-os1-64")
    raw = flight_frames(n_frames, sensor=spec.name)
    filtered = [viewpoint_filter(f) for f in raw]
    frames = [f for f, _ in filtered]
    kept = sum(r.kept for _, r in filtered) / max(1, sum(r.total for _, r in filtered))
    results = [measure(frames, c, p) for c in CODECS for p in (PROFILES if c != "zstd-float" else ["lossless"])]
    by = {(r["codec"], r["profile"]): r for r in results}
    ri = lambda p: by[("rangeimage", p)]  # noqa: E731
    high = [r for r in results if r["codec"] == "rangeimage" and r["rms_error_m"] <= GOALS["high_rms_m"]]
    low = [r for r in results if r["codec"] == "rangeimage" and r["rms_error_m"] <= GOALS["low_rms_m"]]
    uncompressed_mbps = spec.points_per_frame * 16 * 8 * spec.rate_hz / 1e6  # xyz + intensity float32 per pixel
    goals = {
        "lowest_mbps_at_rms_le_1cm": min(r["mbps_at_rate"] for r in high), "goal_high_mbps": GOALS["high_mbps"],
        "lowest_mbps_at_rms_le_2mm": min(r["mbps_at_rate"] for r in low), "goal_low_mbps": GOALS["low_mbps"],
        "max_encode_ms_rangeimage": max(ri(p)["encode_ms"] for p in PROFILES), "goal_encode_ms": GOALS["encode_ms"],
        "max_decode_ms_rangeimage": max(ri(p)["decode_ms"] for p in PROFILES), "goal_decode_ms": GOALS["decode_ms"],
        "draco_over_rangeimage_bytes": {p: by[("draco", p)]["bytes_per_frame"] / ri(p)["bytes_per_frame"] for p in PROFILES},
        "rms_rangeimage_vs_draco_m": {p: [ri(p)["rms_error_m"], by[("draco", p)]["rms_error_m"]] for p in PROFILES},
        "goal_draco_over_rangeimage": GOALS["draco_over_rangeimage_at_same_rms"],
        "ans_over_zstd_saving": {p: 1 - ri(p)["bytes_per_frame"] / by[("rangeimage-zstd", p)]["bytes_per_frame"] for p in PROFILES},
    }
    goals["met"] = {
        "high": goals["lowest_mbps_at_rms_le_1cm"] <= GOALS["high_mbps"],
        "low": goals["lowest_mbps_at_rms_le_2mm"] <= GOALS["low_mbps"],
        "encode": goals["max_encode_ms_rangeimage"] <= GOALS["encode_ms"],
        "decode": goals["max_decode_ms_rangeimage"] <= GOALS["decode_ms"],
        "vs_draco": min(goals["draco_over_rangeimage_bytes"].values()) >= GOALS["draco_over_rangeimage_at_same_rms"],
        "errors_within_stated_max": all(r["max_error_m"] <= r["stated_max_error_m"] for r in results),
    }
    # The same frames with the filter's range cut at `cut_range`: far terrain and trees are what
    # costs most bits, and nothing beyond it helps a model of a facade 20 m away.
    cut = [viewpoint_filter(f, ViewpointFilter(max_range=cut_range)) for f in raw]
    cut_results = [measure([f for f, _ in cut], "rangeimage", p) for p in PROFILES]
    return {
        "frames": n_frames, "sensor": spec.name, "distance_m": 20.0,
        "reference_cumsum_1M_int64_ms": _reference_ms(),
        "points_per_frame": sum(len(f) for f in frames) / n_frames,
        "viewpoint_filter": {"fraction_kept": kept, "fraction_of_sensor_image": float(np.mean([r.fraction_of_sensor for _, r in filtered])),
                             "dropped": {k: sum(r.dropped[k] for _, r in filtered) for k in filtered[0][1].dropped}},
        "unfiltered_sensor_mbps": uncompressed_mbps,
        "paper_mbps": PAPER_MBPS,
        "results": results,
        "goals": goals,
        "with_range_cut": {"max_range_m": cut_range,
                           "fraction_kept": sum(r.kept for _, r in cut) / max(1, sum(r.total for _, r in cut)),
                           "results": cut_results},
    }
