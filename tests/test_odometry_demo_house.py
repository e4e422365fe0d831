"""The odometry on the demo's house take-off, the piece of the demo mission where it lost 0.4 m.

`bin/aerotraj demo` plans the house on its recon footprint ("recon-3"), whose take-off pad is at
the recon's building base, 0.35 m below the terrain there: the simulated LiDAR starts inside the
ground and for ~5 s sees only the terrain's underside within a few metres, which constrains the
pose along the ground little. There an unmodelled accelerometer bias and a velocity that lagged
while accelerating pushed the pose steadily off, a registration matching 5-8 % of the scan when
the horizon came into view was rejected, and the offset went into the map for the whole tour
(demo: side tour 0.47 m RMS, model accuracy 0.21 m; this piece: 0.30 m).
"""

from __future__ import annotations

import numpy as np

from aerotraj.compress.codec import decode, encode
from aerotraj.lidar import preset
from aerotraj.plan.collection import PlannerConfig, run_collection
from aerotraj.sim.flight import SimConfig, fly
from aerotraj.slam.odometry import Odometry
from aerotraj.world.presets import scene_preset

RECON_PAD = np.array([65.25, -29.75, 0.0057])  # the demo's recon-3 plan origin (runs/demo/plans)
DEMO_SEED = 202  # Mission.run: seed*1000 + flight index after recon (1) + 100 * building 2 + 1


def test_demo_house_take_off_under_the_terrain():
    scene = scene_preset("demo-campus")
    spec = preset("ouster-os1-64")
    house = scene.buildings[2]
    plan = run_collection(house, spec, PlannerConfig(), origin=RECON_PAD).plan
    assert scene.ground_height(*RECON_PAD[:2]) - RECON_PAD[2] > 0.3  # the pad really is under the terrain
    flight = fly(scene, plan, spec, seed=DEMO_SEED, config=SimConfig(duration=13.0, nthreads=1))
    frames = [f for _, f in flight.strided(4, stop=121)]  # the demo's stride, 12 s
    for f in frames:  # what the cloud decodes from the demo's "high" profile
        f.points = decode(encode(f, "high")).points
    truth = np.array([f.pose_true for f in frames])
    odo = Odometry(start_pose=truth[0])
    est = np.array([odo.register_frame(f) for f in frames])
    err = np.linalg.norm(est[:, :3, 3] - truth[:, :3, 3], axis=1)
    # Before the accelerometer bias estimate and the low inlier bar: 0.30 m, one frame rejected.
    assert err.max() < 0.25, err.round(3)
    assert odo.stats["registered"] == len(frames) - 1
