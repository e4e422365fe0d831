"""The cloud's per-frame path made fast must give the same model and the same drift checks.

A 30 s simulated OS1-64 flight over demo-campus (take-off and the first stretch of the stand-in
loop, every 4th frame as the demo streams it, profile "high") goes through the real
ReconstructionPipeline. The model must be exactly the capped voxel thinning of the decoded points
(within the model range) under the poses the frames came with, placed at the refined ones,
computed here in one go over the whole session by a stable sort per voxel (first come, first kept: the numba kernel admits point by
point, the reference ranks all points at once); the drift detector must be consulted once per
check period, not once per frame. Timings are measured by the profiling described in
aerotraj/model/assemble.py, not here: a timed test would fail on a busy machine.
"""

from __future__ import annotations

import numpy as np
import pytest

from aerotraj.cloud.pipeline import ReconstructionPipeline
from aerotraj.compress.codec import decode
from aerotraj.model.assemble import ModelAssembler
from aerotraj.sim.drone import flight_messages

STRIDE = 4


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.world.presets import scene_preset

    scene = scene_preset("demo-campus")
    # Instantaneous sweeps: the model's points are then the decoded ones exactly (rolling sweeps
    # are deskewed on the way, tests/test_deskew.py).
    fl = fly(scene, standin_plan(scene), preset("ouster-os1-64"), seed=3, config=SimConfig(duration=30.0, nthreads=1, sweep="instant"))
    msgs = flight_messages(fl, STRIDE)
    f = scene.frame
    pipe = ReconstructionPipeline(tmp_path_factory.mktemp("pipe"), {"origin": [f.lat0, f.lon0, f.alt0], "density": 7.5, "write_model": False})
    for m in msgs:
        pipe.process(m)
    online = [P.copy() for _, _, P in pipe.poses]
    summary = pipe.finish()
    return pipe, msgs, summary, online


def _session_points(pipe, msgs, poses=None):
    """The decoded points of every frame, range cut as the pipeline cuts them, in the world under
    `poses` (default: the pipeline's final ones), in arrival order."""
    assert len(pipe.poses) == len(msgs) and not pipe.skipped  # every frame placed: poses line up with messages
    world = []
    for m, P in zip(msgs, poses or [P for _, _, P in pipe.poses]):
        pts = decode(m["payload"]).points
        pts = pts[np.einsum("ij,ij->i", pts, pts) <= pipe.config.model_max_range**2].astype(np.float64)
        world.append(pts @ P[:3, :3].T + P[:3, 3])
    return np.concatenate(world)


def _first_come(world, voxel, cap):
    """Reference thinning: rank of each point among the points of its voxel by arrival, kept if < cap (the mask)."""
    _, inverse = np.unique(np.floor(world / voxel).astype(np.int64), axis=0, return_inverse=True)
    order = np.argsort(inverse.ravel(), kind="stable")
    grouped = inverse.ravel()[order]
    start = np.r_[0, np.flatnonzero(np.diff(grouped)) + 1]
    rank = np.empty(len(world), np.int64)
    rank[order] = np.arange(len(world)) - np.repeat(start, np.diff(np.r_[start, len(world)]))
    return rank < cap


def test_model_is_the_first_come_voxel_thinning_of_the_decoded_frames(run):
    pipe, msgs, summary, online = run
    assert not [e for e in pipe.events if e["event"] == "excessive_drift"]  # nothing dropped: the whole session counts
    world = _session_points(pipe, msgs)
    model = np.load(summary["model_xyz"])
    assert pipe.assembler.cap == 1 and 100_000 < len(model) < len(world)  # the cap bites on real frames
    keep = _first_come(_session_points(pipe, msgs, online), pipe.config.voxel_size, 1)
    np.testing.assert_allclose(model, world[keep], rtol=0, atol=1e-9)


@pytest.mark.parametrize("density", [400.0, 2000.0])
def test_larger_caps_on_the_same_frames(run, density):
    """Caps of 2 and 8 points per voxel, the same frames and poses straight into the assembler."""
    pipe, msgs, _, _ = run
    asm = ModelAssembler(target_density=density, voxel_size=pipe.config.voxel_size)
    for m, (t, s, P) in zip(msgs, pipe.poses):
        pts = decode(m["payload"]).points
        asm.add(pts[np.einsum("ij,ij->i", pts, pts) <= pipe.config.model_max_range**2], P, session=s, t=t)
    assert asm.cap == {400.0: 2, 2000.0: 8}[density]
    world = _session_points(pipe, msgs)
    np.testing.assert_array_equal(asm.model().xyz, world[_first_come(world, pipe.config.voxel_size, asm.cap)])


def test_drift_is_checked_once_per_period(run):
    pipe, msgs, _, _ = run
    period = pipe.config.drift.check_period_s
    spacing = STRIDE / 10.0  # OS1-64 at 10 Hz
    t = np.array([h["t"] for h in pipe.drift_history])
    frames_t = np.array([p[0] for p in pipe.poses])
    assert len(t) >= 0.8 * (frames_t[-1] - frames_t[0]) / (period + spacing)
    gaps = np.diff(t)
    assert gaps.min() >= period - 1e-9 and gaps.max() < period + spacing + 1e-6  # each check at the first frame it is due
