"""Offline trajectory planner (paper §IV–V): Eq. 9/12 body angles, the ball from Eq. 8,
``exact`` and ``nelder-mead`` optimisers, waypoint chains and plan files (docs/DESIGN.md §6.1).

The optimisers need scipy; the on-board runtime only reads plan files. So only
``planfile`` is imported eagerly and the optimiser names load on first use (PEP 562) —
``ballbot-rt run`` starts without importing scipy.
"""

from __future__ import annotations

import importlib
from typing import Any

from .planfile import Plan, PlanError, load_plan, save_plan

_LAZY = {
    "Weights": "optimize",
    "plan_static": "optimize",
    "Via": "waypoints",
    "plan_waypoints": "waypoints",
    "quarter_arc_via": "waypoints",
}

__all__ = ["Plan", "PlanError", "load_plan", "save_plan", *_LAZY]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
