"""Views of a mission: `RerunView` logs frames, poses, GPS, the model and drift to Rerun."""

from aerotraj.viz.rerun_view import RerunView

__all__ = ["RerunView"]
