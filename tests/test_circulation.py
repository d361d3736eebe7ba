"""Tests of the closed-loop 0D circulation "syspul" (SPEC 7): conservation, valves, periodicity, time-step
convergence, exact Jacobians, the 3D-coupling interface, physiological plausibility and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from heartpatch.circulation import (
    IDX,
    N_STATE,
    PRESSURE_NAMES,
    STATE_NAMES,
    SysPulModel,
    SysPulParameters,
    ValveLaw,
    integrate,
    y_at,
    y_v,
)
from heartpatch.errors import ConfigError
from heartpatch.units import KPA_TO_MMHG, MM3_TO_ML

P0 = SysPulParameters()


@pytest.fixture(scope="module")
def periodic_run():
    """The 0D-only heart run to its periodic state (SPEC 7 default tolerance), dt = 1 ms, diode valves."""
    model = SysPulModel()
    return integrate(model, model.initial_state(), dt=1e-3, until_periodic=True, tol=1e-3, max_cycles=40)


@pytest.fixture(scope="module")
def short_run():
    """Two cycles of the 0D-only heart at dt = 2 ms (source of p_v(t) for the coupled-mode tests)."""
    model = SysPulModel()
    return integrate(model, model.initial_state(), dt=2e-3, n_cycles=2)


def _interp_p_v(result):
    """p_v(t) by linear interpolation of a run's ventricular pressure trace (exact at its time steps)."""
    t, pv = result.t, result.p_v
    return lambda s: np.array([np.interp(s, t, pv[:, 0]), np.interp(s, t, pv[:, 1])])


# ------------------------------------------------------------------------------------------------ parameters


def test_default_parameters_follow_spec():
    R = 120e-6
    assert P0.C_ar_sys == pytest.approx(1.0311433159 / R)
    assert P0.Z_ar_sys == pytest.approx(R / 20)
    assert P0.C_ven_sys == pytest.approx(30 * P0.C_ar_sys)
    assert P0.R_ar_pul == pytest.approx(R / 8)
    assert P0.C_ar_pul == pytest.approx(0.3 / (R / 8))
    assert P0.C_ven_pul == pytest.approx(2.5 * P0.C_ar_pul)
    assert len(STATE_NAMES) == N_STATE == 18


@pytest.mark.parametrize(
    "override, field",
    [
        ({"R_ar_sys": -1.0}, "R_ar_sys"),
        ({"t_es": 1.2}, "t_es"),
        ({"t_es": 0.9}, "t_es"),
        ({"E_v_max_l": 1e-6}, "E_v_max_l"),
        ({"R_valve_max": 1e-7}, "R_valve_max"),
        ({"L_ven_sys": -1.0}, "L_ven_sys"),
    ],
)
def test_parameter_validation_names_the_field(override, field):
    with pytest.raises(ConfigError, match=field):
        SysPulParameters.from_dict(override)


def test_unknown_parameter_and_bad_options():
    with pytest.raises(ConfigError, match="R_art_sys"):
        SysPulParameters.from_dict({"R_art_sys": 1.0})
    with pytest.raises(ConfigError, match="diode, smooth"):
        ValveLaw("ideal")
    with pytest.raises(ConfigError, match="elastance, coupled"):
        SysPulModel(ventricles="windkessel")
    model = SysPulModel()
    with pytest.raises(ConfigError, match="dt"):
        integrate(model, model.initial_state(), dt=3e-3, n_cycles=1)  # 1 s / 3 ms is not whole


def test_activation_curves():
    """SPEC 7 activation: atrial twitch on [0, 2 t_ed] peaking at t_ed, ventricular twitch from t_ed lasting
    1.8 (t_es - t_ed) and peaking halfway; both T-periodic and within [0, 1]."""
    t_ed, t_es, T = P0.t_ed, P0.t_es, P0.T
    assert y_at(0.0, t_ed, T) == pytest.approx(0.0)
    assert y_at(t_ed, t_ed, T) == pytest.approx(1.0)
    assert y_at(2 * t_ed + 1e-9, t_ed, T) == 0.0
    t_peak = t_ed + 0.9 * (t_es - t_ed)
    assert y_v(t_peak, t_ed, t_es, T) == pytest.approx(1.0)
    assert y_v(t_ed - 1e-6, t_ed, t_es, T) == 0.0
    assert y_v(t_ed + 1.8 * (t_es - t_ed) + 1e-6, t_ed, t_es, T) == 0.0
    t = np.linspace(0, T, 501)
    for y in (y_at(t, t_ed, T), y_v(t, t_ed, t_es, T)):
        assert np.all((y >= 0) & (y <= 1))
    np.testing.assert_allclose(y_at(t + 3 * T, t_ed, T), y_at(t, t_ed, T), atol=1e-12)
    np.testing.assert_allclose(y_v(t + 3 * T, t_ed, t_es, T), y_v(t, t_ed, t_es, T), atol=1e-12)


# ------------------------------------------------------------------------------------------------ conservation


@pytest.mark.parametrize("kind", ["diode", "smooth"])
def test_blood_volume_conserved_elastance(kind):
    model = SysPulModel(valve=ValveLaw(kind))
    res = integrate(model, model.initial_state(), dt=2e-3, n_cycles=4)
    V = res.total_blood_volume()
    assert np.max(np.abs(V - V[0])) / V[0] < 1e-12
    # and it is not trivially constant: the compartments exchange a stroke volume every beat
    assert np.ptp(res.volumes()["V_v_l"]) > 30e3


@pytest.mark.parametrize("kind", ["diode", "smooth"])
def test_blood_volume_conserved_coupled(kind):
    """Coupled mode with a prescribed, analytic p_v(t) (not from a 0D run): the 0D ventricular volumes follow the
    flux balance and the total volume (3D cavities = 0D V_v included) stays constant."""
    model = SysPulModel(valve=ValveLaw(kind), ventricles="coupled")

    def p_v(t):
        y = y_v(t, P0.t_ed, P0.t_es, P0.T)
        return np.array([0.8 + 15.0 * y, 0.3 + 3.5 * y])  # kPa: ~6 -> ~118 mmHg LV, ~2 -> ~29 mmHg RV

    res = integrate(model, model.initial_state(V_v=(110e3, 90e3)), dt=2e-3, n_cycles=3, p_v=p_v)
    V = res.total_blood_volume()
    assert np.max(np.abs(V - V[0])) / V[0] < 1e-12
    np.testing.assert_allclose(res.pressures()["p_v_l"], [p_v(s)[0] for s in res.t])
    assert np.ptp(res.volumes()["V_v_l"]) > 10e3  # the prescribed pressure ejects blood


# ------------------------------------------------------------------------------------------------ valves


def test_valve_flows_forward_when_open_negligible_when_closed(periodic_run):
    res, P = periodic_run, periodic_run.model.params
    sl = res.cycle_slice(-1)
    p, q = res.pressures(), res.flows()
    valves = {
        "q_mv": ("p_at_l", "p_v_l"),
        "q_av": ("p_v_l", "p_ar_sys"),
        "q_tv": ("p_at_r", "p_v_r"),
        "q_pv": ("p_v_r", "p_ar_pul"),
    }
    open_ = {}
    for name, (up, down) in valves.items():
        dp, flow = p[up][sl] - p[down][sl], q[name][sl]
        is_open = dp > 0
        open_[name] = is_open
        assert 0.1 < is_open.mean() < 0.9, f"{name} must open and close during the cycle"
        assert np.all(flow[is_open] > 0), f"{name} open but not forward"
        np.testing.assert_allclose(flow[is_open], dp[is_open] / P.R_valve_min, rtol=1e-6)  # diode: open law
        peak = flow.max()
        assert peak > 100e3  # > 100 mL/s through an open valve
        assert np.max(np.abs(flow[~is_open])) < 1e-4 * peak, f"{name} leaks when closed"
        assert np.max(np.abs(flow[~is_open])) <= np.max(np.abs(dp[~is_open])) / P.R_valve_max * (1 + 1e-6)
    # never a shunt: inflow and outflow valves of a ventricle are not open together; isovolumic phases exist
    for q_in, q_out in (("q_mv", "q_av"), ("q_tv", "q_pv")):
        assert not np.any(open_[q_in] & open_[q_out])
        assert np.any(~open_[q_in] & ~open_[q_out])


@pytest.mark.parametrize("kind", ["diode", "smooth"])
def test_valve_law_derivative_and_monotonicity(kind):
    law = ValveLaw(kind, eps=0.01)
    R_lo, R_hi = P0.R_valve_min, P0.R_valve_max
    dp = np.concatenate([np.linspace(-0.5, -0.003, 40), np.linspace(0.003, 0.5, 40), np.linspace(-0.05, 0.15, 61)])
    dp = dp[np.abs(dp) > 1e-6] if kind == "diode" else dp  # the diode has a kink at 0
    q = np.array([law.flow(d, R_lo, R_hi)[0] for d in dp])
    dq = np.array([law.flow(d, R_lo, R_hi)[1] for d in dp])
    h = 1e-7
    dq_fd = np.array([(law.flow(d + h, R_lo, R_hi)[0] - law.flow(d - h, R_lo, R_hi)[0]) / (2 * h) for d in dp])
    np.testing.assert_allclose(dq, dq_fd, rtol=1e-6)
    assert np.all(dq > 0)  # q(dp) increasing: unique valve flow for every pressure drop
    np.testing.assert_allclose(q, dp / law.resistance(dp, R_lo, R_hi))
    # far from the transition both laws are the diode
    assert law.flow(-1.0, R_lo, R_hi)[0] == pytest.approx(-1.0 / R_hi, rel=1e-6)
    assert law.flow(1.0, R_lo, R_hi)[0] == pytest.approx(1.0 / R_lo, rel=1e-6)


# ------------------------------------------------------------------------------------------------ periodicity


def test_periodic_state_reached(periodic_run):
    res = periodic_run
    assert res.periodic
    assert res.n_cycles <= 25
    assert res.periodicity_errors[-1] < 1e-3 <= res.periodicity_errors[0]
    assert res.periodicity_errors[-1] < res.periodicity_errors[-2] < res.periodicity_errors[-3]
    # independent check: one more cycle from the periodic state changes the pressures by less than the tolerance
    model = res.model
    again = integrate(model, res.states[-1], t0=res.t[-1], dt=1e-3, n_cycles=1)
    a = model.pressures(again.states[-1], again.t[-1])
    b = model.pressures(res.states[-1], res.t[-1])
    for k in PRESSURE_NAMES:
        assert abs(a[k] - b[k]) <= 1e-3 * max(abs(b[k]), 0.133322), k


def test_metrics_converge_in_dt(periodic_run):
    """Halving the time step (2 ms -> 1 ms) changes the periodic-state metrics by far less than 1 %."""
    model = SysPulModel()
    coarse = integrate(model, model.initial_state(), dt=2e-3, until_periodic=True, max_cycles=40)
    fine_m, coarse_m = periodic_run.ventricle_metrics(), coarse.ventricle_metrics()
    for side in ("LV", "RV"):
        f, c = fine_m[side], coarse_m[side]
        for attr in ("sv_ml", "edv_ml", "esv_ml", "sw_j", "p_peak_mmhg"):
            assert getattr(c, attr) == pytest.approx(getattr(f, attr), rel=1e-2), (side, attr)


def test_physiological_values_at_periodic_state(periodic_run):
    m = periodic_run.ventricle_metrics()
    lv, rv = m["LV"], m["RV"]
    print(f"\n0D heart, periodic after {periodic_run.n_cycles} cycles:")
    for side, v in m.items():
        print(
            f"  {side}: EDV {v.edv_ml:.1f} mL, ESV {v.esv_ml:.1f} mL, SV {v.sv_ml:.1f} mL, EF {v.ef:.3f}, "
            f"SW {v.sw_j:.3f} J, peak {v.p_peak_mmhg:.1f} mmHg"
        )
    assert 80 < lv.p_peak_mmhg < 180
    assert 15 < rv.p_peak_mmhg < 60
    assert 30 < lv.sv_ml < 150 and 30 < rv.sv_ml < 150
    assert 0.3 < lv.ef < 0.8
    assert 0 < lv.esv_ml < lv.edv_ml and 0 < rv.esv_ml < rv.edv_ml
    assert lv.sw_j > rv.sw_j > 0
    # in a periodic closed loop both ventricles eject the same volume
    assert lv.sv_ml == pytest.approx(rv.sv_ml, rel=5e-3)
    p = periodic_run.pressures()
    sl = periodic_run.cycle_slice(-1)
    assert 40 < p["p_ar_sys"][sl].min() * KPA_TO_MMHG < p["p_ar_sys"][sl].max() * KPA_TO_MMHG < 160


# ------------------------------------------------------------------------------------------------ Jacobians


def _random_step(model, rng):
    x0 = model.initial_state()
    scale = np.abs(x0) + model._scale
    x_n = x0 + 0.05 * scale * rng.standard_normal(N_STATE)
    x_np1 = x_n + 0.05 * scale * rng.standard_normal(N_STATE)
    p_v = np.array([2.0, 0.8]) + rng.uniform(0, 10, 2) if model.coupled else None
    return x_n, x_np1, p_v


def _check_jacobian_fd(model, x_np1, x_n, t_n, dt, theta, p_v, rel_h=1e-6):
    """Exact step Jacobian vs central finite differences of the step residual.

    Entry-wise: |J - J_fd| <= 1e-6 |J| + the round-off level of the central difference of row i w.r.t. x_j,
    1e-14 (sum of the magnitudes of the row's terms) / h_j.
    """
    J = model.jacobian(x_np1, x_n, t_n, dt, theta, p_v=p_v)
    h = rel_h * (np.abs(x_np1) + model._scale)
    J_fd = np.empty_like(J)
    for j in range(N_STATE):
        e = np.zeros(N_STATE)
        e[j] = h[j]
        J_fd[:, j] = (
            model.residual(x_np1 + e, x_n, t_n, dt, theta, p_v=p_v)
            - model.residual(x_np1 - e, x_n, t_n, dt, theta, p_v=p_v)
        ) / (2 * h[j])
    terms = model.m * (np.abs(x_np1) + np.abs(x_n)) / dt + np.abs(J) @ np.abs(x_np1)
    noise = 1e-14 * terms[:, None] / h[None, :]
    bad = np.abs(J - J_fd) > 1e-6 * np.abs(J) + noise
    assert not bad.any(), [(STATE_NAMES[i], STATE_NAMES[j], J[i, j], J_fd[i, j]) for i, j in zip(*np.nonzero(bad))]
    return J


@pytest.mark.parametrize("mode", ["elastance", "coupled"])
@pytest.mark.parametrize("kind", ["diode", "smooth"])
def test_jacobian_matches_finite_differences(mode, kind):
    rng = np.random.default_rng(1234)
    params = SysPulParameters(L_ven_sys=0.3e-6, I_ar_sys=0.1e-6)  # exercise every inertance path too
    model = SysPulModel(params, valve=ValveLaw(kind, eps=0.05), ventricles=mode)
    dt = 1e-3
    for trial in range(5):
        t_n = rng.uniform(0, 2.0)
        theta = (0.5, 1.0)[trial % 2]
        x_n, x_np1, p_v = _random_step(model, rng)
        _check_jacobian_fd(model, x_np1, x_n, t_n, dt, theta, p_v)
        if mode == "coupled":
            B = model.residual_p_v_derivative(x_np1, x_n, t_n, dt, theta, p_v=p_v)
            B_fd = np.empty_like(B)
            for j in range(2):
                e = np.zeros(2)
                e[j] = 1e-6
                B_fd[:, j] = (
                    model.residual(x_np1, x_n, t_n, dt, theta, p_v=p_v + e)
                    - model.residual(x_np1, x_n, t_n, dt, theta, p_v=p_v - e)
                ) / 2e-6
            np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-6 * np.abs(B).max())


def test_jacobian_in_smooth_valve_transition():
    """FD check with the aortic valve inside its tanh transition (the stiff part of the smooth law)."""
    model = SysPulModel(valve=ValveLaw("smooth", eps=0.01))
    x_n = model.initial_state()
    t_n, dt = 0.349, 1e-3
    _, _, E_v_l, _ = model.elastances(t_n + dt)
    x = x_n.copy()
    for dp in (-0.015, 0.004, 0.03, 0.07):  # kPa across the transition
        x[IDX["V_v_l"]] = (x[IDX["p_ar_sys"]] + dp) / E_v_l + P0.V_v_l_u
        J = _check_jacobian_fd(model, x, x_n, t_n, dt, 0.5, None, rel_h=1e-8)
        slope = J[IDX["q_av"], IDX["p_ar_sys"]]  # dq_av / dp_ar_sys: neither closed nor open in the transition
        assert abs(slope * P0.R_valve_max - 1) > 0.05 and abs(slope * P0.R_valve_min - 1) > 0.05, dp


# ------------------------------------------------------------------------------------------------ coupling


@pytest.mark.parametrize("kind", ["diode", "smooth"])
@pytest.mark.parametrize(
    "t_cycle, h",
    [(0.1, 1e-2), (0.24, 0.1), (0.4, 1e-2), (0.6, 0.1)],
    ids=["filling", "isovolumic-contraction", "ejection", "isovolumic-relaxation"],
)
def test_coupled_dV_dp_matches_finite_differences(short_run, kind, t_cycle, h):
    model = SysPulModel(valve=ValveLaw(kind), ventricles="coupled")
    dt = 2e-3
    i = int(round((P0.T + t_cycle) / dt))  # second cycle
    x_n, t_n, p_v = short_run.states[i], short_run.t[i], short_run.p_v[i + 1]
    step = model.coupled_step(x_n, t_n, dt, p_v)
    fd = np.empty((2, 2))
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd[:, j] = (model.coupled_step(x_n, t_n, dt, p_v + e).V_v - model.coupled_step(x_n, t_n, dt, p_v - e).V_v) / (
            2 * h
        )
    np.testing.assert_allclose(step.dV_dp, fd, rtol=0, atol=1e-6 * np.abs(step.dV_dp).max())
    assert np.all(np.diag(step.dV_dp) < 0)  # a higher cavity pressure pushes blood out of the ventricle
    # the returned volumes satisfy the theta-weighted flux balance
    x1 = step.state_np1
    q_in_out = lambda x: np.array([x[IDX["q_mv"]] - x[IDX["q_av"]], x[IDX["q_tv"]] - x[IDX["q_pv"]]])  # noqa: E731
    V_n = x_n[[IDX["V_v_l"], IDX["V_v_r"]]]
    np.testing.assert_allclose(step.V_v, V_n + dt * (0.5 * q_in_out(x1) + 0.5 * q_in_out(x_n)), rtol=1e-12)


def test_coupled_mode_reproduces_elastance_run(short_run):
    """Driving the coupled mode with the p_v(t) of an elastance run gives back that run's ventricular volumes."""
    model = SysPulModel(ventricles="coupled")
    res = integrate(model, short_run.states[0], dt=2e-3, n_cycles=2, p_v=_interp_p_v(short_run))
    for name in ("V_v_l", "V_v_r"):
        ref = short_run.states[:, IDX[name]]
        assert np.max(np.abs(res.states[:, IDX[name]] - ref)) / np.max(ref) < 1e-8, name
    np.testing.assert_allclose(res.states, short_run.states, rtol=1e-7, atol=1e-6)
    # the metrics agree as well
    a, b = res.ventricle_metrics()["LV"], short_run.ventricle_metrics()["LV"]
    assert a.sv_ml == pytest.approx(b.sv_ml, rel=1e-8)


def test_coupled_step_first_step_and_input_checks():
    model = SysPulModel(ventricles="coupled")
    x0 = model.initial_state(V_v=(120e3, 100e3))
    step = model.coupled_step(x0, 0.0, 1e-3, np.array([0.6, 0.1]), theta=1.0)
    assert step.V_v.shape == (2,) and step.dV_dp.shape == (2, 2)
    # backward Euler: V^{1} = V^0 + dt (q_in - q_out)^1
    x1 = step.state_np1
    assert step.V_v[0] == pytest.approx(120e3 + 1e-3 * (x1[IDX["q_mv"]] - x1[IDX["q_av"]]), rel=1e-13)
    with pytest.raises(ValueError):
        model.step(x0, 0.0, 1e-3)  # coupled mode without p_v
    with pytest.raises(ValueError):
        SysPulModel().coupled_step(x0, 0.0, 1e-3, np.array([0.6, 0.1]))


# ------------------------------------------------------------------------------------------------ CLI


def test_cli_circulation(tmp_path):
    from typer.testing import CliRunner

    from heartpatch.cli import app

    out = tmp_path / "circ"
    result = CliRunner().invoke(
        app, ["circulation", "--cycles", "2", "--dt", "5e-3", "--valve", "smooth", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "EDV" in result.output and "stroke work" in result.output
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["cycles"] == 2 and len(doc["periodicity_errors"]) == 2
    assert (out / "pv_loops.png").stat().st_size > 1000
    data = np.genfromtxt(out / "traces.csv", delimiter=",", names=True)
    assert data["t_s"][-1] == pytest.approx(2.0)
    last = data["t_s"] >= 1.0 - 1e-9
    V = data["V_v_l_mL"][last]
    assert doc["LV"]["sv_ml"] == pytest.approx(V.max() - V.min(), rel=1e-6)
    assert doc["LV"]["p_peak_mmhg"] == pytest.approx(data["p_v_l_mmHg"][last].max(), rel=1e-6)
    assert doc["LV"]["sv_ml"] == pytest.approx(doc["LV"]["sv_mm3"] * MM3_TO_ML)

    bad = CliRunner().invoke(app, ["circulation", "--valve", "ideal", "--out", str(out)])
    assert bad.exit_code != 0


def test_a_valve_event_is_found_and_an_opening_located_inside_the_step_that_crosses_it(periodic_run):
    """``valve_event``: a step across a valve opening (closed at t_n, open at t_n+1) is an event, and the opening
    time extrapolated from the closed-side pressure drop lies where a 100x finer integration puts it (1 ms steps:
    within 0.04 of the step); a closure is an event without a location; a step without either is none. The step
    policy (``TimeStepping.landing``) takes the located fraction (at least ``event_dt``), halves where it is unknown
    or at the step's end, and keeps a step once it is at most ``event_dt`` long."""
    from heartpatch.circulation import Q_AV, Q_MV, Q_PV, Q_TV
    from heartpatch.timestepping import TimeStepping

    res, model = periodic_run, periodic_run.model
    X, t = res.states, res.t
    dt = t[1] - t[0]
    for q in (Q_MV, Q_AV, Q_TV, Q_PV):
        k = int(np.flatnonzero((X[1:-1, q] <= 0.0) & (X[2:, q] > 0.0))[-1]) + 1  # step k -> k+1 opens valve q
        event, f = model.valve_event(X[k - 1], X[k], X[k + 1], dt, dt)
        sub, s = [X[k]], X[k]  # the same step, 100x finer: where q turns positive
        for j in range(100):
            s, _ = model.step(s, t[k] + j * dt / 100, dt / 100)
            sub.append(s)
        true = np.flatnonzero(np.asarray(sub)[:, q] > 0.0)[0] / 100
        assert event and 0.0 <= f <= 1.0 and abs(f - true) < 0.1, (q, f, true)
        assert model.valve_event(X[k - 2], X[k - 1], X[k], dt, dt) == (False, None)  # closed throughout
        c = int(np.flatnonzero((X[1:-1, q] > 0.0) & (X[2:, q] <= 0.0))[-1]) + 1  # step c -> c+1 closes it
        assert model.valve_event(X[c - 1], X[c], X[c + 1], dt, dt) == (True, None)
    steps = TimeStepping(dt_active=0.01, dt_passive=0.02, dt_min=1e-4)
    assert steps.event_dt == pytest.approx(0.00125)
    assert steps.landing(0.4, 0.01) == pytest.approx(0.004)
    assert steps.landing(None, 0.01) == steps.landing(0.95, 0.01) == pytest.approx(0.005)
    assert steps.landing(0.05, 0.01) == pytest.approx(0.00125)  # the opening held in event_dt
    assert steps.landing(None, 0.00125) is None  # short enough
