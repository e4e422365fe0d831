"""The simulated drone: kinematics, LiDAR ray casting, GPS/IMU, flights and their MCAP recordings.

Entry points: `fly(scene, plan, spec, seed, config) -> Flight` (aerotraj.sim.flight),
`write_flight` / `read_frames` (aerotraj.sim.recording). Heavy imports (Open3D) happen on use.
"""
