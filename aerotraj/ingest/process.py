"""A recorded flight processed offline: a ROS bag through the cloud's own pipeline, into a run folder.

    from aerotraj.ingest.process import process_bag
    summary = process_bag("flight.bag", "runs/flight", profile="high", lidar="ouster-os1-64")

Frames from `read_bag` are compressed, wrapped in the wire protocol's frame message and packed /
unpacked exactly as `aerotraj fly` and the mission send them to the service, then fed to
`aerotraj.cloud.pipeline.ReconstructionPipeline` (odometry, drift detection against GPS, model
assembly) in this process, so the model is the one the cloud would build from the same bag.
Each frame keeps its points' times (`read_bag`'s point_time; they travel in the frame message, so
the odometry deskews the sweeps); a cloud without a time field is processed as instantaneous
(said once in the problems), one whose time field holds nonsense stops processing with an
InputError naming the field and the value.
`aerotraj.drone.frame_message_of` is that drone-side step; `aerotraj fly --replay BAG` streams the same messages.

The run folder holds what the pipeline's `finish` writes (model.laz with the mission's CRS,
model.ply, model_xyz.npy, slam_trajectory.npy, drift.json), model.copc.laz when asked, plus trajectory.tum (the SLAM poses in
the TUM format evo reads: t x y z qx qy qz qw), model_top.png (the model from above coloured by
height, with the SLAM trajectory and the GPS fixes) and process.json (the summary: bag, settings,
frames, drift events, every problem met).

The mission frame's origin is the bag's first valid GPS fix unless given. A bag without GPS is
still processed (odometry alone, no drift check, the model in a local frame at the origin) and
says so; damaged parts, unusable clouds and frames the pipeline cannot use are skipped and listed.
Nothing here is new algorithm: it wires rosbags (through aerotraj.ingest.rosbag), the codec, the
protocol and the pipeline; the picture is matplotlib.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from aerotraj.defaults import DEFAULT_DENSITY, DEFAULT_PROFILE
from aerotraj.errors import InputError
from aerotraj.frame import Frame, GpsFix
from aerotraj.ingest.bagfile import Bag, Problems, choose_topic
from aerotraj.ingest.rosbag import gps_fix, read_bag


def bag_frames(path, *, lidar: str | None = None, lidar_topic: str | None = None, gps_topic: str | None = None,
               imu_topic: str | None = None, base_frame: str = "base_link", problems: Problems | None = None) -> Iterator[Frame]:
    """`read_bag`'s frames, with `sensor` cleared where it names no LiDAR preset (the codec looks it up)."""
    from aerotraj.lidar import preset, preset_names

    problems = Problems() if problems is None else problems
    known: dict[str, bool] = {}
    for frame in read_bag(path, lidar_topic, gps_topic, imu_topic, lidar=lidar, base_frame=base_frame, problems=problems):
        if frame.sensor not in known:
            try:
                known[frame.sensor] = bool(preset(frame.sensor))
            except InputError:
                known[frame.sensor] = False
                problems.add(f"LiDAR {frame.sensor!r} is no preset ({', '.join(preset_names())}): frames are sent as "
                             "exact float32 points (give --lidar for the range-image codec)")
        if not known[frame.sensor]:
            frame.sensor = ""
        yield frame


def survey(path, lidar_topic: str | None = None, gps_topic: str | None = None,
           problems: Problems | None = None) -> tuple[int, GpsFix | None]:
    """(number of LiDAR messages the bag lists, its first valid GPS fix or None), reading the GPS
    topic only up to that fix."""
    problems = Problems() if problems is None else problems
    bag = Bag(path, problems)
    try:
        lidar = choose_topic(bag, "lidar", lidar_topic, problems)
        gps = choose_topic(bag, "gps", gps_topic, problems)
        count = bag.topics[lidar].count if lidar is not None else 0
        if gps is None:
            return count, None
        for _, msgtype, log_ns, raw in bag.messages([gps]):
            msg = bag.deserialize(raw, msgtype)
            fix = None if msg is None else gps_fix(msg, log_ns)
            if fix is not None and fix.valid:
                return count, fix
        return count, None
    finally:
        bag.close()


def mission_settings(origin, density: float = DEFAULT_DENSITY, epsg: int | None = None, rerun: str | None = None,
                     recalibrate: bool = True) -> dict:
    """The session's mission settings (aerotraj.cloud.pipeline.PipelineConfig) for a recorded flight."""
    m = {"origin": [float(v) for v in origin], "density": density, "recalibrate": recalibrate, "positioning": "slam"}
    if epsg is not None:
        m["epsg"] = epsg
    if rerun is not None:
        m["rerun"] = rerun
    return m


def resolve_origin(origin, first_fix: GpsFix | None, problems: Problems) -> tuple[float, float, float]:
    """The mission frame's origin: the one given, else the bag's first valid GPS fix (the take-off
    pad); a bag with neither has no place on Earth, so it is refused rather than put somewhere."""
    if origin is not None:
        if len(origin) != 3 or not np.isfinite(origin).all() or not (-90 <= origin[0] <= 90 and -180 <= origin[1] <= 180):
            raise InputError("origin", list(origin), "lat, lon (degrees) and alt (m), finite")
        return tuple(float(v) for v in origin)
    if first_fix is None:
        raise InputError("origin", None, "the bag has no valid GPS fix, so the model cannot be georeferenced: "
                                         "give --origin LAT,LON,ALT (the take-off point)" + (f" ({'; '.join(problems)})" if problems else ""))
    return first_fix.lat, first_fix.lon, first_fix.alt


def process_bag(path, out, *, profile: str = DEFAULT_PROFILE, lidar: str | None = None, lidar_topic: str | None = None,
                gps_topic: str | None = None, imu_topic: str | None = None, base_frame: str = "base_link",
                origin=None, density: float = DEFAULT_DENSITY, epsg: int | None = None, rerun: str | None = None,
                copc: bool = False, progress: Callable[[int, int], None] | None = None) -> dict:
    """Process a bag into the run folder `out`; returns (and writes to process.json) the summary.
    `copc`: the model also as model.copc.laz (the same points, CRS and attributes as model.laz)."""
    from aerotraj.cloud.pipeline import ReconstructionPipeline
    from aerotraj.compress.codec import profile as check_profile
    from aerotraj.viz import check_target

    check_profile(profile)
    problems = Problems()
    total, first_fix = survey(path, lidar_topic, gps_topic, problems)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = mission_settings(resolve_origin(origin, first_fix, problems), density, epsg,
                                None if rerun is None else check_target(rerun),
                                recalibrate=False)  # nobody to call back: drift is detected and its frames left out
    pipeline = ReconstructionPipeline(out, settings)
    t0 = time.perf_counter()
    stream = bag_frames(path, lidar=lidar, lidar_topic=lidar_topic, gps_topic=gps_topic, imu_topic=imu_topic,
                        base_frame=base_frame, problems=problems)
    frames, skipped, errors, fixes = _feed_pipeline(pipeline, stream, profile, total, progress)
    if errors:
        problems.add(f"{skipped} frame(s) skipped by the pipeline; first: {errors[0]}")
    if frames == 0:
        raise InputError("bag", str(path), "no frame could be processed: " + ("; ".join(problems) or "the LiDAR topic is empty"))
    result = pipeline.finish()
    wall = time.perf_counter() - t0
    if copc and "model_laz" in result:
        from aerotraj.model.copc import laz_to_copc

        result["model_copc"] = str(laz_to_copc(result["model_laz"], out / "model.copc.laz"))
    tum = write_tum(out / "trajectory.tum", pipeline.poses)
    picture = plot_top(out / "model_top.png", np.load(result["model_xyz"]), pipeline.poses, list(fixes.values()), pipeline.events)
    summary = {
        "bag": str(path), "profile": profile, "lidar": lidar, "mission": settings,
        "frames": frames, "skipped": skipped, "frames_listed": total, "wall_s": round(wall, 3),
        "ms_per_frame": round(1e3 * wall / frames, 2), "points": result["points"], "events": result["events"],
        "drift_checks": sum(bool(d["segments"]) for d in pipeline.drift_history),  # checks with a verdict on a segment
        "max_segment_rmse_m": max((d["max_segment_rmse"] for d in pipeline.drift_history), default=None),
        "odometry": result["odometry"], "problems": list(problems), "pipeline_errors": errors[:20],
        "pipeline_skipped": result.get("skipped", {}),
        "files": {k: result[k] for k in ("model_laz", "model_copc", "model_ply", "model_xyz", "trajectory", "drift") if k in result}
        | {"trajectory_tum": str(tum), "picture": str(picture)},
    }
    (out / "process.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


def _feed_pipeline(pipeline, stream, profile: str, total: int, progress) -> tuple[int, int, list[str], dict[float, np.ndarray]]:
    """Each frame through the wire protocol into `pipeline`: (frames used, frames skipped, why each
    was skipped, the GPS fixes by time in the mission's ENU frame)."""
    from aerotraj.cloud import protocol
    from aerotraj.drone import frame_message_of

    frames = skipped = 0
    errors: list[str] = []
    fixes: dict[float, np.ndarray] = {}  # for the picture: each fix once, in the mission's ENU frame
    for frame in stream:
        try:
            # Through msgpack and the protocol's checks, as the service receives it.
            got = pipeline.process(protocol.unpack(protocol.pack(frame_message_of(frame, profile))))
            if "skipped" in got:  # input the pipeline leaves out (a time going backwards, ...)
                skipped += 1
                errors.append(f"frame {frame.seq}: {got['skipped']}")
            else:
                frames += 1
        except Exception as exc:  # noqa: BLE001 - as in the service: a frame it cannot use is skipped, listed
            skipped += 1
            errors.append(f"frame {frame.seq}: {type(exc).__name__}: {exc}")
        if frame.gps is not None and frame.gps.valid and frame.gps.t not in fixes:
            fixes[frame.gps.t] = pipeline.frame.to_enu(frame.gps.lat, frame.gps.lon, frame.gps.alt)[0]
        if progress is not None:
            progress(frames + skipped, total)
    return frames, skipped, errors, fixes


def write_tum(path: Path, poses) -> Path:
    """SLAM poses (t, session, 4x4) as TUM rows: t x y z qx qy qz qw."""
    from scipy.spatial.transform import Rotation

    rows = [[t, *p[:3, 3], *Rotation.from_matrix(p[:3, :3]).as_quat()] for t, _, p in poses]
    np.savetxt(path, np.array(rows).reshape(-1, 8), fmt="%.9f")
    return path


def plot_top(path: Path, xyz: np.ndarray, poses, fixes, events=()) -> Path:
    """The model from above coloured by height, the SLAM trajectory and the GPS fixes (ENU)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    if len(xyz):
        pts = xyz[np.linspace(0, len(xyz) - 1, min(len(xyz), 300_000)).astype(np.int64)]
        pts = pts[np.argsort(pts[:, 2])]  # high points drawn last: roofs over the ground
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], s=0.3, cmap="viridis", linewidths=0)
        fig.colorbar(sc, ax=ax, shrink=0.7, label="height (m, ENU)")
    traj = np.array([p[:3, 3] for _, _, p in poses]).reshape(-1, 3)
    ax.plot(traj[:, 0], traj[:, 1], color="tab:orange", lw=1.5, label="SLAM trajectory")
    if len(fixes):
        g = np.asarray(fixes).reshape(-1, 3)
        ax.scatter(g[:, 0], g[:, 1], s=6, color="tab:red", label="GPS fixes")
    for e in events:
        if e["event"] == "excessive_drift":
            k = int(np.searchsorted([t for t, _, _ in poses], e["onset_t"]))
            p = poses[min(k, len(poses) - 1)][2][:3, 3]
            ax.scatter([p[0]], [p[1]], marker="x", s=80, color="red", label=f"drift onset (RMSE {e['rmse']:.1f} m)")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"model from above: {len(xyz)} points, {len(traj)} frames")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
