"""Imported once, by the session workers' fork server (aerotraj.cloud.session.worker_context), never
by the service itself: the modules a session's pipeline loads, in flight and at `finish`, so that
every worker forked from that server shares their pages instead of importing a copy of its own.

Then `gc.freeze()`: the collector's passes write to every object they visit, which would copy the
pages holding these modules' objects into each worker; frozen, they are left alone (objects the
workers make are collected as usual). Open3D, which only a recon session uses, is left out.
"""

import gc

import gtsam  # noqa: F401  the refinement's pose graph, at finish
import laspy  # noqa: F401  model.laz, at finish
import pyproj  # noqa: F401  GPS fixes to the mission frame
import small_gicp  # noqa: F401  the odometry's registration

import aerotraj.cloud.pipeline  # noqa: F401  the collection and recon pipelines and the frame loop
import aerotraj.compress.rangeimage  # noqa: F401  the decoders, on the first frame
import aerotraj.model.assemble  # noqa: F401
import aerotraj.model.io  # noqa: F401
import aerotraj.recon.pipeline  # noqa: F401
import aerotraj.slam.backends.lio  # noqa: F401  the default positioning, resolved by name
import aerotraj.slam.placement  # noqa: F401
import aerotraj.slam.refine  # noqa: F401

gc.freeze()
