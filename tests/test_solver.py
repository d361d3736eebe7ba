"""The bordered Newton solver's paths: modified Newton (the old path) and its Anderson acceleration."""

from __future__ import annotations

import numpy as np
import pytest

import heartpatch  # noqa: F401
import dolfinx.fem as fem
from heartpatch.config import CaseConfig
from heartpatch.geometry import LVParameters, lv_ellipsoid
from heartpatch.inflation import inflate, inflate_to_volume
from heartpatch.mechanics import CardiacMechanics
from heartpatch.solver import BorderedNewton, NewtonOptions

from test_mechanics import neo_hookean

LV = LVParameters(r_short_endo=10.0, r_short_epi=15.0, r_long_endo=20.0, r_long_epi=25.0)


@pytest.fixture(scope="module")
def geometry(tmp_path_factory):
    return lv_ellipsoid(LV, resolution="coarse", cache_dir=tmp_path_factory.mktemp("cache"))


def _stale_solve(geometry, mu, options, controlled):
    """Solve at mu = 10 kPa, then at mu = 17 kPa reusing the first tangent (a poor preconditioner: modified
    Newton contracts by ~0.7 per iteration). ``controlled``: the LV volume is held (pressure a multiplier)."""
    mu.value = 10.0
    mech = CardiacMechanics(geometry, lambda F: neo_hookean(F, mu=mu), degree=1)
    solver = BorderedNewton(mech, options)
    mech.set_pressures({"LV": 0.5})
    solver.solve()
    V = mech.cavity_volume("LV")
    mu.value = 17.0
    solver.stats = type(solver.stats)()
    if controlled:
        target = 1.02 * V
        solver.solve(["LV"], lambda p: (np.array([target]), np.zeros((1, 1))))
    else:
        solver.solve()
    return mech.u.x.array.copy(), mech.pressures()["LV"], solver.stats


KEEP = dict(rtol=1e-10, refresh_ratio=0.99, stall_ratio=0.99, refresh_iterations=10**6, max_iterations=80)


@pytest.mark.parametrize("controlled", [False, True])
def test_anderson_reaches_the_newton_solution_in_fewer_iterations_on_a_stale_tangent(geometry, controlled):
    """With the same stale factorization, the accelerated path converges to the full-Newton state (displacement
    and multiplier) in far fewer iterations than modified Newton, with no extra back-solve per iteration."""
    mu = fem.Constant(geometry.mesh, 10.0)
    u_full, p_full, _ = _stale_solve(geometry, mu, NewtonOptions(reuse_jacobian=False, rtol=1e-10), controlled)
    u_mod, p_mod, st_mod = _stale_solve(geometry, mu, NewtonOptions(**KEEP), controlled)
    u_aa, p_aa, st_aa = _stale_solve(geometry, mu, NewtonOptions(acceleration="anderson", **KEEP), controlled)
    scale = np.abs(u_full).max()
    assert np.abs(u_mod - u_full).max() <= 1e-6 * scale
    assert np.abs(u_aa - u_full).max() <= 1e-6 * scale
    assert p_aa == pytest.approx(p_full, rel=1e-6)
    assert st_mod.factorizations == st_aa.factorizations == 0  # both only back-solve with the old factorization
    assert st_mod.iterations >= 15
    assert st_aa.iterations <= 0.5 * st_mod.iterations
    assert st_aa.back_solves <= st_aa.iterations + 1
    assert st_aa.accelerated_steps > 0


def test_both_paths_reach_the_same_inflated_state(geometry):
    """Pressure then volume control with the default refresh policies: the same state as full Newton; the
    time split adds up."""
    states, stats = [], []
    for options in (
        NewtonOptions(reuse_jacobian=False),
        NewtonOptions(),
        NewtonOptions(acceleration="anderson"),
        NewtonOptions(acceleration="anderson", blr_tolerance=1e-4),
        NewtonOptions(acceleration="anderson", refresh="renewal"),
        NewtonOptions(acceleration="anderson", refresh="renewal", factor_precision="single"),
    ):
        mech = CardiacMechanics(geometry, neo_hookean, degree=1)
        solver = BorderedNewton(mech, options)
        inflate(mech, solver, {"LV": 2.0}, steps=3)
        inflate_to_volume(mech, solver, {"LV": 1.15 * mech.cavity_volume("LV")}, steps=3)
        states.append((mech.u.x.array.copy(), mech.pressures()["LV"]))
        stats.append(solver.stats)
    (u_full, p_full), *others = states
    for u, p in others:
        assert np.abs(u - u_full).max() <= 1e-6 * np.abs(u_full).max()
        assert p == pytest.approx(p_full, rel=1e-6)
    for st in stats:
        assert st.factorizations == st.jacobian_assemblies
        assert st.t_factor_solve == pytest.approx(st.t_factor + st.t_solve)


def test_acceleration_option_round_trips_and_is_validated():
    from heartpatch.run import case_hash

    cfg = CaseConfig.model_validate({"numerics": {"acceleration": "none"}})
    assert cfg.numerics.acceleration == "none"
    again = CaseConfig.model_validate(cfg.model_dump(mode="json"))
    assert again.numerics.acceleration == "none"
    default = CaseConfig.model_validate({})
    assert default.numerics.acceleration == "anderson"
    # the path does not change the converged state: both hash alike (results of either serve the other), and the
    # old path's hash is the hash of the cases computed before the default changed
    assert case_hash(default) == case_hash(cfg)
    assert case_hash(default) != case_hash(CaseConfig.model_validate({"numerics": {"rtol": 1e-8}}))
    # full Newton takes no acceleration: the default steps aside, an explicit one is refused
    full = CaseConfig.model_validate({"numerics": {"newton": "full"}})
    assert full.numerics.acceleration == "none"
    assert CaseConfig.model_validate(full.model_dump(mode="json")).numerics.acceleration == "none"
    with pytest.raises(ValueError, match="acceleration"):
        CaseConfig.model_validate({"numerics": {"newton": "full", "acceleration": "anderson"}})
    with pytest.raises(ValueError):
        CaseConfig.model_validate({"numerics": {"acceleration": "gmres"}})
    with pytest.raises(ValueError, match="acceleration"):
        NewtonOptions(acceleration="broyden")


def test_jit_and_refresh_options_keep_the_hash_and_are_validated():
    """The fast kernels and the renewal refresh rule converge to the same state as the paths before them: a case
    hashes alike with either (earlier results stay cached); unknown values are refused."""
    from heartpatch.jit import kernel_options
    from heartpatch.run import case_hash

    default = CaseConfig.model_validate({})
    assert default.numerics.jit == "fast" and default.numerics.refresh == "renewal"
    before = CaseConfig.model_validate({"numerics": {"jit": "default", "refresh": "iterations"}})
    assert CaseConfig.model_validate(before.model_dump(mode="json")).numerics.refresh == "iterations"
    assert case_hash(default) == case_hash(before)
    for bad in ({"jit": "O3"}, {"refresh": "sometimes"}):
        with pytest.raises(ValueError):
            CaseConfig.model_validate({"numerics": bad})
    with pytest.raises(ValueError, match="refresh"):
        NewtonOptions(refresh="always")
    assert kernel_options("default") is None
    flags = kernel_options("fast")["cffi_extra_compile_args"]
    assert "-O3" in flags and "-march=native" not in flags  # the CPU by name: one cache entry per CPU
    assert "-ffast-math" not in flags and "-ffinite-math-only" not in flags  # NaN/Inf still show a diverged state
    with pytest.raises(ValueError, match="jit"):
        kernel_options("native")


def test_single_precision_factors_are_single_and_precondition_the_double_tangent(geometry):
    """``factor_precision = "single"``: the factors hold half the memory and solve K only to single precision (so
    they are single), no other solver of the process is touched, and the heart's option hashes as "double"."""
    from petsc4py import PETSc

    from heartpatch.run import case_hash
    from heartpatch.solver import factor_precision

    mech = CardiacMechanics(geometry, neo_hookean, degree=2)
    solvers = {}
    for precision in ("double", "single", "double"):
        solver = BorderedNewton(mech, NewtonOptions(factor_precision=precision))
        mech.set_pressures({"LV": 1.0})
        solver._jacobian()
        F = solver.ksp.getPC().getFactorMatrix()
        b = solver.A.createVecLeft()
        b.setRandom()
        x = solver.A.createVecRight()
        solver.ksp.solve(b, x)
        r = solver.A.createVecLeft()
        solver.A.mult(x, r)
        r.axpy(-1.0, b)
        solvers.setdefault(precision, []).append((F.getMumpsInfog(22), r.norm() / b.norm()))
    (mem_d, res_d), (mem_d2, res_d2) = solvers["double"]
    ((mem_s, res_s),) = solvers["single"]
    assert res_d < 1e-11 and res_d2 < 1e-11  # the double solver after a single one is still double
    assert 1e-9 < res_s < 1e-2
    assert mem_s < 0.7 * mem_d
    assert not PETSc.Options().hasName("heartpatch_solid_pc_precision")  # the option lived for the factorization
    with factor_precision(solver.ksp.getPC(), "double"):
        assert not PETSc.Options().hasName("heartpatch_solid_pc_precision")
    single = CaseConfig.model_validate({"numerics": {"factor_precision": "single"}})
    assert case_hash(single) == case_hash(CaseConfig.model_validate({}))
    with pytest.raises(ValueError):
        CaseConfig.model_validate({"numerics": {"factor_precision": "half"}})
    with pytest.raises(ValueError, match="factor_precision"):
        NewtonOptions(factor_precision="half")


def test_renewal_rule_prices_a_refresh_by_the_problem_size_not_the_clock(geometry):
    """refresh_cost = 0: the cost of a refresh in iterations is a model of the problem size (30 at the default
    heart's 43k unknowns, sqrt scaling, at least 4), the same before and after timings exist, so a resumed run
    and every rank refresh alike; the timed ratio stays available as a diagnostic; a given cost is taken as is."""
    mech = CardiacMechanics(geometry, neo_hookean, degree=1)
    solver = BorderedNewton(mech, NewtonOptions(acceleration="anderson", refresh="renewal"))
    n = mech.space.dofmap.index_map.size_global * mech.space.dofmap.index_map_bs
    before = solver.refresh_cost()
    assert before == pytest.approx(max(4.0, 30.0 * (n / 43_200.0) ** 0.5))
    assert np.isnan(solver.measured_refresh_cost())  # nothing timed yet
    inflate(mech, solver, {"LV": 2.0}, steps=3)
    assert solver.refresh_cost() == before  # the timings do not enter
    st = solver.stats
    expected = ((st.t_jacobian + st.t_factor) / st.factorizations) / (
        st.t_residual / st.residual_assemblies + st.t_solve / st.back_solves
    )
    assert solver.measured_refresh_cost() == pytest.approx(expected) and expected > 1.0
    solver.options.refresh_cost = 7.0
    assert solver.refresh_cost() == 7.0


class _FakeMechanics:
    """Just what CoupledHeartbeat._predict touches: u.x.array (+ scatter_forward) and the pressures."""

    def __init__(self, u, p):
        from types import SimpleNamespace

        self.u = SimpleNamespace(x=SimpleNamespace(array=np.array(u, dtype=float), scatter_forward=lambda: None))
        self._p = dict(p)

    def pressures(self):
        return dict(self._p)

    def set_pressures(self, p):
        self._p.update(p)


@pytest.mark.parametrize("predictor, exact_degree", [("linear", 1), ("quadratic", 2)])
def test_predictor_is_exact_for_polynomials_of_its_degree(predictor, exact_degree):
    """Extrapolation over unequal steps: exact for a path of the predictor's degree in t, not for one more."""
    from heartpatch.heartbeat import CoupledHeartbeat

    times = [0.0, 0.02, 0.025, 0.03]  # t_{n-2}, t_{n-1}, t_n, t_{n+1}

    def path(t, degree):
        x = np.linspace(0.0, 1.0, 7)
        return (1.0 + x) * t + (degree >= 2) * 30.0 * x * t**2 + (degree >= 3) * 500.0 * t**3

    for degree, exact in ((exact_degree, True), (exact_degree + 1, False)):
        hb = object.__new__(CoupledHeartbeat)
        hb.predictor = predictor
        hb.mech = _FakeMechanics(path(times[2], degree), {"LV": float(path(times[2], degree)[3])})
        hb._before_previous = (path(times[0], degree), {"LV": float(path(times[0], degree)[3])}, times[1] - times[0])
        hb._previous = (path(times[1], degree), {"LV": float(path(times[1], degree)[3])}, times[2] - times[1])
        hb._predict(times[3] - times[2])
        want = path(times[3], degree)
        err = np.abs(hb.mech.u.x.array - want).max()
        assert (err < 1e-12) == exact, (predictor, degree, err)
        assert (abs(hb.mech.pressures()["LV"] - want[3]) < 1e-12) == exact
