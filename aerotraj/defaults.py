"""The flight defaults every stage shares, each written once here (the paper's settings).

A leaf module: it imports nothing, so the section configs (`plan.collection.PlannerConfig`,
`cloud.frameloop.PipelineConfig`, the simulator, the benches) and the root `aerotraj.config.
MissionConfig` built from them can all take their defaults from here without an import cycle.
"""

DEFAULT_LIDAR = "ouster-os1-64"  # the paper's LiDAR
DEFAULT_DENSITY = 7.5  # target points/m² per frame (the paper's higher density)
DEFAULT_DISTANCE = 20.0  # m from the surface (paper, "Distance")
DEFAULT_SPEED = 1.0  # m/s (paper, "Speed")
PLAN_MARGIN = 1.0  # m: `aerotraj plan`'s clearance margin, the stand-off held within 1 m (issue 23); PlannerConfig's 2 m is the experiments'
DEFAULT_STRIDE = 4  # stream every 4th LiDAR frame: a spot stays in view for tens of frames at 1 m/s
DEFAULT_PROFILE = "high"  # compression profile (paper: 1.27 Mbps)
