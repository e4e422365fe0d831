"""aerotraj: fast, accurate, automated 3D reconstruction of buildings with a drone-mounted LiDAR.

An implementation of AeroTraj (Ahmad et al., IMWUT 2023). Modules follow the data flow
plan -> fly -> frames -> compress -> cloud -> slam/recon -> model; see DESIGN.md.
Heavy dependencies (Open3D, solvers) are imported inside the functions that need them.
"""

__version__ = "0.1.0"
