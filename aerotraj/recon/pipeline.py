"""The online recon pipeline: feed GPS-tagged frames as they stream in, ask for buildings at any time.

    pipe = ReconPipeline(origin=scene.frame)
    for frame in frames: pipe.feed(frame)          # per-frame surface extraction + vote
    result = pipe.result()                         # clusters, boundaries, roofs -> Building list

Frames are placed with the GPS fix for position and the attitude (the true attitude in
simulation, standing in for the IMU's) for rotation: what the drone itself knows. A stitched cloud
that is not drone frames (an airborne LiDAR tile) is cut into overlapping tiles, each fed as one
frame seen from above (`recon_cloud`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from aerotraj.errors import require
from aerotraj.frame import Frame
from aerotraj.geo import DEFAULT_ORIGIN, LocalFrame
from aerotraj.recon.boundary import GridTally, RoofCluster, cluster_roofs, drop_around, ground_height_near, roof_cells
from aerotraj.recon.roof import RoofConfig, RoofEstimate, estimate_roof
from aerotraj.recon.surfaces import FrameSurfaces, SurfaceConfig, extract_surfaces

EMPTY_MESSAGE = "no building found in the area"


@dataclass(frozen=True)
class ReconConfig:
    surfaces: SurfaceConfig = field(default_factory=SurfaceConfig)
    roof: RoofConfig = field(default_factory=RoofConfig)
    vote: float = 0.5  # share of the frames seeing a cell that must call it roof
    min_seen: int = 2  # frames that must have seen a cell before it can vote
    alpha_edge: float = 1.6  # m, alpha-shape edge limit (about three cells)
    boundary_grow: float = 0.0  # m added around the roof cells' alpha shape (see recon.boundary)
    min_hole: float = 40.0  # m²; smaller holes in a roof are clutter (HVAC, skylights), not courtyards
    min_building_area: float = 20.0  # m²
    min_building_height: float = 2.5  # m, eave above ground
    min_drop_share: float = 0.3  # of the ring around a footprint, below half the eave (walls)
    position: str = "gps"  # "gps" (what the drone has) or "true" (simulation truth, for comparison)

    def __post_init__(self):
        require(0 < self.vote <= 1, "vote", self.vote, "must be in (0, 1]")
        require(self.min_seen >= 1, "min_seen", self.min_seen, "must be >= 1")
        require(self.alpha_edge > self.surfaces.voxel, "alpha_edge", self.alpha_edge, f"must exceed the cell size {self.surfaces.voxel} m")
        require(self.position in ("gps", "true"), "position", self.position, "must be 'gps' or 'true'")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ReconResult:
    buildings: list  # aerotraj.world.building.Building
    clusters: list[RoofCluster]
    roofs: list[RoofEstimate]
    frames: int
    ms_per_frame: float
    tree_patches: int
    message: str

    @property
    def empty(self) -> bool:
        return not self.buildings


def sensor_pose(frame: Frame, origin: LocalFrame, position: str = "gps") -> np.ndarray | None:
    """World ENU <- sensor pose: attitude from pose_true, position from the GPS fix (antenna =
    body origin; the mount's lever arm is applied). None when the frame cannot be placed."""
    if frame.pose_true is None:
        return None
    if position == "true":
        return frame.pose_true
    if frame.gps is None or not frame.gps.valid:
        return None
    body_R = frame.pose_true[:3, :3] @ frame.mount[:3, :3].T
    T = np.eye(4)
    T[:3, :3] = frame.pose_true[:3, :3]
    T[:3, 3] = origin.to_enu(frame.gps.lat, frame.gps.lon, frame.gps.alt)[0] + body_R @ frame.mount[:3, 3]
    return T


class ReconPipeline:
    def __init__(self, config: ReconConfig | None = None, origin: LocalFrame = DEFAULT_ORIGIN):
        self.config = config or ReconConfig()
        self.origin = origin
        self.tally = GridTally(self.config.surfaces.voxel)
        self.frames = 0
        self.skipped = 0
        self.seconds = 0.0
        self.tree_patches = 0

    def feed_points(self, world_points: np.ndarray, sensor_position: np.ndarray) -> FrameSurfaces:
        t0 = time.process_time()
        s = extract_surfaces(world_points, np.asarray(sensor_position, float), self.config.surfaces)
        self.tally.add_frame(s.points, s.roof, s.height, s.ground, s.rim)
        self.seconds += time.process_time() - t0
        self.frames += 1
        self.tree_patches += s.tree_patches
        return s

    def feed(self, frame: Frame) -> FrameSurfaces | None:
        T = sensor_pose(frame, self.origin, self.config.position)
        if T is None:
            self.skipped += 1
            return None
        return self.feed_points(frame.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3], T[:3, 3])

    def result(self) -> ReconResult:
        from aerotraj.world.building import Building

        cfg = self.config
        keys, rows = roof_cells(self.tally, cfg.min_seen, cfg.vote)
        clusters = cluster_roofs(keys, rows, self.tally.cell, cfg.alpha_edge, cfg.min_building_area, cfg.min_hole, cfg.boundary_grow)
        buildings, kept, roofs = [], [], []
        for c in clusters:
            near = ground_height_near(self.tally, c.polygon)
            # Heights are above the frames' ground planes; uneven terrain sits a little off them.
            base, offset = near if near is not None else (0.0, 0.0)
            h = np.isfinite(c.height)
            if h.sum() < 3:
                continue
            est = estimate_roof(c.xy[h], c.height[h] - offset, c.polygon, cfg.roof)
            # Walls all around, in heights above the frames' planes and in absolute heights too
            # (on terraced ground, frames' planes can sit at different levels).
            stands = near is None or np.median(c.z[h]) - base >= cfg.min_building_height
            if est.eave < cfg.min_building_height or not stands or drop_around(self.tally, c.polygon, est.eave + offset) < cfg.min_drop_share:
                continue
            poly = c.polygon if est.shape == "flat" else c.polygon.convex_hull
            fp = np.asarray(poly.exterior.coords)[:-1]
            holes = tuple(np.asarray(r.coords)[:-1] for r in poly.interiors) if est.shape == "flat" else ()
            ridge = est.ridge_direction
            roof_h = est.roof_height if est.shape != "flat" else 0.0
            if est.shape != "flat" and roof_h <= 0:
                continue
            buildings.append(
                Building(f"recon-{len(buildings) + 1}", fp, est.eave, est.shape, roof_h, ridge, base, holes)
            )
            kept.append(c)
            roofs.append(est)
        ms = 1000.0 * self.seconds / max(self.frames, 1)
        msg = f"{len(buildings)} building(s) found in {self.frames} frames" if buildings else f"{EMPTY_MESSAGE} ({self.frames} frames)"
        return ReconResult(buildings, kept, roofs, self.frames, ms, self.tree_patches, msg)


def recon_frames(frames, origin: LocalFrame = DEFAULT_ORIGIN, config: ReconConfig | None = None, every: int = 1) -> ReconResult:
    """Run the pipeline over an iterable of Frames, keeping every `every`-th (10 -> 1 Hz at 10 Hz)."""
    require(int(every) >= 1, "every", every, "must be >= 1")
    pipe = ReconPipeline(config, origin)
    for k, f in enumerate(frames):
        if k % int(every) == 0:
            pipe.feed(f)
    return pipe.result()


def recon_cloud(points: np.ndarray, config: ReconConfig | None = None, tile: float = 60.0, altitude: float = 60.0) -> ReconResult:
    """A stitched cloud (ENU metres): overlapping `tile`-metre tiles (half-tile stride), each a frame
    seen from `altitude` m above the cloud's top; a cell must be seen by one tile to vote."""
    pts = np.asarray(points, float).reshape(-1, 3)
    require(tile > 0, "tile", tile, "must be > 0 m")
    config = config or ReconConfig(min_seen=1)
    pipe = ReconPipeline(config)
    if len(pts) == 0:
        return pipe.result()
    lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
    top = pts[:, 2].max() + altitude
    for x0 in np.arange(lo[0] - tile / 2, hi[0], tile / 2):
        for y0 in np.arange(lo[1] - tile / 2, hi[1], tile / 2):
            sel = (pts[:, 0] >= x0) & (pts[:, 0] < x0 + tile) & (pts[:, 1] >= y0) & (pts[:, 1] < y0 + tile)
            if sel.sum() > 0:
                pipe.feed_points(pts[sel], np.array([x0 + tile / 2, y0 + tile / 2, top]))
    return pipe.result()


def write_geojson(result: ReconResult, path, frame: LocalFrame = DEFAULT_ORIGIN) -> Path:
    """A FeatureCollection with OSM tags (what `load_buildings` reads); empty, with the message, if none."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fc = {
        "type": "FeatureCollection",
        "properties": {"message": result.message, "frames": result.frames},
        "features": [b.to_geojson_feature(frame) for b in result.buildings],
    }
    path.write_text(json.dumps(fc, indent=1))
    return path


def plot(result: ReconResult, path, points: np.ndarray | None = None, truth: list | None = None, title: str = "") -> Path:
    """Picture from above: points (by height), roof cells, found boundaries, ground truth dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8))
    if points is not None and len(points):
        p = points[:: max(1, len(points) // 200000)]
        sc = ax.scatter(p[:, 0], p[:, 1], c=p[:, 2], s=0.3, cmap="viridis", linewidths=0)
        fig.colorbar(sc, ax=ax, shrink=0.6, label="z (m)")
    for c in result.clusters:
        ax.scatter(c.xy[:, 0], c.xy[:, 1], s=0.5, c="orange", linewidths=0)
    for b in result.buildings:
        for ring in [b.footprint, *b.holes]:
            r = np.vstack([ring, ring[:1]])
            ax.plot(r[:, 0], r[:, 1], "r-", lw=1.5)
        cx, cy = b.footprint.mean(axis=0)
        ax.text(cx, cy, f"{b.roof_shape}\n{b.height:.1f} m", color="red", fontsize=7, ha="center")
    for b in truth or []:
        for ring in [b.footprint, *b.holes]:
            r = np.vstack([ring, ring[:1]])
            ax.plot(r[:, 0], r[:, 1], "k--", lw=1.0)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title or result.message)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
