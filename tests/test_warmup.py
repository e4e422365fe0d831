"""bin/bootstrap's warm-up (aerotraj.warmup): the real frame path once, and the drift detector's
default thresholds left in the disk cache for every later process."""

import json

from aerotraj.slam.drift import DriftConfig
from aerotraj.slam.drift_threshold import cache_dir
from aerotraj.warmup import warm


def test_warm_up_runs_the_frame_path_to_a_model_and_leaves_the_default_thresholds_on_disk():
    done = warm()
    assert done["points"] > 1000 and done["frame_path"] > 0
    config = DriftConfig()
    kept = [json.loads(p.read_text())["thresholds"] for p in cache_dir().glob("drift-thresholds-*.json")]
    assert [config.rho_m, config.kappa_m] in kept  # a code receiver's thresholds are the draw's, above the odometry floors
