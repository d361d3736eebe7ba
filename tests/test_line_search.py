"""The energy line search of full Newton (``NewtonOptions.line_search = "energy"``) on a stiff penalty problem.

Land et al. 2015 problem 2 (isotropic Guccione C = 10 kPa, pure-displacement P2 with the penalty kappa = 1e4 kPa)
on the coarse truncated ellipsoid, one load step of 0.25 kPa from the reference state: the residual-norm
backtracking of full Newton stalls there (the first Newton step raises |R| ~50x; the fractions of it that lower
|R| are short and the next iterates are no better: no convergence in 25 iterations), while the energy line
search (accept the step where the energy's slope along the Newton direction has dropped to 0.8 of its initial
size, or is still negative at the full step) takes the full steps and converges in 6, quadratically at the end.
"""

from __future__ import annotations

import pytest

from heartpatch.errors import ConvergenceError
from heartpatch.solver import BorderedNewton, NewtonOptions
from heartpatch.verification import land_ellipsoid_mechanics

OPTIONS = {"rtol": 1e-9, "atol": 1e-11, "max_iterations": 25, "newton": "full"}


def test_line_search_option_is_validated():
    with pytest.raises(ValueError, match="line_search"):
        NewtonOptions(line_search="armijo")


def test_energy_line_search_converges_where_residual_backtracking_fails():
    mech, _ = land_ellipsoid_mechanics(2, "coarse", formulation="penalty")
    mech.set_pressures({"LV": 0.25})
    with pytest.raises(ConvergenceError):
        BorderedNewton(mech, NewtonOptions(**OPTIONS)).solve()
    mech.u.x.array[:] = 0.0  # back to the reference state
    mech.u.x.scatter_forward()
    solver = BorderedNewton(mech, NewtonOptions(**OPTIONS, line_search="energy"))
    solver.trace = []
    its = solver.solve()
    assert its < OPTIONS["max_iterations"]
    assert max(row[4] for row in solver.trace) > 10 * solver.trace[0][3]  # accepted though |R| grew (energy fell)
    assert mech.min_jacobian() > 0.0
    # full steps at the end and quadratic convergence (measured 7.9e-3, 1.5e-5, 1.2e-10: |R_k+1| / |R_k|^2 = 0.24, 0.53)
    assert solver.trace[-1][2] == 1.0 and solver.trace[-2][2] == 1.0
    r0, r1, r2 = (row[4] for row in solver.trace[-3:])
    assert r2 / r1 < 0.1 * (r1 / r0), (r0, r1, r2)  # superlinear: the contraction itself contracts
    assert 0.1 < (r2 / r1**2) / (r1 / r0**2) < 10.0, (r0, r1, r2)
