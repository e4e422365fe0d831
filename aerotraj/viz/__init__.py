"""Views of a mission: `RerunView` logs frames, poses, GPS, the model and drift to Rerun."""

from aerotraj.viz.rerun_view import RerunView, check_target, per_session, view_target

__all__ = ["RerunView", "check_target", "per_session", "view_target"]
