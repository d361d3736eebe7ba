"""The coupled 3D-0D heartbeat: constraint, conservation, physiology of a beat, restart, cut-back, dynamics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from heartpatch.circulation import V_V_L, V_V_R
from heartpatch.config import CaseConfig
from heartpatch.errors import ConfigError, SolverError
from heartpatch.heart import build_activation, build_circulation, build_heart
from heartpatch.heartbeat import CoupledHeartbeat, TimeStepping
from heartpatch.surrogate import corrected_fixed_point
from heartpatch.mechanics import GeneralizedAlpha
from heartpatch.metrics import uncertainty_record
from heartpatch.run import cycle_metrics, heartbeat_traces
from heartpatch.units import KPA_TO_MMHG

DATA = Path(__file__).resolve().parents[1] / "src" / "heartpatch" / "data"

#: a cheap but real beat: coarse BiV, P1, large steps
CASE = {
    "geometry": {"resolution": "coarse"},
    "numerics": {"degree": 1},
    "heartbeat": {"dt_active": 0.01, "dt_passive": 0.05, "dt_min": 1e-3},
}


def make_heartbeat(case=CASE, dynamics=None, cache=None):
    cfg = CaseConfig.model_validate(case)
    heart = build_heart(cfg, dynamics=dynamics, cache_dir=cache)
    circ = build_circulation(cfg)
    act = build_activation(cfg, circ.params)
    h = cfg.heartbeat
    hb = CoupledHeartbeat(
        heart.mechanics, heart.solver, heart.alpha, act, circ, TimeStepping(h.dt_active, h.dt_passive, h.dt_min)
    )
    return heart, hb


@pytest.fixture(scope="module")
def one_beat(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    heart, hb = make_heartbeat(cache=cache)
    hb.run(max_cycles=1)
    ckpt = tmp_path_factory.mktemp("ckpt") / "checkpoint.npz"
    hb.save(ckpt)
    return heart, hb, ckpt, cache


def test_volume_constraint_holds_at_every_step(one_beat):
    """The monolithic coupling: 3D cavity volume equals the 0D ventricular volume after every step."""
    _, hb, _, _ = one_beat
    r = hb.result
    X = np.asarray(r.states)
    for c, i in (("LV", V_V_L), ("RV", V_V_R)):
        V3 = np.asarray(r.V3d[c])
        assert np.allclose(V3[1:], X[1:, i], rtol=1e-7), c


def test_blood_volume_is_conserved(one_beat):
    """Total blood volume of the closed loop (0D compartments + 3D cavities) is constant over the beat."""
    _, hb, _, _ = one_beat
    traces = heartbeat_traces(hb)
    total = traces["blood_volume"]
    assert np.ptp(total) / total[0] < 1e-9


def test_a_beat_is_a_heartbeat(one_beat):
    """Valves open and close in order: filling, isovolumic contraction, ejection, relaxation; a real PV loop."""
    _, hb, _, _ = one_beat
    traces = heartbeat_traces(hb)
    sl = slice(hb.result.cycle_start_index[-1], len(traces["t"]))
    m = cycle_metrics(traces, sl)
    lv, rv = m["LV"], m["RV"]
    assert 20 < lv["sv_ml"] < 150
    assert 0.1 < lv["ef"] < 0.8
    assert 60 < lv["p_peak_mmhg"] < 200
    assert rv["p_peak_mmhg"] < lv["p_peak_mmhg"]
    assert lv["sw_j"] > 0.1 and rv["sw_j"] > 0
    # the aortic valve is open only while the LV pressure exceeds the aortic root pressure
    q_av, p_lv, p_ar = traces["q_av"], traces["p_LV"], traces["p_ar_sys"]
    open_ = q_av > 1e-3 * q_av.max()
    assert np.all(p_lv[open_] >= p_ar[open_] - 0.05)
    assert traces["p_LV"][sl].max() * KPA_TO_MMHG == pytest.approx(lv["p_peak_mmhg"], rel=1e-9)


def test_restart_reproduces_the_state(one_beat, tmp_path):
    """A checkpoint read into a fresh model restores u, pressures and 0D state; the next step is identical."""
    heart, hb, ckpt, cache = one_beat
    heart2, hb2 = make_heartbeat(cache=cache)
    hb2.load(ckpt)
    # the meshes may number their dofs differently (one was read from the cache): compare invariants
    assert heart2.mechanics.u.x.petsc_vec.norm() == pytest.approx(heart.mechanics.u.x.petsc_vec.norm(), rel=1e-12)
    V1, V2 = heart.mechanics.cavity_volumes(), heart2.mechanics.cavity_volumes()
    assert V2 == pytest.approx(V1, rel=1e-12)
    assert heart2.mechanics.pressures() == pytest.approx(heart.mechanics.pressures(), rel=1e-14)
    assert np.allclose(hb2.x, hb.x)
    # one more step from the checkpoint in both (the original continues without the predictor history)
    hb._previous = None
    hb.solver.invalidate_jacobian()
    hb.first_step = hb2.first_step
    t_save = hb.t
    hb.t = 0.0
    hb.step(0.01)
    hb2.step(0.01)
    assert heart2.mechanics.pressures()["LV"] == pytest.approx(heart.mechanics.pressures()["LV"], rel=1e-6)
    hb.t = t_save


def test_a_run_resumed_at_a_cycle_end_continues_as_the_uninterrupted_run(tmp_path):
    """A run stopped in its second cycle and resumed from the checkpoint of the first takes the same steps and
    reaches the same state, bit for bit, as the run not stopped: a cycle end is a restart point (no predictor
    history, a fresh tangent) and the residual's scale is the reference configuration's, not the first solve's
    state's. Shown where it mattered: the fibrotic tiny heart, large steps, single-precision factors; the two once
    parted at the 29th step (11 Newton iterations against 10), then took 16 steps against 17 to the cycle end."""
    from _cases import FAST_BEATS, tiny_case

    from heartpatch.config import load_case
    from heartpatch.run import beat, prepare_run

    path = tmp_path / "fibrotic.toml"
    beats = {**FAST_BEATS, "max_cycles": 2, "min_cycles": 2}
    numerics = {"degree": 1, "factor_precision": "single"}
    path.write_text(tiny_case("fibrotic", numerics=numerics, heartbeat=beats, infarct={"kappa": 10.7}))
    cfg = load_case(path)

    def stopped(k, t, phase):
        if k == 1 and t > 1.3:
            raise KeyboardInterrupt  # as a kill: the checkpoint of cycle 1 is all that is left

    whole = prepare_run(cfg, tmp_path / "whole")
    beat(whole)
    with pytest.raises(KeyboardInterrupt):
        beat(prepare_run(cfg, tmp_path / "killed"), progress=stopped)
    resumed = prepare_run(cfg, tmp_path / "killed")
    assert resumed.resumed and len(resumed.heartbeat.result.cycle_start_index) == 1
    beat(resumed)
    a, b = whole.heartbeat.result, resumed.heartbeat.result
    assert b.newton_iterations == a.newton_iterations and b.t == a.t
    assert np.array_equal(np.asarray(b.states), np.asarray(a.states))
    assert np.array_equal(b.p["LV"], a.p["LV"]) and np.array_equal(b.p["RV"], a.p["RV"])


def test_checkpoint_for_another_mesh_is_refused(one_beat, tmp_path):
    _, _, ckpt, cache = one_beat
    case = dict(CASE, numerics={"degree": 2})
    _, hb2 = make_heartbeat(case, cache=cache)
    with pytest.raises(ConfigError, match="checkpoint"):
        hb2.load(ckpt)


def test_failed_steps_are_cut_back_then_reported(tmp_path):
    """A Newton failure halves the step; below dt_min the run stops with where it failed."""
    heart, hb = make_heartbeat(cache=tmp_path)
    heart.solver.options.max_iterations = 1
    with pytest.raises(SolverError, match=r"heartbeat failed at t = .* \(cycle 1, phase"):
        hb.run(max_cycles=1)
    assert hb.result.step_cuts >= 1


def test_dynamic_mode_reduces_to_quasistatic_and_inertia_is_small(tmp_path):
    """Generalized-alpha: with vanishing density it is the quasi-static solution; with the myocardium's density,
    accelerating the wall from rest changes the early filling pressures by a fraction of a kPa (a few mmHg)."""
    runs = {}
    for name, dyn in (
        ("static", None),
        ("tiny", GeneralizedAlpha(rho=1e-14, rho_inf=0.8)),
        ("heart", GeneralizedAlpha(rho=1.055e-6, rho_inf=0.8)),
    ):
        heart, hb = make_heartbeat(dynamics=dyn, cache=tmp_path)
        for _ in range(6):
            hb.step(0.01)
        runs[name] = heart
    ps, pt, ph = (runs[k].mechanics.pressures() for k in ("static", "tiny", "heart"))
    for c in ("LV", "RV"):
        # mid-point evaluation of a nonlinear balance: equal to O(dt^2) (3 % when the loads lagged the stresses)
        assert pt[c] == pytest.approx(ps[c], rel=5e-3)
        assert abs(ph[c] - ps[c]) < 0.4  # kPa
        assert abs(ph[c] - ps[c]) > 1e-3  # but inertia is there
    assert np.abs(runs["heart"].mechanics.dynamics.v_n.x.array).max() > 0


def test_a_dynamic_run_starts_from_a_quasistatic_state_at_rest(one_beat):
    """A quasi-static checkpoint (no u_n, v_n, a_n) starts a dynamic run with the wall at rest in that state, and the
    first dynamic steps from it stay close to the quasi-static ones (inertia small, SPEC 3)."""
    _, _, ckpt, cache = one_beat
    heart_qs, hb_ref = make_heartbeat(cache=cache)
    hb_ref.load(ckpt)
    heart, hb = make_heartbeat(dynamics=GeneralizedAlpha(rho=1.055e-6, rho_inf=0.8), cache=cache)
    hb.load(ckpt)
    d = heart.mechanics.dynamics
    np.testing.assert_array_equal(heart.mechanics.u.x.array, heart_qs.mechanics.u.x.array)
    np.testing.assert_array_equal(d.u_n.x.array, heart.mechanics.u.x.array)
    assert not d.v_n.x.array.any() and not d.a_n.x.array.any()
    for c, p in heart_qs.mechanics.pressures().items():
        assert d.pressure_n(c, heart.mechanics.geometry.mesh).value == pytest.approx(p)
    for _ in range(3):
        hb.step(0.01)
        hb_ref.step(0.01)
    assert np.abs(d.v_n.x.array).max() > 0
    for c, p in hb_ref.mech.pressures().items():
        assert abs(hb.mech.pressures()[c] - p) < 0.4  # kPa, as from rest


def test_dynamic_runs_are_not_moved_between_cycles(tmp_path, monkeypatch):
    """The defect-corrected restart replaces the 0D state but not the wall's velocity: quasi-static only (in dynamic
    mode the next cycle failed at its first step, benchmarks/results/dynamics_coarse.md). Three non-periodic cycles
    of each mode, with the cycle itself stubbed out: only the quasi-static heartbeat asks for the correction."""
    calls = {}
    for name, dyn in (("static", None), ("dynamic", GeneralizedAlpha(rho=1.055e-6, rho_inf=0.8))):
        _, hb = make_heartbeat(dynamics=dyn, cache=tmp_path)
        calls[name] = 0

        def cycle(progress=None, hb=hb):
            hb._cycle_start_state = hb._cycle_end_state = hb.x.copy()
            hb.result.cycle_start_index.append(0)
            hb.result.periodicity_errors.append(1.0)

        def correct(history=(), move_ventricles=True, name=name):
            calls[name] += 1
            return {}

        monkeypatch.setattr(hb, "run_cycle", cycle)
        monkeypatch.setattr(hb, "correct_circulation", correct)
        hb.run(max_cycles=3, prefit=False, accelerate=True)
    assert calls == {"static": 2, "dynamic": 0}


def test_time_stepping_validation():
    with pytest.raises(ConfigError, match="dt_min <= dt_active <= dt_passive"):
        TimeStepping(dt_active=0.05, dt_passive=0.01)


def test_fit_elastance_recovers_a_known_ventricle():
    """The surrogate fit p = (E_min + (E_max - E_min) y) (V - V_u) recovers its parameters from a synthetic beat."""
    from heartpatch.circulation import y_v
    from heartpatch.surrogate import fit_elastance

    t = np.linspace(0, 1, 400)
    y = y_v(t, 0.2, 0.53, 1.0)
    V = 150e3 - 60e3 * np.sin(np.pi * np.clip((t - 0.25) / 0.35, 0, 1)) ** 2 + 5e3 * np.cos(3 * t)
    E_min, E_max, V_u = 1e-5, 3e-4, 80e3
    p = (E_min + (E_max - E_min) * y) * (V - V_u)
    fit = fit_elastance(t, p, V, y)
    assert fit == pytest.approx((E_min, E_max, V_u), rel=1e-6)


def test_the_surrogate_contracts_with_the_hearts_own_activation():
    """A ventricle whose elastance follows the calibrated alpha(t) (later and shorter than SPEC 7's y_v): the
    surrogate fitted with that activation's shape recovers it and predicts its pressures; the SPEC 7 shape
    (surrogate = "syspul", the rule before) can do neither."""
    from types import SimpleNamespace

    from heartpatch.activation import ActivationTable
    from heartpatch.circulation import SysPulModel
    from heartpatch.surrogate import activation_shape, fitted_surrogate

    act = ActivationTable.read_csv(DATA / "calibration" / "default" / "activation.csv", T=1.0)
    t = np.linspace(0, 1, 401)
    V = 150e3 - 60e3 * np.sin(np.pi * np.clip((t - 0.15) / 0.35, 0, 1)) ** 2 + 5e3 * np.cos(3 * t)
    law = {"LV": (1e-5, 3e-4, 80e3), "RV": (8e-6, 1.2e-4, 70e3)}
    p = {c: (E0 + (E1 - E0) * activation_shape(act, c)(t)) * (V - Vu) for c, (E0, E1, Vu) in law.items()}
    beat = SimpleNamespace(cycle_start_index=[0], t=list(t), p=p, V3d={"LV": V, "RV": V})
    circ = SysPulModel(ventricles="coupled")
    own = fitted_surrogate(circ, act, beat, shape="activation")
    for c in law:
        assert own.fits[c] == pytest.approx(law[c], rel=1e-6)
    x = np.zeros((t.size, 18))
    x[:, V_V_L] = x[:, V_V_R] = V
    np.testing.assert_allclose(own.ventricular_pressures(x, t)[:, 0], p["LV"], rtol=1e-6)
    old = fitted_surrogate(circ, act, beat, shape="syspul")
    assert np.max(np.abs(old.ventricular_pressures(x, t)[:, 0] - p["LV"])) > 0.1 * np.max(p["LV"])
    with pytest.raises(ValueError, match="surrogate activation"):
        fitted_surrogate(circ, act, beat, shape="elastance")


def test_corrected_fixed_point_is_exact_for_a_constant_defect():
    """If the expensive cycle map differs from the surrogate by a constant, one corrected step is its fixed point."""
    rng = np.random.default_rng(3)
    n = 6
    A = 0.5 * np.linalg.qr(rng.normal(size=(n, n)))[0]  # contractive surrogate
    b = rng.normal(size=n) + 5.0
    c = 0.3 * rng.normal(size=n)

    def S(y):
        return A @ y + b

    def F(y):
        return S(y) + c

    y_star = np.linalg.solve(np.eye(n) - A, b + c)
    y_k = y_star + rng.normal(size=n)
    y, cycles, err = corrected_fixed_point(S, y_k, F(y_k), tol=1e-13, max_cycles=500)
    np.testing.assert_allclose(y, y_star, rtol=1e-10)
    assert err < 1e-13 and cycles > 1


def test_corrected_fixed_point_secants_capture_a_linear_defect():
    """A defect that grows linearly along the direction an earlier cycle explored is learnt by the secant: with
    it the corrected step lands on the fixed point of the expensive map, without it it does not."""
    rng = np.random.default_rng(4)
    n = 6
    A = 0.4 * np.linalg.qr(rng.normal(size=(n, n)))[0]
    b = rng.normal(size=n) + 5.0
    c = 0.2 * rng.normal(size=n)
    m = 2.0 * rng.normal(size=n)
    y_k = rng.normal(size=n) + 3.0
    y_a = y_k + rng.normal(size=n)

    def S(y):
        return A @ y + b

    z_k = S(y_k) + c  # the linear part of the defect vanishes at y_k
    s = np.maximum(np.abs(z_k), 1e-3 * np.max(np.abs(z_k)))  # the method's scaling
    delta = (y_a - y_k) / s

    def F(y):  # defect c + M (y - y_k), M of rank one along the explored direction (in scaled components)
        return S(y) + c + s * m * (delta @ ((y - y_k) / s))

    M = s[:, None] * np.outer(m, delta / s)
    y_star = np.linalg.solve(np.eye(n) - A - M, b + c - M @ y_k)
    assert np.allclose(F(y_star), y_star)
    y1, *_ = corrected_fixed_point(S, y_k, z_k, history=[(y_a, F(y_a))], tol=1e-13, max_cycles=2000)
    y0, *_ = corrected_fixed_point(S, y_k, z_k, tol=1e-13, max_cycles=2000)
    np.testing.assert_allclose(y1, y_star, rtol=1e-9)
    assert np.max(np.abs(y0 - y_star) / np.abs(y_star)) > 1e-3


def test_prefit_keeps_blood_volume_and_starts_near_the_periodic_state(one_beat, tmp_path):
    """The PV prefit moves blood between compartments only, leaves the 3D cavities at the 0D ventricular volumes,
    and its first beat is closer to periodic than a beat from rest (SPEC 7 error; this uncalibrated P1 heart is far
    from the elastance shape: 2.4 against 3.0, the calibrated P2 hearts 0.21 against 4.5)."""
    _, hb_prefit, _, cache = one_beat
    info = hb_prefit.result.prefit
    assert info["method"] == "PV prefit" and "failed" not in info
    for E_min, E_max, V_u in info["elastance_fits"].values():
        assert 0 < E_min < E_max and V_u > 0
    _, hb = make_heartbeat(cache=cache)
    total0 = hb.circ.total_blood_volume(hb.x)
    hb.prefit_circulation()
    assert hb.circ.total_blood_volume(hb.x) == pytest.approx(total0, rel=1e-12)
    V = hb.mech.cavity_volumes()
    assert (V["LV"], V["RV"]) == pytest.approx((hb.x[V_V_L], hb.x[V_V_R]), rel=1e-8)
    _, rest = make_heartbeat(cache=cache)
    rest.run(max_cycles=1, prefit=False)
    assert hb_prefit.result.periodicity_errors[0] < 0.9 * rest.result.periodicity_errors[0]


def test_the_surrogate_predicts_how_far_a_beat_is_from_the_periodic_state(one_beat):
    """The periodicity part of the uncertainty (issue 14) is the larger of the last cycle's change and the distance
    to the periodic state the fitted 0D surrogate predicts (:meth:`CoupledHeartbeat.predicted_distance`). From the
    end of a first beat, two beats of the plain fixed-point iteration are run, then corrected beats to a state
    periodic to 1e-6, the reference: the prediction after each plain beat is within 0.8-1.5x the true distance of
    LV SV and EDV (measured: 1.11-1.14x, 3.98 mL and 1.70 mL of SV), and the uncertainty covers it."""
    _, _, ckpt, cache = one_beat
    _, hb = make_heartbeat(cache=cache)
    hb.load(ckpt, resume=True)

    def lv_metrics():
        tr, i0 = heartbeat_traces(hb), hb.result.cycle_start_index[-1]
        return cycle_metrics(tr, slice(i0, len(tr["t"])))["LV"]

    plain = []
    for _ in range(2):  # the plain iteration: each beat starts where the last ended
        hb.run_cycle()
        plain.append((lv_metrics(), *hb.predicted_distance()))
    history = []
    for _ in range(6):
        if hb.result.periodicity_errors[-1] < 1e-6:
            break
        hb.correct_circulation(history=history)
        history.append((hb._cycle_start_state, hb._cycle_end_state))
        hb.run_cycle()
    assert hb.result.periodicity_errors[-1] < 1e-6
    ref = lv_metrics()
    for k, (m, predicted, why) in enumerate(plain):
        assert not why
        for key in ("sv_ml", "edv_ml"):
            true = abs(ref[key] - m[key])
            assert true > 0.5, f"beat {k + 2} {key}: the test's premise, a beat well away from periodic"
            assert 0.8 * true < predicted["LV"][key] < 1.5 * true, (k, key, true, predicted["LV"][key])
    last, previous = plain[1][0], plain[0][0]
    u = uncertainty_record({"LV": last}, {"LV": previous}, predicted={"LV": plain[1][1]["LV"]})["LV"]
    assert all(u[key] >= abs(ref[key] - last[key]) for key in ("sv_ml", "edv_ml", "esv_ml"))


def test_periodicity_error_compares_with_the_corrected_start(one_beat):
    """After a correction moved the circulation and the 3D ventricles, the next cycle's periodicity error (SPEC 7)
    measures how far it ends from where it really started, 0D state and 3D cavity pressures, not from the
    previous cycle's end (which would count the correction itself as non-periodicity)."""
    _, _, ckpt, cache = one_beat
    _, hb = make_heartbeat(cache=cache)
    hb.load(ckpt, resume=True)
    hb.run_cycle()
    p_end = hb.mech.pressures()
    info = hb.correct_circulation(history=[], move_ventricles=True)
    assert info["ventricles_moved"]
    x0, p0 = hb.x.copy(), hb.mech.pressures()
    assert p0["LV"] != pytest.approx(p_end["LV"], rel=1e-3), "the correction moved the LV (the test's premise)"
    hb.run_cycle()
    r = hb.result
    now = (r.p["LV"][-1], r.p["RV"][-1])
    expected = hb.circ.periodicity_error(hb.x, x0, hb.t, now, (p0["LV"], p0["RV"]))
    assert r.periodicity_errors[-1] == pytest.approx(expected, rel=1e-12)


def test_a_wild_between_cycle_correction_is_rejected_not_applied(one_beat, monkeypatch):
    """The corrected surrogate's fixed point once put the RV at -1.5e44 mm^3 (a default-heart study run): a start
    that is not finite, has a non-positive volume or moves a ventricle by more than half its volume is retried
    without the secants and, still implausible, not applied: the next cycle starts where this one ended."""
    import heartpatch.surrogate as surrogate_mod
    from heartpatch.surrogate import implausible_start

    _, _, ckpt, cache = one_beat
    _, hb = make_heartbeat(cache=cache)
    hb.load(ckpt, resume=True)
    hb.run_cycle()
    z = hb.x.copy()
    volumes = {"LV": V_V_L, "RV": V_V_R}
    assert implausible_start(z, z, volumes) == ""
    bad = z.copy()
    bad[V_V_R] = -1.48e44
    assert "RV volume" in implausible_start(bad, z, volumes)
    bad[V_V_R] = np.nan
    assert "not finite" in implausible_start(bad, z, volumes)
    calls = []

    def wild(S, y_k, z_k, history=(), *args, **kw):
        calls.append(len(history))
        y = z_k.copy()
        y[V_V_R] = -1.48e44
        return y, 3, 0.0

    monkeypatch.setattr(surrogate_mod, "corrected_fixed_point", wild)
    cavities = hb.mech.cavity_volumes()
    info = hb.correct_circulation(history=[(z, z)], move_ventricles=True)
    assert calls == [1, 0] and "RV volume" in info["rejected"] and "without the secants" in info["rejected"]
    assert np.array_equal(hb.x, z) and hb.mech.cavity_volumes() == pytest.approx(cavities, rel=1e-12)


def test_quadratic_predictor_and_accelerated_solver_reach_the_same_states(tmp_path):
    """Filling from rest (a smooth load path): the quadratic predictor needs fewer Newton iterations than the
    linear one, alone and with the Anderson-accelerated solver, for the same states (to solver tolerance).

    The hearts are built one after the other from the mesh cache, so their dof orderings may differ: the
    displacements are compared as sorted values, with the volumes, pressures and the 0D state."""
    runs = {}
    for name, acceleration, predictor in (
        ("old", "none", "linear"),
        ("quadratic", "none", "quadratic"),
        ("new", "anderson", "quadratic"),
    ):
        heart, hb = make_heartbeat(cache=tmp_path)
        heart.solver.options.acceleration = acceleration
        hb.predictor = predictor
        its = sum(hb.step(0.01) for _ in range(12))
        m = heart.mechanics
        runs[name] = (its, np.sort(m.u.x.array), m.pressures(), m.cavity_volumes(), hb.x.copy())
    its_old, u_old, p_old, V_old, x_old = runs["old"]
    for name in ("quadratic", "new"):
        _, u, p, V, x = runs[name]
        assert np.abs(u - u_old).max() <= 1e-6 * np.abs(u_old).max()
        for c in ("LV", "RV"):
            assert p[c] == pytest.approx(p_old[c], rel=1e-6, abs=1e-8)
            assert V[c] == pytest.approx(V_old[c], rel=1e-8)
        assert np.allclose(x, x_old, rtol=1e-6, atol=1e-9)
    assert runs["quadratic"][0] < its_old


def test_a_first_beat_from_another_meshs_state_keeps_blood_and_starts_near_periodic(one_beat, tmp_path):
    """``heartbeat.start_state``: only the checkpoint's 0D state is read (its displacement here lies on another
    mesh, 1 mm away: a restart from it is refused), the heart at rest is inflated to its ventricular volumes, the
    rest of the loop takes the state as it is with its total blood volume, and the beat that follows a beat ends
    closer to periodic than the first beat after the PV prefit (SPEC 7 error)."""
    from heartpatch.run import start_from_state

    _, beaten, ckpt, cache = one_beat
    with np.load(ckpt) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["u__X"] = arrays["u__X"] + 1.0  # "another mesh"
    other = tmp_path / "other_mesh.npz"
    np.savez(other, **arrays)
    y = arrays["state__x"]
    _, hb = make_heartbeat(cache=cache)
    with pytest.raises(ConfigError, match="does not match this mesh"):
        hb.load(other)
    info = start_from_state(hb, other)
    assert info["method"] == "start state" and not hb.at_rest and hb.first_step
    V = hb.mech.cavity_volumes()
    assert (V["LV"], V["RV"]) == pytest.approx((y[V_V_L], y[V_V_R]), rel=1e-6)
    assert (hb.x[V_V_L], hb.x[V_V_R]) == (V["LV"], V["RV"])  # the 0D model holds the 3D volumes
    assert hb.circ.total_blood_volume(hb.x) == pytest.approx(hb.circ.total_blood_volume(y), rel=1e-12)
    others = [i for i in range(y.size) if i not in (V_V_L, V_V_R)]
    assert np.allclose(np.delete(hb.x, [V_V_L, V_V_R]), np.delete(y, [V_V_L, V_V_R]), rtol=1e-3) and others
    hb.run(max_cycles=1)
    assert hb.result.prefit["method"] == "start state"  # no PV prefit on top
    assert hb.result.periodicity_errors[0] < 0.5 * beaten.result.periodicity_errors[0]
    bad = tmp_path / "short.npz"
    arrays["state__x"] = y[:-1]
    np.savez(bad, **arrays)
    with pytest.raises(ConfigError, match="0D state has"):
        start_from_state(make_heartbeat(cache=cache)[1], bad)


def test_a_case_with_a_start_state_begins_there(one_beat, tmp_path):
    """``heartbeat.start_state`` in a case: the run begins from that 0D state (no PV prefit) unless it resumes its
    own checkpoint; a dynamic case needs its quasi-static lead-in for it."""
    from heartpatch.run import prepare_run

    _, _, ckpt, cache = one_beat
    case = {**CASE, "heartbeat": {**CASE["heartbeat"], "start_state": str(ckpt)}}
    run = prepare_run(CaseConfig.model_validate(case), tmp_path / "run", resume=False)
    assert run.heartbeat.result.prefit["method"] == "start state" and not run.heartbeat.at_rest
    with pytest.raises(ValueError, match="lead_in"):
        CaseConfig.model_validate({**case, "heartbeat": {**case["heartbeat"], "mode": "dynamic", "lead_in": "none"}})
