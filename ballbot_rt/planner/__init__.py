"""Offline trajectory planner (paper §IV–V): Eq. 9/12 body angles, the ball from Eq. 8,
``exact`` and ``nelder-mead`` optimisers, waypoint chains and plan files (DESIGN.md §6)."""

from .optimize import Weights, plan_static
from .planfile import Plan, PlanError, load_plan, save_plan
from .waypoints import Via, plan_waypoints, quarter_arc_via

__all__ = [
    "Plan",
    "PlanError",
    "Via",
    "Weights",
    "load_plan",
    "plan_static",
    "plan_waypoints",
    "quarter_arc_via",
    "save_plan",
]
