"""Flight planning: recon lawnmower, model-collection tours (unfold -> mesh -> graph -> TSP -> refold), exports."""

from aerotraj.plan.flightplan import FlightPlan, SubTour

__all__ = ["FlightPlan", "SubTour"]
