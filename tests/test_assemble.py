"""The capped voxel filter of ModelAssembler against a plain reference: a Python dict of counts per
voxel, filled point by point in arrival order (first come, first kept), across frames and sessions."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerotraj.errors import InputError
from aerotraj.model.assemble import _CHUNK, ModelAssembler, _VoxelCounts


class Reference:
    """What the filter must do, one point at a time."""

    def __init__(self, density, voxel):
        self.v = voxel
        self.cap = max(1, math.ceil(math.sqrt(2) * density * voxel**2))
        self.counts: dict[int, dict] = {}
        self.kept: dict[int, list] = {}

    def add(self, points, pose, session, t):
        world = points @ pose[:3, :3].T + pose[:3, 3]
        counts = self.counts.setdefault(session, {})
        n = 0
        for p in world[np.isfinite(world).all(axis=1)]:
            key = tuple(np.floor(p / self.v).astype(int))
            if counts.get(key, 0) < self.cap:
                counts[key] = counts.get(key, 0) + 1
                self.kept.setdefault(session, []).append((t, p))
                n += 1
        return n

    def drop_after(self, session, t):
        self.kept[session] = [(s, p) for s, p in self.kept[session] if s <= t]
        self.counts[session] = {}
        for _, p in self.kept[session]:
            key = tuple(np.floor(p / self.v).astype(int))
            self.counts[session][key] = self.counts[session].get(key, 0) + 1

    def model(self):
        """Sessions in order, the cap applied again across them."""
        counts, out = {}, []
        for sid in sorted(self.kept):
            for _, p in self.kept[sid]:
                key = tuple(np.floor(p / self.v).astype(int))
                if counts.get(key, 0) < self.cap:
                    counts[key] = counts.get(key, 0) + 1
                    out.append(p)
        return np.array(out).reshape(-1, 3)


def random_pose(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-3, 3, 3)
    return T


def random_frame(rng, n):
    """A dense patch (many points per voxel, so the cap bites), a wide sparse spread (new voxels,
    so the hash table grows), and exact repeats of earlier points."""
    dense = rng.normal(0, 0.4, (n // 2, 3))
    wide = rng.uniform(-40, 40, (n - n // 2, 3))
    pts = np.concatenate([dense, wide])
    pts[rng.integers(0, n, n // 10)] = pts[rng.integers(0, n, n // 10)]
    return pts[rng.permutation(n)]


@pytest.mark.parametrize("density,voxel,spill", [(7.5, 0.1, False), (400.0, 0.1, False), (50.0, 0.2, False), (7.5, 0.1, True)])
def test_frames_sessions_and_drop_match_the_dict_reference(density, voxel, spill, tmp_path):
    """In memory and spilled (the points kept in the sensor frame as float32: placed again within
    float32's rounding), the same points kept."""
    rng = np.random.default_rng(int(density))
    asm = ModelAssembler(target_density=density, voxel_size=voxel, spill=tmp_path / "frames.spill" if spill else None)
    ref = Reference(density, voxel)
    same = (lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)) if spill else np.testing.assert_array_equal
    assert asm.cap == ref.cap
    for k in range(14):  # ~40,000 new voxels: the table grows past its first 2^16 slots
        pts, T, sid = random_frame(rng, 4000), random_pose(rng), k // 7
        assert asm.add(pts, T, session=sid, t=float(k), key=k) == ref.add(pts, T, sid, float(k))
    with pytest.raises(InputError, match="in order"):
        asm.add(pts, T, session=0, t=20.0)
    assert asm.drop_session_after(1, 10.0) > 0
    ref.drop_after(1, 10.0)
    for k in range(14, 18):  # the rebuilt counts of session 1 must cap new frames the same way
        pts, T = random_frame(rng, 4000), random_pose(rng)
        assert asm.add(pts, T, session=1, t=float(k), key=k) == ref.add(pts, T, 1, float(k))
    for sid in (0, 1):
        same(asm.model(sessions=[sid]).xyz, np.array([p for _, p in ref.kept[sid]]))
    same(asm.model().xyz, ref.model())
    assert asm.stats.points_kept == sum(len(v) for v in ref.kept.values())
    assert asm.stats.points_thinned > 0
    if spill:
        asm.settle()
        assert not asm.spilled and not (tmp_path / "frames.spill").exists()
        same(asm.model().xyz, ref.model())


def test_voxel_counts_saturate_at_the_cap_across_calls():
    rng = np.random.default_rng(7)
    for cap in (1, 3, 255):  # 255: the uint8 counts must stop at the cap, never wrap
        vc, counts = _VoxelCounts(cap), {}
        # Few voxels (the cap bites), a huge spread up to the ±2^20 voxel range (new blocks, so
        # the table rehashes and the pool grows), runs of one block, negative coordinates, and a
        # batch of more points than one kernel call takes (_CHUNK).
        for size, span in [(3000, 4), (20000, 2**20 - 1), (5000, 6), (30000, 2**20 - 1), (3000, 4), (4000, 40), (2 * _CHUNK + 5, 60)]:
            ijk = rng.integers(-span, span, (size, 3))
            expect = np.zeros(size, dtype=bool)
            for i, key in enumerate(map(tuple, ijk.tolist())):
                if counts.get(key, 0) < cap:
                    counts[key] = counts.get(key, 0) + 1
                    expect[i] = True
            np.testing.assert_array_equal(vc.admit(ijk + 0.5, 1.0), expect)  # voxel centres, 1 m voxels
        blocks = {(x >> 2, y >> 2, z >> 2) for x, y, z in counts}
        assert vc.used == len(counts) and vc.blocks == len(blocks) and 2 * vc.blocks <= len(vc.table)


def test_nonfinite_and_out_of_range_points_are_dropped_and_counted():
    rng = np.random.default_rng(8)
    pts = rng.uniform(-5, 5, (1000, 3))
    pts[3] = [np.nan, 0, 0]
    pts[4] = [1e9, 0, 0]  # finite but beyond the key range
    pts[5] = [1e308, 1e308, 0]  # finite, its sum overflows
    inten = np.ones(1000, np.float32)
    inten[6] = np.inf
    asm = ModelAssembler(target_density=7.5, voxel_size=0.1)
    asm.add(pts, np.eye(4), intensity=inten)
    assert asm.stats.points_nonfinite == 3
    m = asm.model()
    assert np.isfinite(m.xyz).all() and np.isfinite(m.intensity).all() and np.abs(m.xyz).max() <= 5
    far = ModelAssembler(target_density=7.5, voxel_size=0.1)
    assert far.add(np.array([[1e9, 0, 0], [1, 1, 1]]), np.eye(4)) == 1 and far.stats.points_nonfinite == 1


def test_spilled_frames_move_to_their_new_poses(tmp_path):
    """repose: each frame placed at the pose given for its key, as adding it there would place it;
    a bad new pose leaves its frame out; settle keeps the placed model and removes the file."""
    rng = np.random.default_rng(9)
    asm = ModelAssembler(target_density=None, spill=tmp_path / "frames.spill")
    frames = [(k, k // 3, 0.1 * k, rng.uniform(-60, 60, (rng.integers(1, 500), 3)).astype(np.float32)) for k in range(8)]
    for key, session, t, pts in frames:
        asm.add(pts, random_pose(rng), session, t, intensity=np.arange(len(pts), dtype=np.float32) if key % 2 else None, key=key)
    assert asm.spilled and len(asm.model()) == sum(len(f[3]) for f in frames)  # placed at the poses they came with
    assert (tmp_path / "frames.spill").stat().st_size == 16 * sum(len(f[3]) for f in frames)
    new = [random_pose(rng) for _ in frames]
    new[5] = np.full((4, 4), np.nan)
    asm.repose(new)
    asm.settle()
    assert not (tmp_path / "frames.spill").exists() and asm.stats.frames_bad_pose == 1
    direct = ModelAssembler(target_density=None)
    for key, session, t, pts in frames:
        direct.add(pts, new[key], session, t, intensity=np.arange(len(pts), dtype=np.float32) if key % 2 else None)
    want, got = direct.model(), asm.model()
    np.testing.assert_allclose(got.xyz, want.xyz, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got.gps_time, want.gps_time)
    np.testing.assert_array_equal(got.session, want.session)
    np.testing.assert_array_equal(got.intensity, want.intensity)
    with pytest.raises(InputError):
        asm.add(np.zeros((2, 3)), np.eye(4), intensity=np.zeros(3))


def test_thinning_under_the_arrival_poses_keeps_the_model_of_the_final_ones(tmp_path):
    """The model thinned under the poses the frames came with (drifting by up to 0.3 m and 1.5
    degrees), then placed at the final ones, against the model assembled from the final poses at
    the end (the way before): accuracy and completeness against the surfaces within 1 mm."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(3)
    # A 20 x 12 x 10 m box (four walls and a roof), scanned from a circle around it.
    def surface(n):
        u, v = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
        side = rng.integers(0, 5, n)
        x = np.where(side == 0, -10.0, np.where(side == 1, 10.0, -10 + 20 * u))
        y = np.where(side == 2, -6.0, np.where(side == 3, 6.0, np.where(side < 2, -6 + 12 * u, -6 + 12 * v)))
        z = np.where(side == 4, 10.0, 10 * v)
        return np.column_stack([x, y, z])

    truth = surface(200_000)
    final, online = [], []
    for k in range(30):
        a = 2 * np.pi * k / 30
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", a + np.pi).as_matrix()
        T[:3, 3] = [25 * np.cos(a), 25 * np.sin(a), 15.0]
        final.append(T)
        drift = np.eye(4)
        drift[:3, :3] = Rotation.from_euler("z", np.radians(1.5) * k / 29).as_matrix()
        drift[:3, 3] = [0.3 * k / 29, -0.2 * k / 29, 0.1 * k / 29]
        online.append(drift @ T)
    old = ModelAssembler(target_density=400.0, voxel_size=0.05)
    new = ModelAssembler(target_density=400.0, voxel_size=0.05, spill=tmp_path / "frames.spill")
    for k, T in enumerate(final):
        world = surface(20_000) + rng.normal(0, 0.01, (20_000, 3))  # 1 cm range noise
        pts = ((world - T[:3, 3]) @ T[:3, :3]).astype(np.float32)  # in the sensor frame, as the spill kept them before
        new.add(pts, online[k], t=0.1 * k, key=k)
        old.add(pts, T, t=0.1 * k)
    new.repose(final)
    new.settle()
    a, b = old.model().xyz, new.model().xyz
    assert new.stats.points_thinned > 0
    def to_box(p):  # distance to the box's faces
        q = np.abs(p - [0.0, 0.0, 5.0]) - [10.0, 6.0, 5.0]
        return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0))

    accuracy = [to_box(m).mean() for m in (a, b)]
    completeness = [cKDTree(m).query(truth)[0].mean() for m in (a, b)]
    assert max(accuracy) < 0.01
    assert abs(accuracy[1] - accuracy[0]) < 1e-3 and abs(completeness[1] - completeness[0]) < 1e-3, (accuracy, completeness)


@pytest.mark.parametrize("spill", [False, True])
def test_points_outside_the_region_stay_out_as_they_come(spill, tmp_path):
    """region: a point whose arrival pose puts it outside the (x, y) box never enters the model
    (the model of the frames cropped beforehand), and is counted apart from the non-finite ones."""
    rng = np.random.default_rng(11)
    lo, hi = np.array([-20.0, -10.0]), np.array([15.0, 25.0])
    asm = ModelAssembler(target_density=7.5, voxel_size=0.1, spill=tmp_path / "frames.spill" if spill else None, region=(lo, hi))
    cropped = ModelAssembler(target_density=7.5, voxel_size=0.1)
    outside = 0
    for k in range(6):
        pts, pose = random_frame(rng, 3000).astype(np.float32), random_pose(rng)  # as a spill keeps them
        pts[0] = np.nan
        world = pts.astype(float) @ pose[:3, :3].T + pose[:3, 3]
        inside = ((world[:, :2] >= lo) & (world[:, :2] <= hi)).all(axis=1)
        outside += int((~inside & np.isfinite(world).all(axis=1)).sum())
        asm.add(pts, pose, k // 3, 0.1 * k, key=k)
        cropped.add(pts[inside], pose, k // 3, 0.1 * k)
    if spill:
        asm.settle()
    np.testing.assert_allclose(asm.model().xyz, cropped.model().xyz, rtol=0, atol=1e-9)
    assert asm.stats.points_outside == outside > 1000 and asm.stats.points_nonfinite == 6
    with pytest.raises(InputError, match="region"):
        ModelAssembler(region=([1.0, 0.0], [0.0, 1.0]))
