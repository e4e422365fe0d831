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


@pytest.mark.parametrize("density,voxel", [(7.5, 0.1), (400.0, 0.1), (50.0, 0.2)])
def test_frames_sessions_and_drop_match_the_dict_reference(density, voxel):
    rng = np.random.default_rng(int(density))
    asm, ref = ModelAssembler(target_density=density, voxel_size=voxel), Reference(density, voxel)
    assert asm.cap == ref.cap
    for k in range(14):  # ~40,000 new voxels: the table grows past its first 2^16 slots
        pts, T, sid = random_frame(rng, 4000), random_pose(rng), k % 2
        assert asm.add(pts, T, session=sid, t=float(k)) == ref.add(pts, T, sid, float(k))
    assert asm.drop_session_after(1, 6.0) > 0
    ref.drop_after(1, 6.0)
    for k in range(14, 18):  # the rebuilt counts of session 1 must cap new frames the same way
        pts, T = random_frame(rng, 4000), random_pose(rng)
        assert asm.add(pts, T, session=1, t=float(k)) == ref.add(pts, T, 1, float(k))
    for sid in (0, 1):
        np.testing.assert_array_equal(asm.model(sessions=[sid]).xyz, np.array([p for _, p in ref.kept[sid]]))
    np.testing.assert_array_equal(asm.model().xyz, ref.model())
    assert asm.stats.points_kept == sum(len(v) for v in ref.kept.values())
    assert asm.stats.points_thinned > 0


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


def test_frame_store_round_trips_frames_through_its_spill_file(tmp_path):
    from aerotraj.model.assemble import FrameStore

    rng = np.random.default_rng(9)
    store = FrameStore(tmp_path / "frames.spill")
    frames = [(k, k // 3, 0.1 * k, rng.uniform(-60, 60, (rng.integers(0, 500), 3)).astype(np.float32)) for k in range(8)]
    for key, session, t, pts in frames:
        store.add(key, pts, session, t, intensity=np.arange(len(pts), dtype=np.float32) if key % 2 else None)
    back = list(store.frames())
    assert len(store) == 8 and (tmp_path / "frames.spill").stat().st_size == 16 * sum(len(f[3]) for f in frames)
    for (key, session, t, pts), (k2, s2, t2, p2, i2) in zip(frames, back):
        assert (key, session, t) == (k2, s2, t2)
        np.testing.assert_array_equal(p2, pts)
        np.testing.assert_array_equal(i2, np.arange(len(pts)) if key % 2 else np.zeros(len(pts)))
    # Re-posed at the end, a frame lands exactly where adding it under that pose at once puts it.
    T = random_pose(rng)
    direct, later = ModelAssembler(7.5, 0.1), ModelAssembler(7.5, 0.1)
    for key, session, t, pts in frames:
        direct.add(pts, T, session, t)
    for key, session, t, pts, inten in store.frames():
        later.add(pts, T, session, t, intensity=inten)
    np.testing.assert_array_equal(direct.model().xyz, later.model().xyz)
    with pytest.raises(InputError):
        store.add(9, np.zeros((2, 3)), intensity=np.zeros(3))
    store.close()
    assert not (tmp_path / "frames.spill").exists()
