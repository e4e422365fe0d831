"""Reconnaissance: buildings and their rooftop geometry from a fast, high recon flight, no prior model.

    from aerotraj.recon import ReconPipeline, recon_frames, recon_cloud, write_geojson
    pipe = ReconPipeline(origin=scene.frame)    # frames placed by LiDAR odometry from the take-off pad
    for frame in subsample(frames, every):      # from take-off on; IMU samples of skipped frames carried
        pipe.feed(frame, frame.leg in recon_legs)   # rooftops on recon lines: normals, RANSAC, ground/trees out, vote
    result = pipe.result()                      # clusters -> alpha-shape footprints -> roofs -> Buildings
    write_geojson(result, "buildings.geojson", scene.frame)   # what aerotraj.world.building.load_buildings reads

Modules: surfaces (per frame), boundary (stitching grid, voting, clustering, alpha shape), roof
(eave, OSM roof:shape, ridge, roof height), pipeline, metrics (the paper's boundary accuracy and
completeness), bench (`aerotraj bench recon`).
"""

from aerotraj.recon.metrics import boundary_scores
from aerotraj.recon.pipeline import EMPTY_MESSAGE, POSITIONS, ReconConfig, ReconPipeline, ReconResult, recon_cloud, recon_frames, subsample, write_geojson

__all__ = ["EMPTY_MESSAGE", "POSITIONS", "ReconConfig", "ReconPipeline", "ReconResult", "boundary_scores", "recon_cloud", "recon_frames", "subsample",
           "write_geojson"]
