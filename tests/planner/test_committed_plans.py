"""plans/*.npz are what the README commands produce, and pass the loader's checks.

The comparison is bit for bit when the arrays match exactly (same machine / numpy build).
Across CPUs numpy may pick other SIMD kernels for sin/cos/tanh/cosh (e.g. AVX-512 vs
baseline), which can differ in the last ulp; such a difference is then accepted up to a
relative 1e-9 — far below anything physical, and still catching any real change.

``arc.npz`` is not solved to machine precision: its segment durations and junction states
come out of SLSQP (``ftol`` 1e-10), and another SciPy build takes another path to the same
optimum (seen: SciPy 1.17.1 — 12 iterations instead of 11, objective equal to 1e-15,
parameters within 4e-7 relative, plan rows within 2e-8 of their scale). For that plan the
objective must agree to 1e-9 relative, every row to 1e-6 of its column's scale (1 µm on a
metre), the residuals (the goal and via constraints, met by Newton in every segment) to
1e-12 absolute, and the optimiser's counters and parameters are not compared.
"""

from __future__ import annotations

import numpy as np
import pytest

from ballbot_rt.cli.plan import main
from ballbot_rt.planner.planfile import load_plan

from ..conftest import HW_YAML, PLANS

# The README's regeneration commands (<!-- section:planner -->).
COMMANDS = {
    "1m_diag.npz": ["static", "--to", "1,1"],
    "arc.npz": ["waypoints", "--via", "0.2929,0.7071,0.1061,0.1061", "--to", "1,1"],
}
# Plans whose free parameters come out of an iterative optimiser's stopping rule.
OPTIMISED = {"arc.npz"}
ROW_TOL_OPTIMISED = 1e-6  # of the column's scale


def _same(
    a: float | list | dict, b: float | list | dict, path: str = "meta", *, optimised: bool = False
) -> None:
    if optimised and path in (
        "meta.planner.parameters",
        "meta.planner.iterations",
        "meta.planner.evaluations",
        "meta.planner.newton_iterations",
    ):
        return  # where the optimiser stopped, not what it found (module docstring)
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f"{path}.{k}", optimised=optimised)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{path}[{i}]", optimised=optimised)
    elif isinstance(a, float) and isinstance(b, float):
        if optimised and path.startswith("meta.planner.residuals"):
            assert abs(a - b) <= 1e-12, path
        elif optimised and path.startswith("meta.peaks"):
            assert a == pytest.approx(b, rel=ROW_TOL_OPTIMISED), path
        else:
            assert a == pytest.approx(b, rel=1e-9, abs=1e-12), path
    else:
        assert a == b, path


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_committed_plan_regenerates(name, tmp_path, hw) -> None:
    committed = load_plan(PLANS / name, rate_hz=hw.control.rate_hz, limits=hw.limits)
    out = tmp_path / name
    assert main([*COMMANDS[name], "--hw", str(HW_YAML), "--out", str(out)]) == 0
    fresh = load_plan(out, rate_hz=hw.control.rate_hz, limits=hw.limits)
    assert fresh.n_rows == committed.n_rows
    for col, arr in committed.arrays().items():
        new = getattr(fresh, col)
        if not np.array_equal(arr, new):
            scale = max(1.0, float(np.abs(arr).max()))
            tol = ROW_TOL_OPTIMISED if name in OPTIMISED else 1e-9
            assert np.abs(arr - new).max() <= tol * scale, col
    _same(committed.meta, fresh.meta, optimised=name in OPTIMISED)


def test_committed_plans_are_moderate(hw) -> None:
    """What the controller is given: well inside the limits, at rest at both ends."""
    for name in COMMANDS:
        plan = load_plan(PLANS / name, rate_hz=hw.control.rate_hz, limits=hw.limits)
        tilt = np.degrees(np.hypot(plan.phi[:, 0], plan.phi[:, 1])).max()
        assert tilt < 0.5 * hw.limits.max_tilt_deg
        assert np.allclose(plan.pos[-1], [1.0, 1.0], atol=1e-9)
        assert np.all(plan.vel[[0, -1]] == pytest.approx(0.0, abs=1e-9))
