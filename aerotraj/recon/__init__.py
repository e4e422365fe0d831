"""Reconnaissance: buildings and their rooftop geometry from a fast, high recon flight, no prior model.

    from aerotraj.recon import ReconPipeline, recon_frames, recon_cloud, write_geojson
    pipe = ReconPipeline(origin=scene.frame)
    for frame in frames: pipe.feed(frame)       # per frame: normals, RANSAC planes, ground/trees out, vote
    result = pipe.result()                      # clusters -> alpha-shape footprints -> roofs -> Buildings
    write_geojson(result, "buildings.geojson", scene.frame)   # what aerotraj.world.building.load_buildings reads

Modules: surfaces (per frame), boundary (stitching grid, voting, clustering, alpha shape), roof
(eave, OSM roof:shape, ridge, roof height), pipeline, metrics (the paper's boundary accuracy and
completeness), bench (`aerotraj bench recon`).
"""

from aerotraj.recon.metrics import boundary_scores
from aerotraj.recon.pipeline import EMPTY_MESSAGE, ReconConfig, ReconPipeline, ReconResult, recon_cloud, recon_frames, write_geojson

__all__ = ["EMPTY_MESSAGE", "ReconConfig", "ReconPipeline", "ReconResult", "boundary_scores", "recon_cloud", "recon_frames", "write_geojson"]
