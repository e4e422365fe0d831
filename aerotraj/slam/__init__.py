"""SLAM sessions and drift detection against GPS (the paper's Algorithm 1: aerotraj.slam.drift)."""
