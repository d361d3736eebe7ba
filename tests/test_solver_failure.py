"""Solver failure (issue 7): a failing solve (Newton divergence, NaN/Inf, an inverted element, a non-positive
cavity volume) cuts the step back; if it persists the run stops with exit code 3 saying where (cycle, time,
phase), with the last good state saved.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from _cases import TINY, check, cli, stray_temporaries, write
from heartpatch.errors import SolverError


# ==============================================================================================================
# Solver failure: cut-back, then a clean stop that says where, with the last good state kept
# ==============================================================================================================
@pytest.fixture(scope="module")
def heart(biv_coarse, mesh_cache):
    """The tiny case's heart on the coarse BiV, which build_heart reads from the session cache."""
    from heartpatch.config import CaseConfig
    from heartpatch.heart import build_heart

    cfg = CaseConfig.model_validate({"geometry": {"resolution": "coarse"}, "numerics": {"degree": 1}})
    return build_heart(cfg, cache_dir=mesh_cache)


def fresh_heartbeat(heart, dt_min=1e-3):
    """A heartbeat from the unloaded state on the shared heart."""
    from heartpatch.config import CaseConfig
    from heartpatch.heartbeat import CoupledHeartbeat, TimeStepping
    from heartpatch.heart import build_activation, build_circulation

    mech = heart.mechanics
    mech.u.x.array[:] = 0.0
    mech.u.x.scatter_forward()
    mech.set_pressures({c: 0.0 for c in mech.cavities})
    heart.solver.invalidate_jacobian()
    cfg = CaseConfig()
    circ = build_circulation(cfg)
    act = build_activation(cfg, circ.params)
    return CoupledHeartbeat(mech, heart.solver, heart.alpha, act, circ, TimeStepping(0.01, 0.05, dt_min))


def test_transient_inversion_is_cut_back_and_persistent_nan_stops_cleanly(heart, monkeypatch):
    """An element inverting on the first two tries halves the step twice, then the step grows back; NaN in the
    state from t = 0.1 s on is cut back to dt_min, then reported with cycle, time and phase, the state
    restored to the last converged step."""
    hb = fresh_heartbeat(heart)
    mech = hb.mech
    calls = {"n": 0}
    min_jacobian = mech.min_jacobian

    def inverting():
        calls["n"] += 1
        return -0.5 if calls["n"] <= 2 else min_jacobian()

    monkeypatch.setattr(mech, "min_jacobian", inverting)
    predict = hb._predict

    def nan_state(dt):
        predict(dt)
        if hb.t >= 0.1:
            mech.u.x.array[7] = np.nan

    monkeypatch.setattr(hb, "_predict", nan_state)
    good = {}

    def progress(t, phase):
        good.update(t=t, u=mech.u.x.array.copy(), p=mech.pressures(), x=hb.x.copy())

    with pytest.raises(SolverError) as info:
        hb.run_cycle(progress)
    msg = str(info.value)
    where = re.match(r"heartbeat failed at t = ([\d.]+) s \(cycle 1, phase: \w+\) even with dt = ([\d.e+-]+) s", msg)
    assert where, msg
    t_failed, dt_failed = float(where[1]), float(where[2])
    assert dt_failed < 2e-3 and abs(t_failed - (hb.t + dt_failed)) < 1e-4  # the last try: dt cut to ~dt_min
    assert "(cycle 1, phase: " in msg and "NaN/Inf in the residual" in msg
    t = np.asarray(hb.result.t)
    assert np.allclose(np.diff(t[:3]), [0.0125, 0.025])  # cut to a quarter, then doubled back after success
    assert hb.result.step_cuts >= 2 + 5  # 2 for the inversion, then 0.0325 s halved down to ~dt_min
    # the last good state, not a half-failed one, is what the heartbeat holds (and a checkpoint would save)
    assert hb.t == good["t"] == t[-1] and 0.1 <= hb.t < 0.2
    assert np.array_equal(mech.u.x.array, good["u"]) and np.all(np.isfinite(mech.u.x.array))
    assert mech.pressures() == good["p"] and np.array_equal(hb.x, good["x"])


def test_non_positive_cavity_volume_stops_with_where(heart, monkeypatch):
    hb = fresh_heartbeat(heart, dt_min=0.01)
    volumes = hb.mech.cavity_volumes
    in_step = {"on": False}
    step = hb.step

    def stepping(dt):
        in_step["on"] = True
        try:
            return step(dt)
        finally:
            in_step["on"] = False

    monkeypatch.setattr(hb, "step", stepping)
    monkeypatch.setattr(hb.mech, "cavity_volumes", lambda: {"LV": 1.0e5, "RV": -1.0} if in_step["on"] else volumes())
    with pytest.raises(
        SolverError,
        match=r"heartbeat failed at t = 0\.0\d+ s \(cycle 1, phase: .*\) even with "
        r"dt = .*: a cavity volume became non-positive",
    ):
        hb.run_cycle()
    assert hb.t == 0.0 and hb.result.step_cuts == 3  # 0.05 -> 0.025 -> 0.0125 (< 2 dt_min: give up)


def test_diverging_run_exits_3_saying_where_and_keeps_the_last_good_state(tmp_path, env):
    """Newton limited to one iteration cannot converge: the step is cut back, then the run stops (exit 3) with
    cycle, time and phase; failure.json and the last good state are written, no metrics, no temporaries."""
    case = write(
        tmp_path / "diverge.toml",
        TINY.replace("degree = 1\n", "degree = 1\nmax_iterations = 1\n").replace("dt_min = 0.001", "dt_min = 0.005"),
    )
    out = tmp_path / "out"
    r = cli("run", case, "--out", out, env=env)
    assert r.returncode == 3, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.stderr
    assert "heartbeat failed at t = " in errors[0] and "(cycle 1, phase: " in errors[0]
    assert "Newton did not converge in 1 iterations" in errors[0]
    assert "Last good state (cycle 1, t = 0.0000 s" in errors[0] and str(out / "failed_state.npz") in errors[0]
    failure = json.loads((out / "failure.json").read_text())
    assert failure["status"] == "failed" and failure["last_good_state"]["cycle"] == 1
    assert failure["step_cuts"] == 4  # 0.05 s halved four times, below 2 dt_min = 0.01 s
    assert failure["provenance"]["config"]["numerics"]["max_iterations"] == 1
    assert not (out / "metrics.json").exists() and stray_temporaries(out) == []
    _, _, exc = check(case, "--restart", out / "failed_state.npz")
    assert "is the last good state of a failed run" in str(exc)
