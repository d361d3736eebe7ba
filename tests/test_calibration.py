"""Calibration of the healthy heart (SPEC 8): Klotz EDPVR, passive fit, activation inverse, stored default.

The fits run on the coarse BiV with P1 elements (2k dofs): the physics of the fit does not depend on the
element, and P1 keeps every inflation at ~2 s.
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from heartpatch.activation import ActivationTable, SystolicTwitch
from heartpatch.calibration import (
    CALIBRATION_ROOT,
    KLOTZ_A_N,
    PHYSIOLOGICAL_RANGES,
    CycleTargets,
    Design,
    EDPoint,
    PassiveFitOptions,
    PaperTargets,
    PassiveTargets,
    VentricleLaw,
    alpha_during_filling,
    coupled_initial_pressures,
    default_calibration_dir,
    fit_passive,
    fit_ventricle_law,
    invert_activation,
    klotz_curve,
    klotz_v0_v30,
    klotz_volume,
    load_calibration,
    load_default_calibration,
    physiology_check,
    read_material_snippet,
    reference_volumes,
    run_activation_calibration,
    solve_surrogate,
    stored_resolutions,
    surrogate_beat,
)
from heartpatch.cli import app
from heartpatch.config import CaseConfig, MaterialConfig, load_case, validate, with_overrides
from heartpatch.errors import ConfigError
from heartpatch.heart import build_heart
from heartpatch.inflation import inflate
from heartpatch.units import MM3_TO_ML, MMHG_TO_KPA

COARSE_P1 = {"geometry": {"resolution": "coarse"}, "numerics": {"degree": 1}}


# ----------------------------------------------------------------------------------------------------------
# Klotz EDPVR (SPEC 8)
# ----------------------------------------------------------------------------------------------------------
def test_klotz_curve_constants_and_a_hand_computed_value():
    """V0 = V_m (0.6 - 0.006 P_m), P(V_m) = P_m, P(V30) = A_n, V(P) inverts P(V); one value by hand."""
    V0, V30 = klotz_v0_v30(200.0, 12.0)
    assert V0 == pytest.approx(105.6, rel=1e-12)  # 200 (0.6 - 0.072)
    # (12 / 27.78)^(1/2.76) = 0.737762 -> V30 = 105.6 + 94.4 / 0.737762
    assert V30 == pytest.approx(233.5545, abs=1e-3)
    assert klotz_curve(200.0, 200.0, 12.0) == pytest.approx(12.0, rel=1e-12)
    # Klotz names V30 after 30 mmHg, but the normalised curve EDP = A_n EDV_n^B_n is A_n = 27.78 mmHg at EDV_n = 1
    assert klotz_curve(V30, 200.0, 12.0) == pytest.approx(KLOTZ_A_N, rel=1e-12)
    # by hand: 27.78 ((150 - 105.6) / 127.9545)^2.76 = 27.78 * 0.347003^2.76 = 1.49636 mmHg
    assert klotz_curve(150.0, 200.0, 12.0) == pytest.approx(1.49636, abs=2e-5)
    P = np.array([0.5, 3.0, 12.0, 25.0])
    assert np.allclose(klotz_curve(klotz_volume(P, 200.0, 12.0), 200.0, 12.0), P, rtol=1e-12)
    assert klotz_curve(V0 - 10.0, 200.0, 12.0) == 0.0
    # the curve is steeper for a higher filling pressure at the same volume (stiffer ventricle)
    assert klotz_curve(180.0, 200.0, 20.0) > klotz_curve(180.0, 200.0, 12.0)


def test_klotz_rejects_meaningless_points():
    with pytest.raises(ConfigError, match="EDP"):
        klotz_v0_v30(200.0, 0.0)
    with pytest.raises(ConfigError, match="V0 <= 0"):
        klotz_v0_v30(200.0, 100.0)
    with pytest.raises(ConfigError):
        EDPoint(-1.0, 10.0)


# ----------------------------------------------------------------------------------------------------------
# Passive fit
# ----------------------------------------------------------------------------------------------------------
def test_passive_fit_recovers_known_multipliers():
    """Curves inflated with build_heart at known (k_LV, k_RV, k_e) are fitted back from the Table-2 start.

    This also checks that the calibration's heart (multipliers as constants) is the same heart as
    ``build_heart`` with the fitted ``[material]`` values: the targets come from the latter.
    """
    known = {"linear_scale": 1.6, "rv_scale": 20.0, "exponential_scale": 1.3}
    cfg = CaseConfig.model_validate({**COARSE_P1, "material": known})
    heart = build_heart(cfg, active=False)
    EDP = {"LV": 12.0, "RV": 5.0}  # mmHg
    res = inflate(heart.mechanics, heart.solver, {c: p * MMHG_TO_KPA for c, p in EDP.items()}, steps=8)
    p_lv = np.asarray(res.pressure["LV"]) / MMHG_TO_KPA
    V = {c: np.asarray(res.volume[c]) * MM3_TO_ML for c in ("LV", "RV")}
    ed = {c: EDPoint(V[c][-1], EDP[c]) for c in ("LV", "RV")}
    targets = PassiveTargets.from_samples(p_lv, V["LV"], ed, "inflation with known multipliers")

    start = CaseConfig.model_validate(COARSE_P1)  # Table 2: k_LV = 1, R = 28.9, k_e = 1
    fitter = build_heart(
        start, geometry=heart.geometry, microstructure=heart.microstructure, active=False, klotz_multipliers=True
    )
    fit = fit_passive(fitter, targets, PassiveFitOptions(xtol=1e-4))
    got = fit.parameters.material_overrides()
    for k, v in known.items():
        assert got[k] == pytest.approx(v, rel=2e-3), k
    assert fit.converged
    assert fit.history[0]["lv_curve_rms_ml"] > 1.0  # the start was really off
    r = fit.residuals()
    assert r["lv_curve_max_ml"] < 0.02
    assert max(abs(v) for v in r["ed_volume_mismatch_ml"].values()) < 1e-6
    # the fitted curve starts at the unloaded volume and is monotone
    assert fit.curve["V_LV"][0] * MM3_TO_ML == pytest.approx(V["LV"][0], rel=1e-7)
    assert np.all(np.diff(fit.curve["V_LV"]) > 0) and np.all(np.diff(fit.curve["V_RV"]) > 0)
    assert fit.solves < 60


def test_calibrate_passive_cli_fits_klotz_and_the_snippet_reproduces_it(tmp_path):
    """`heartpatch calibrate passive`: both ED points are met, the LV follows Klotz, and the written [material]
    gives build_heart the same ED volumes."""
    case = tmp_path / "case.toml"
    case.write_text('[geometry]\nresolution = "coarse"\n[numerics]\ndegree = 1\n')
    out = tmp_path / "passive"
    r = CliRunner().invoke(
        app, ["calibrate", "passive", str(case), "--lv-edv", "190", "--lv-edp", "11", "--out", str(out)]
    )
    assert r.exit_code == 0, r.output
    rec = json.loads((out / "passive.json").read_text())
    assert rec["converged"]
    assert rec["targets"]["ed"]["LV"] == {"edv_ml": 190.0, "edp_mmhg": 11.0}
    assert rec["residuals"]["lv_curve_rms_ml"] < 2.0  # Klotz's shape is reachable within ~1 % of EDV
    assert rec["provenance"]["mesh_hash"] and "--lv-edv 190" in rec["command"]
    assert (out / "klotz_fit.png").stat().st_size > 1000
    csv = np.genfromtxt(out / "klotz_fit.csv", delimiter=",", names=True)
    assert csv["V_LV_mL"][-1] == pytest.approx(190.0, rel=1e-8)
    # the snippet is a valid [material] and reproduces the ED points in the ordinary heart
    mat = read_material_snippet(out / "material.toml")
    assert mat == rec["material"]
    cfg = validate(CaseConfig, {**COARSE_P1, "material": mat})
    heart = build_heart(cfg, active=False)
    inflate(heart.mechanics, heart.solver, {"LV": 11.0 * MMHG_TO_KPA, "RV": 5.0 * MMHG_TO_KPA}, steps=8)
    V = heart.mechanics.cavity_volumes()
    assert V["LV"] * MM3_TO_ML == pytest.approx(190.0, rel=1e-6)
    assert V["RV"] * MM3_TO_ML == pytest.approx(160.0, rel=1e-6)


# ----------------------------------------------------------------------------------------------------------
# Activation inverse
# ----------------------------------------------------------------------------------------------------------
#: a P1 heart whose passive law was Klotz-fitted on this mesh (200 mL at 12 mmHg, RV 160 mL at 5 mmHg)
ACTIVE_CASE = {
    **COARSE_P1,
    "material": {"linear_scale": 0.914, "rv_scale": 26.3, "exponential_scale": 1.5},
    "heartbeat": {"dt_active": 0.01, "dt_passive": 0.02, "output_times": [0.0]},
}


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    out = tmp_path_factory.mktemp("activation")
    cfg = CaseConfig.model_validate(ACTIVE_CASE)
    record = run_activation_calibration(cfg, out)
    return cfg, out, record


def test_coupled_run_with_the_tables_reproduces_the_targets(calibrated, tmp_path):
    """run_case with [activation] table = the calibrated table, started from the calibrated state, reproduces the
    target pressures and volumes within 2 % over a cycle (max_t |x - x*| / max_t |x*|), although it takes 20 ms
    steps in diastole where the targets were sampled every 10 ms."""
    from heartpatch.run import run_case

    cfg, out, record = calibrated
    targets = np.genfromtxt(out / "targets.csv", delimiter=",", names=True)

    def beat(table, run):
        one_cycle = {"activation.table": str(table), "heartbeat.max_cycles": 1, "heartbeat.min_cycles": 1}
        summary = run_case(with_overrides(cfg, one_cycle), run, restart=out / "initial_state.npz")
        tr = np.genfromtxt(run / "traces.csv", delimiter=",", names=True)
        errors = {}
        for c in ("LV", "RV"):
            for q, unit in (("p", "mmHg"), ("V", "mL")):
                goal = targets[f"{q}_{c}_{unit}"]
                want = np.interp(tr["t_s"], targets["t_s"], goal, period=1.0)
                errors[c, q] = np.max(np.abs(tr[f"{q}_{c}_{unit}"] - want)) / np.max(np.abs(goal))
        return summary, tr, errors

    summary, tr, errors = beat(out / "activation.csv", tmp_path / "run")
    assert tr["t_s"][-1] == pytest.approx(1.0)
    assert np.ptp(np.diff(tr["t_s"])) > 0.005  # the run's own (non-uniform) steps, not the target grid
    assert max(errors.values()) < 0.02, errors
    # and the cycle is periodic: the calibrated state at t = 0 comes back at t = T
    assert summary["periodicity_errors"][-1] < 5e-3
    lv = summary["metrics"]["LV"]
    assert lv["sv_ml"] == pytest.approx(targets["V_LV_mL"].max() - targets["V_LV_mL"].min(), rel=0.02)
    # the norm discriminates: an activation 10 % too weak misses the targets by more than 2 %
    weak = ActivationTable.read_csv(out / "activation.csv", T=1.0).scaled({"LV": 0.9, "RV": 0.9})
    _, _, errors_weak = beat(weak.write_csv(tmp_path / "weak.csv"), tmp_path / "weak")
    assert max(errors_weak.values()) > 0.02, errors_weak


def test_activation_tables_are_physical(calibrated):
    """alpha >= 0, zero where the targets are passive (t_ed), large in systole; the inverse matched every volume."""
    cfg, out, record = calibrated
    table = ActivationTable.read_csv(out / "activation.csv", T=1.0)
    inv = np.genfromtxt(out / "inverse.csv", delimiter=",", names=True)
    i_ed = int(np.argmin(np.abs(table.t - 0.2)))
    for c in ("LV", "RV"):
        a = table.alpha[c]
        assert np.all(a >= 0)
        assert a[i_ed] < 1e-3 * a.max()  # the targets are the passive heart at t_ed (the volume shift)
        assert 20.0 < a.max() < 500.0  # kPa: tens of kPa of active tension for ~90 / 25 mmHg
        assert table.t[np.argmax(a)] == pytest.approx(0.45, abs=0.1)  # peak mid-systole
        res = record["residuals"][c]
        assert res["max_relative_volume_mismatch"] < 1e-6 and res["clamped_samples"] == 0
        assert np.allclose(inv[f"V_{c}_mL"], inv[f"V_{c}_target_mL"], rtol=1e-7)


def test_initial_pressures_give_the_coupled_run_the_target_blood_volume(calibrated):
    """A coupled run from the unloaded heart with the calibrated 0D initial pressures has the targets' blood volume."""
    from heartpatch.circulation import SysPulModel, SysPulParameters, ValveLaw, integrate

    cfg, out, record = calibrated
    circ = record["circulation_initial_pressures_kpa"]
    V_ref = {c: v * 1e3 for c, v in record["reference_volumes_ml"].items()}
    model = SysPulModel(SysPulParameters.from_dict(circ), ValveLaw("smooth"), ventricles="coupled")
    x0 = model.initial_state(V_v=(V_ref["LV"], V_ref["RV"]))
    # the targets: the 0D-only periodic cycle with the ventricular volumes shifted to the 3D heart
    elastance = SysPulModel(SysPulParameters(), ValveLaw("smooth"))
    res = integrate(elastance, elastance.initial_state(), dt=0.01, until_periodic=True, tol=1e-4)
    shift = {c: v * 1e3 for c, v in record["targets"]["volume_shift_ml"].items()}
    target_total = elastance.total_blood_volume(res.states[-1]) + shift["LV"] + shift["RV"]
    assert model.total_blood_volume(x0) == pytest.approx(target_total, rel=1e-9)


def test_negative_activation_is_clamped_and_the_mismatch_recorded(tmp_path):
    """Targets above the passive EDPVR would need alpha < 0: alpha is clamped at 0, the ventricle follows its
    passive volume at the target pressure, and the mismatch is reported; below it alpha > 0 matches the volume."""
    cfg = CaseConfig.model_validate(ACTIVE_CASE)
    heart = build_heart(cfg)
    p = {"LV": 8.0 * MMHG_TO_KPA, "RV": 4.0 * MMHG_TO_KPA}
    inflate(heart.mechanics, heart.solver, p, steps=6)
    V_pas = heart.mechanics.cavity_volumes()
    offset = np.array([5e3, -5e3, 5e3])  # mm^3: above, below, above the passive LV volume
    t = np.array([0.0, 0.05, 0.1])
    V_goal = {"LV": V_pas["LV"] + offset, "RV": np.full(3, V_pas["RV"] - 3e3)}
    targets = CycleTargets(t, {c: np.full(3, p[c]) for c in p}, V_goal, 1.0, "test", 0)
    fit = invert_activation(heart, targets)
    assert list(fit.clamped["LV"]) == [True, False, True]
    assert not fit.clamped["RV"].any()
    assert fit.alpha["LV"][0] == 0.0 and fit.alpha["LV"][2] == 0.0 and fit.alpha["LV"][1] > 0.0
    assert np.all(fit.alpha["RV"] > 0)
    # clamped: the passive heart at the target pressures (the RV's activation changes the septum a little)
    assert fit.V["LV"][0] == pytest.approx(V_pas["LV"], rel=2e-3)
    assert fit.V["LV"][1] == pytest.approx(V_pas["LV"] - 5e3, rel=1e-8)
    assert np.allclose(fit.V["RV"], V_pas["RV"] - 3e3, rtol=1e-8)
    res = fit.residuals()
    assert res["LV"]["clamped_samples"] == 2
    assert res["LV"]["max_volume_mismatch_ml"] == pytest.approx(5.0, rel=0.1)
    assert res["RV"]["max_volume_mismatch_ml"] < 1e-6


def test_calibrate_activation_cli_with_a_data_file(tmp_path):
    """The data-file path: a CSV in s, mmHg, mL; bad files are refused with the columns named."""
    case = tmp_path / "case.toml"
    case.write_text(
        '[geometry]\nresolution = "coarse"\n[numerics]\ndegree = 1\n'
        "[material]\nlinear_scale = 0.914\nrv_scale = 26.3\nexponential_scale = 1.5\n"
    )
    data = tmp_path / "targets.csv"
    # a slow isovolumic contraction from a diastolic state of this heart (~178 mL at 6 mmHg, ~150 mL at 3 mmHg)
    t = np.linspace(0.0, 0.1, 6)
    rows = ["t_s,p_LV_mmHg,V_LV_mL,p_RV_mmHg,V_RV_mL"] + [f"{ti},{6 + 200 * ti},178,{3 + 50 * ti},150" for ti in t]
    data.write_text("\n".join(rows) + "\n")
    out = tmp_path / "act"
    r = CliRunner().invoke(app, ["calibrate", "activation", str(case), "--targets", str(data), "--out", str(out)])
    assert r.exit_code == 0, r.output
    table = ActivationTable.read_csv(out / "activation.csv", T=1.0)
    assert table.t.size == 6
    # isovolumic: pressure rises at constant volume, so does the activation
    assert np.all(np.diff(table.alpha["LV"][1:]) > 0) and table.alpha["LV"][-1] > 5.0
    rec = json.loads((out / "activation.json").read_text())
    assert rec["targets"]["source"] == "data file targets.csv"
    assert not (out / "initial_state.npz").exists()  # no circulation state for data targets
    bad = tmp_path / "bad.csv"
    bad.write_text("t,p_LV\n0,1\n0.1,2\n")
    r = CliRunner().invoke(app, ["calibrate", "activation", str(case), "--targets", str(bad), "--out", str(out)])
    assert r.exit_code != 0 and "V_LV" in str(r.exception)


# ----------------------------------------------------------------------------------------------------------
# The stored default
# ----------------------------------------------------------------------------------------------------------
INVERSE = CALIBRATION_ROOT / "inverse_coarse"  # the earlier calibration: activation inverse of 0D traces


@pytest.mark.parametrize("d", [INVERSE, default_calibration_dir("coarse")], ids=["inverse_coarse", "coarse"])
def test_stored_calibrations_load_as_stored(d):
    """A stored calibration loads as [material] overrides + the alpha table of activation.csv, the same in
    calibration.json, material.toml and healthy.toml, and healthy.toml is a valid case."""
    cal = load_calibration(d)
    material, table = cal.material, cal.activation
    if d.name in stored_resolutions():
        assert load_default_calibration(d.name)[0] == material
    MaterialConfig.model_validate(material)
    assert set(material) == {"linear_scale", "rv_scale", "exponential_scale"}
    assert read_material_snippet(d / "material.toml") == material
    # the table is activation.csv read as written (no resampling), periodic with the record's T
    raw = np.genfromtxt(d / "activation.csv", delimiter=",", names=True)
    assert table.T == cal.record["T_s"] == 1.0
    assert np.array_equal(table.t, raw["t_s"])
    for c in ("LV", "RV"):
        assert np.array_equal(table.alpha[c], raw[f"alpha_{c}_kPa"])
        assert np.all(table.alpha[c] >= 0)
    rec = cal.record
    for key in ("commands", "mesh_hash", "heartpatch_version", "passive", "geometry"):
        assert rec.get(key), key
    # what the record says of the data (the code paths are tested above and below: the ED points are recomputed
    # by test_default_calibration_reproduces_its_end_diastolic_points, the physiology by the tests after it)
    assert rec["passive"]["converged"]
    for c in ("LV", "RV") if rec.get("method") != "paper" else ():
        assert rec["activation"]["residuals"][c]["max_relative_volume_mismatch"] < 0.02
        assert rec["coupled_check"]["errors"][c]["pressure"] < 0.02
        assert rec["coupled_check"]["errors"][c]["volume"] < 0.02
    # the stored healthy case is a valid case file with the same material and 0D initial pressures
    with open(d / "healthy.toml", "rb") as fh:
        data = tomllib.load(fh)
    data["activation"]["table"] = str(cal.table_path)
    case = validate(CaseConfig, data)
    assert {k: getattr(case.material, k) for k in material} == material
    over = cal.case_overrides()
    assert set(over["circulation"]["parameters"]) >= {"p_ven_sys_0", "p_at_l_0"}
    assert {k: case.circulation.parameters[k] for k in cal.circulation} == cal.circulation
    assert over["activation"]["table"] == str(cal.table_path)


@pytest.mark.slow
def test_default_calibration_reproduces_its_end_diastolic_points():
    """The stored material in today's heart (the record's mesh, P2) still passes through the ED points it was
    fitted to (~50 s): a change of the mesh, the fibers or the passive law shows here."""
    cal = load_calibration(INVERSE)
    cfg = load_case(INVERSE / "healthy.toml")
    heart = build_heart(cfg, active=False)
    assert heart.geometry.mesh_hash == cal.record["mesh_hash"]
    ed = cal.record["passive"]["targets"]["ed"]
    inflate(heart.mechanics, heart.solver, {c: e["edp_mmhg"] * MMHG_TO_KPA for c, e in ed.items()}, steps=4)
    V = heart.mechanics.cavity_volumes()
    for c, e in ed.items():
        assert V[c] * MM3_TO_ML == pytest.approx(e["edv_ml"], rel=1e-6), c


def _stored_beat():
    """The metrics of the stored healthy beat and traces whose pressure at each t_ed is its recorded EDP."""
    phys = load_calibration(INVERSE).record["physiology_check"]
    metrics = phys["metrics_last_cycle"]
    traces = {"t": np.array([0.0, 10.0])}
    for c in ("LV", "RV"):
        traces[f"p_{c}"] = np.full(2, phys["values"][c]["edp_mmhg"] * MMHG_TO_KPA)
    return phys, metrics, traces


def test_default_calibration_beat_is_physiological():
    """physiology_check recomputed on the stored beat's metrics with today's PHYSIOLOGICAL_RANGES: every value
    within range and the SV balanced; the stored check was made against the same ranges."""
    phys, metrics, traces = _stored_beat()
    check = physiology_check(traces, metrics)
    assert check["ranges"] == PHYSIOLOGICAL_RANGES
    assert json.loads(json.dumps(PHYSIOLOGICAL_RANGES)) == phys["ranges"]
    for c, ranges in PHYSIOLOGICAL_RANGES.items():
        for k, (lo, hi) in ranges.items():
            assert lo <= check["values"][c][k] <= hi, (c, k)
            assert check["values"][c][k] == pytest.approx(phys["values"][c][k], rel=1e-12), (c, k)
    assert check["sv_balance"] == pytest.approx(phys["sv_balance"], rel=1e-12) and check["sv_balance"] < 0.05
    assert check["all_within"]


def test_physiology_check_flags_a_beat_out_of_range():
    """Each kind of failure is flagged: a low SV (and EF), a high EDP from the traces, and unbalanced SVs."""
    _, metrics, traces = _stored_beat()
    weak = {c: dict(m) for c, m in metrics.items()}
    weak["LV"].update(sv_ml=30.0, ef=0.16)
    weak["RV"].update(sv_ml=30.0, ef=0.18)
    check = physiology_check(traces, weak)
    assert not check["all_within"]
    assert check["within"]["LV"] == {"p_peak_mmhg": True, "edp_mmhg": True, "edv_ml": True, "sv_ml": False, "ef": False}
    high = dict(traces, p_LV=np.full(2, 20.0 * MMHG_TO_KPA))
    check = physiology_check(high, metrics)
    assert check["values"]["LV"]["edp_mmhg"] == pytest.approx(20.0, rel=1e-12)
    assert not check["within"]["LV"]["edp_mmhg"] and all(check["within"]["RV"].values())
    assert not check["all_within"]
    unbalanced = {c: dict(m) for c, m in metrics.items()}
    unbalanced["RV"]["sv_ml"] = metrics["LV"]["sv_ml"] * 1.1  # within the range, but 10 % off the LV's
    check = physiology_check(traces, unbalanced)
    assert all(all(w.values()) for w in check["within"].values())
    assert check["sv_balance"] == pytest.approx(0.1, rel=1e-9) and not check["all_within"]


def test_reference_volumes_do_not_disturb_the_state():
    cfg = CaseConfig.model_validate(COARSE_P1)
    heart = build_heart(cfg, active=False)
    mech = heart.mechanics
    V_ref = mech.cavity_volumes()
    inflate(mech, heart.solver, {"LV": 0.5, "RV": 0.2}, steps=2)
    V = mech.cavity_volumes()
    assert reference_volumes(mech) == pytest.approx(V_ref, rel=1e-12)
    assert mech.cavity_volumes() == pytest.approx(V, rel=1e-12)
    assert V["LV"] > V_ref["LV"]
    with pytest.raises(ConfigError, match="initial 0D pressures need 0D targets"):
        coupled_initial_pressures(CycleTargets(np.array([0.0, 0.5]), {}, {}, 1.0, "x"), V_ref)


# ----------------------------------------------------------------------------------------------------------
# The calibration to the paper's healthy heart (SPEC 8, 10): shape, surrogate, stored record
# ----------------------------------------------------------------------------------------------------------
def test_systolic_twitch_is_exactly_zero_outside_systole():
    """The paper calibration's alpha(t): 0 from t_off to the next onset (diastolic filling passive by
    construction), 1 at t_peak, continuous, and its table interpolates to exactly 0 outside [t_on, t_off]."""
    tw = SystolicTwitch({"LV": 120.0, "RV": 80.0}, t_on=0.2, t_peak=0.38, t_off=0.6, T=1.0)
    t = np.linspace(0.0, 2.0, 4001)
    s = tw.shape(t)
    tm = np.mod(t, 1.0)
    outside = (tm < 0.2) | (tm >= 0.6)
    assert np.all(s[outside] == 0.0) and np.all(s[~outside] >= 0.0)
    assert tw.shape(0.38) == pytest.approx(1.0) and s.max() == pytest.approx(1.0, abs=1e-6)
    assert np.max(np.abs(np.diff(s))) < 0.01  # continuous (no jump at the onset, the peak or the end)
    assert all(tw.value(x) == pytest.approx(tw.shape(x)) for x in (0.1, 0.25, 0.38, 0.5, 0.59, 0.7, 1.3))
    table = tw.table(dt=5e-3)
    for c, peak in tw.peak.items():
        a = np.array([table(x, c) for x in t])
        assert np.all(a[outside] == 0.0), c
        assert a.max() == pytest.approx(peak, rel=1e-3)
    with pytest.raises(ConfigError, match="t_on < t_peak < t_off"):
        SystolicTwitch({"LV": 1.0}, t_on=0.3, t_peak=0.2, t_off=0.6)


def test_systolic_twitch_per_ventricle_t_off():
    """t_off per ventricle: each alpha_c is exactly 0 from its own t_off to the next onset and positive before it,
    on the shape, the scalar path and the table; equal ends reproduce the one-t_off shape exactly; a missing
    ventricle, an end before the peak, or asking a per-ventricle twitch for one common end are refused."""
    ends = {"LV": 0.6, "RV": 0.52}
    tw = SystolicTwitch({"LV": 120.0, "RV": 80.0}, t_on=0.2, t_peak=0.38, t_off=ends, T=1.0)
    assert tw.per_ventricle and tw.ends() == ends
    t = np.linspace(0.0, 2.0, 4001)
    tm = np.mod(t, 1.0)
    table = tw.table(dt=5e-3)
    for c, t_off in ends.items():
        a = tw(t, c)
        off = (tm < 0.2) | (tm >= t_off)
        assert np.all(a[off] == 0.0) and np.all(a[~off & (tm > 0.2)] > 0.0), c
        assert all(tw(x, c) == pytest.approx(tw(np.array([x]), c)[0]) for x in (0.3, 0.5, 0.55, 0.61, 1.45))
        tab = np.array([table(x, c) for x in t])
        assert np.all(tab[off] == 0.0) and np.max(np.abs(tab - a)) < 0.01 * tw.peak[c], c
    # the RV relaxes faster: its quarter cosine spans 0.14 s instead of 0.22 s
    assert tw(0.45, "RV") / 80.0 == pytest.approx(np.cos(0.5 * np.pi * 0.07 / 0.14))
    common = SystolicTwitch({"LV": 120.0, "RV": 80.0}, t_on=0.2, t_peak=0.38, t_off=0.6)
    same = SystolicTwitch({"LV": 120.0, "RV": 80.0}, t_on=0.2, t_peak=0.38, t_off={"LV": 0.6, "RV": 0.6})
    assert not same.per_ventricle and same.end() == 0.6
    for c in ("LV", "RV"):
        assert np.array_equal(common(t, c), same(t, c))
        assert np.array_equal(common.table().alpha[c], same.table().alpha[c])
    with pytest.raises(ConfigError, match="no entry for RV"):
        SystolicTwitch({"LV": 1.0, "RV": 1.0}, t_off={"LV": 0.6})
    with pytest.raises(ConfigError, match="t_on < t_peak < t_off"):
        SystolicTwitch({"LV": 1.0, "RV": 1.0}, t_off={"LV": 0.6, "RV": 0.3})
    with pytest.raises(ConfigError, match="name the ventricle"):
        tw.shape(t)


def test_stored_calibration_table_is_the_one_t_off_twitch():
    """The old behaviour stays reachable: the one-t_off SystolicTwitch of the stored coarse record reproduces its
    activation.csv (to the table's 8 significant digits) on the same time grid."""
    cal = load_calibration(default_calibration_dir("coarse"))
    sh = cal.record["activation_shape"]
    tw = SystolicTwitch(sh["peak_kpa"], sh["t_on_s"], sh["t_peak_s"], sh["t_off_s"], sh["T_s"])
    table = tw.table()
    assert np.allclose(table.t, cal.activation.t, rtol=0, atol=1e-9)
    for c in ("LV", "RV"):
        assert np.max(np.abs(table.alpha[c] - cal.activation.alpha[c])) < 1e-5 * sh["peak_kpa"][c]


def _known_laws():
    """Surrogate ventricles of the size of the paper's healthy heart (LV ~12 mmHg at 214 mL, RV ~5 at 160 mL)."""
    B = np.log(1.6 / 0.1) / 67e3
    return {
        "LV": VentricleLaw(A=0.1, B=B, V0=147e3 - np.log(2.0) / B, a=0.18, b=1.5e-6, Vm=180e3),
        "RV": VentricleLaw(A=0.05, B=np.log(0.67 / 0.05 + 1) / 50e3, V0=110e3, a=0.04, b=0.5e-6, Vm=140e3),
    }


def test_surrogate_law_fit_recovers_a_known_law():
    """fit_ventricle_law recovers the passive exponential from alpha = 0 samples and the active gain from the
    others (noise-free samples of a known law: pressures to 1e-6 kPa)."""
    rng = np.random.default_rng(3)
    law = _known_laws()["LV"]
    V = rng.uniform(140e3, 220e3, 300)
    alpha = np.where(rng.random(300) < 0.5, 0.0, rng.uniform(5.0, 130.0, 300))
    fit, rms = fit_ventricle_law(V, law.pressure(V, alpha), alpha)
    assert rms < 1e-6
    Vt, at = np.linspace(145e3, 215e3, 20), np.linspace(0.0, 120.0, 20)
    assert np.max(np.abs(fit.pressure(Vt, at) - law.pressure(Vt, at))) < 1e-5


@pytest.mark.slow
def test_surrogate_optimisation_reaches_its_targets():
    """solve_surrogate on the 0D surrogate heart (~10 surrogate beats, ~40 s): targets made from the surrogate's own
    periodic beat at a known design (so they are reachable) are met from a design 10-20 % off in every unknown;
    the beat is periodic, balanced (SV_RV = SV_LV) and passive during late filling."""
    from heartpatch.circulation import SysPulParameters, ValveLaw

    laws, valve = _known_laws(), ValveLaw(kind="smooth", eps=1e-3)
    V_ref = {"LV": 132.7e3, "RV": 118.9e3}
    theta = {"alpha_peak_LV": 140.0, "alpha_peak_RV": 110.0, "R_ar_sys": 1.8e-4, "C_ar_sys": 12000.0}
    true = Design({**theta, "p_ven_sys_0": 2.6, "R_ar_pul": 1.5e-5}, SysPulParameters(), SystolicTwitch({"LV": 1.0}))
    m, _ = surrogate_beat(true, laws, V_ref, valve)
    lv = m["LV"]
    targets = PaperTargets(lv["sv_ml"], lv["ef"], lv["p_peak_mmhg"], lv["sw_j"], rv_edv_ml=(150.0, 200.0))
    start = true.with_vector(true.vector() * np.array([0.85, 1.15, 0.85, 1.2, 0.9, 1.1]))
    best, rec = solve_surrogate(start, laws, V_ref, targets, valve=valve)
    assert rec["success"] and np.max(np.abs(rec["relative_residuals"])) < 3e-3, rec
    errors = targets.errors(rec["surrogate_metrics"])
    assert errors["met"], errors
    # the same design in a fresh surrogate beat (cold start) gives the same metrics: periodic, not path-dependent
    m2, res = surrogate_beat(best, laws, V_ref, valve)
    assert m2["LV"]["sv_ml"] == pytest.approx(rec["surrogate_metrics"]["LV"]["sv_ml"], rel=2e-3)
    tr = {"t": res.t, "q_mv": res.states[:, 1], "q_tv": res.states[:, 11]}
    for c in ("LV", "RV"):
        tr[f"alpha_{c}"] = best.activation()(res.t, c)
    filling = alpha_during_filling(tr, slice(None), best.activation())
    for c in ("LV", "RV"):
        assert filling[c]["alpha_at_cycle_start_kpa"] == 0.0
        assert filling[c]["filling_time_with_alpha_zero_share"] > 0.9, filling


def test_paper_targets_errors_and_tolerances():
    """PaperTargets: EDV = SV / EF of the paper's Table 3; relative errors within 3 %, EF within 0.01 absolute,
    the RV peak within 25-35 mmHg; one value out of tolerance fails the whole check."""
    t = PaperTargets()
    assert t.edv_ml == pytest.approx(66.82 / 0.3119) and t.esv_ml == pytest.approx(t.edv_ml - 66.82)
    lv = {"edv_ml": t.edv_ml, "sv_ml": 66.82 * 1.02, "ef": 0.3119 + 0.009, "p_peak_mmhg": 126.2 * 0.975}
    lv["sw_j"] = 0.8948 * 1.029
    good = {"LV": lv, "RV": {"sv_ml": lv["sv_ml"], "p_peak_mmhg": 30.0}}
    assert t.errors(good)["met"]
    for c, k, v in (("LV", "sw_j", 0.8948 * 1.031), ("LV", "ef", 0.3119 - 0.011), ("RV", "p_peak_mmhg", 36.0)):
        bad = {"LV": dict(lv), "RV": dict(good["RV"])}
        bad[c][k] = v
        assert not t.errors(bad)["met"], (c, k)


def test_stored_paper_calibration_meets_the_targets():
    """The stored default of the quick preset's resolution (coarse, P2) is the paper calibration: its recorded
    coupled 3D periodic beat meets the paper's targets (SV, peak, SW within 3 %, EF within 0.01, RV peak 25-35
    mmHg; recomputed here from the recorded metrics), its table is a systolic twitch exactly 0 outside systole,
    and the activation during filling is recorded."""
    d = default_calibration_dir("coarse")
    cal = load_calibration(d)
    rec = cal.record
    assert rec["method"] == "paper" and (rec["geometry"]["resolution"], rec["numerics"]["degree"]) == ("coarse", 2)
    targets = PaperTargets()
    errors = targets.errors(rec["achieved"]["metrics_3d"])
    assert errors["met"], errors
    assert errors == json.loads(json.dumps(rec["achieved"]["errors"]))
    assert rec["achieved"]["periodicity_error"] < 1e-3
    shape = rec["activation_shape"]
    ends = shape["t_off_s"] if isinstance(shape["t_off_s"], dict) else dict.fromkeys(("LV", "RV"), shape["t_off_s"])
    for c in ("LV", "RV"):
        t = np.linspace(0.0, cal.activation.T, 2001)
        a = np.array([cal.activation(x, c) for x in t])
        passive = (t < shape["t_on_s"]) | (t >= ends[c])
        assert np.all(a[passive] == 0.0) and a.max() == pytest.approx(shape["peak_kpa"][c], rel=1e-3)
        assert rec["alpha_during_filling"][c]["alpha_at_cycle_start_kpa"] == 0.0
        assert rec["alpha_during_filling"][c]["filling_time_with_alpha_zero_share"] > 0.9
    # the stored case carries the calibrated circulation (afterload and blood volume) with the material
    case = load_case(d / "healthy.toml")
    for k in ("R_ar_sys", "C_ar_sys", "p_ven_sys_0"):
        assert case.circulation.parameters[k] == pytest.approx(rec["design"][k])
    assert {k: getattr(case.material, k) for k in cal.material} == cal.material


def test_stored_calibration_filling_record_is_the_table_at_the_valve_openings():
    """The filling criterion of the stored record (alpha < 1 % of its peak while the inflow valve is open, last
    cycle), recomputed from the stored table and the record's valve-opening times and filling durations, not read
    from a flag: the recorded largest alpha / peak during filling is the table's over the open interval, the
    recorded verdict is that one's, and a failed criterion is explained by the isovolumic bound (the alpha /
    peak at which the valve must open whatever t_off, above the threshold), with alpha exactly 0 from t_off on."""
    from heartpatch.calibration.pvsurrogate import FILLING_ALPHA_THRESHOLD

    cal = load_calibration(default_calibration_dir("coarse"))
    fill, T = cal.record["alpha_during_filling"], cal.activation.T
    t_on = cal.record["activation_shape"]["t_on_s"]
    verdicts = []
    for c in ("LV", "RV"):
        f = fill[c]
        # filling: from the valve's opening to the next onset at least (the recorded duration, a sum over the
        # trace's steps of up to 20 ms, ends within a step or two after the onset)
        t_open = f["inflow_valve_opens_s"]
        assert f["filling_time_s"] >= t_on + T - t_open - 0.02, c
        t = np.linspace(t_open, t_on + T, 20001)
        a = np.array([cal.activation(x, c) for x in t])
        peak = cal.activation.alpha[c].max()
        worst = a.max() / peak
        assert worst == pytest.approx(f["max_alpha_over_peak"], rel=1e-3, abs=1e-6), c
        above = t[a > FILLING_ALPHA_THRESHOLD * peak]
        s_above = float(above.max() - above.min()) if above.size else 0.0
        assert s_above == pytest.approx(f["filling_time_with_alpha_above_1pct_s"], abs=5e-3), c
        met = bool(worst < FILLING_ALPHA_THRESHOLD)
        assert f["criterion_met"] == met, c
        verdicts.append(met)
        t_off = t_open + f["twitch_ends_after_opening_s"]
        assert np.all(a[t >= t_off + 1e-9] == 0.0), c
        if not met:
            bound = f["isovolumic_bound"]
            assert bound["alpha_over_peak"] > FILLING_ALPHA_THRESHOLD and not bound["timing_can_meet_criterion"], c
            # the valve opened where the isovolumic pressure p_es + k alpha met the atrial pressure
            alpha_open = (bound["p_atrium_mmhg"] - bound["p_at_zero_alpha_mmhg"]) / bound["pressure_per_kpa_alpha_mmhg"]
            assert alpha_open / peak == pytest.approx(bound["alpha_over_peak"], rel=1e-6), c
            assert worst <= bound["alpha_over_peak"], c
    assert fill["criterion_met"] == all(verdicts)


@pytest.mark.slow
def test_filling_onset_alpha_is_set_by_the_isovolumic_bound_not_by_t_off():
    """Why a per-ventricle t_off cannot make filling passive on a quasi-static heart (~35 s, two surrogate
    beats): moving the RV's t_off by 100 ms (and the LV's by 50 ms) moves the inflow valve's opening by about as
    much, but alpha / peak at the opening stays at the isovolumic bound (p_at - p_es) / k of that beat, within the
    one time step of the trace."""
    from heartpatch.calibration.pvsurrogate import IDX
    from heartpatch.circulation import SysPulParameters, ValveLaw

    laws, V_ref = _known_laws(), {"LV": 132.7e3, "RV": 118.9e3}
    theta = {"alpha_peak_LV": 140.0, "alpha_peak_RV": 110.0, "R_ar_sys": 1.8e-4, "C_ar_sys": 12000.0}
    theta.update(p_ven_sys_0=2.6, R_ar_pul=1.5e-5)
    out = []
    for t_off in (0.6, {"LV": 0.55, "RV": 0.5}):
        design = Design(theta, SysPulParameters(), SystolicTwitch({"LV": 1.0, "RV": 1.0}, t_off=t_off))
        _, res = surrogate_beat(design, laws, V_ref, ValveLaw(), dt=2e-3)
        p, tw = res.pressures(), design.activation()
        tr = {"t": res.t, "p_LV": p["p_v_l"], "p_RV": p["p_v_r"], "p_at_l": p["p_at_l"], "p_at_r": p["p_at_r"]}
        tr.update({q: res.states[:, IDX[q]] for q in ("q_mv", "q_av", "q_tv", "q_pv")})
        tr.update({f"alpha_{c}": tw(res.t, c) for c in ("LV", "RV")})
        out.append(alpha_during_filling(tr, res.cycle_slice(-1), tw))
    for c, shift in (("LV", 0.05), ("RV", 0.1)):
        a, b = out[0][c], out[1][c]
        assert a["inflow_valve_opens_s"] - b["inflow_valve_opens_s"] == pytest.approx(shift, abs=0.02), c
        for f in (a, b):
            bound = f["isovolumic_bound"]["alpha_over_peak"]
            assert bound > 0.01 and not f["criterion_met"], c
            assert 0.5 * bound < f["alpha_over_peak_at_opening"] <= bound, c
        assert b["isovolumic_bound"]["alpha_over_peak"] == pytest.approx(
            a["isovolumic_bound"]["alpha_over_peak"], rel=0.1
        )


def test_a_resolution_without_a_stored_calibration_is_refused():
    """load_default_calibration names the command that makes a missing resolution's calibration."""
    missing = [r for r in ("coarse", "default", "fine") if r not in stored_resolutions()]
    assert "coarse" in stored_resolutions()
    for r in missing:
        with pytest.raises(ConfigError, match=f"calibrate paper --resolution {r} --store"):
            load_default_calibration(r)


def test_stored_calibration_is_predicted_by_its_surrogate():
    """The cheap re-check of the stored calibration (one surrogate beat, ~5 s; a coupled 3D periodic beat of the
    coarse P2 heart takes ~10 min): the 0D surrogate fitted to the first 3D design only, run at the stored design
    with the stored circulation, predicts the stored 3D beat's LV EDV, SV, peak, SW and RV EDV and peak within 3 %
    (measured: 1.3 % at most). A change of the surrogate, the circulation or the record's contents shows here."""
    from heartpatch.calibration.pvsurrogate import metric_vector
    from heartpatch.circulation import SysPulParameters, ValveLaw
    from heartpatch.units import ML_TO_MM3

    cal = load_calibration(default_calibration_dir("coarse"))
    rec = cal.record
    laws = {c: VentricleLaw(**v) for c, v in rec["history"][0]["surrogate"]["laws"].items()}
    V_ref = {c: v * ML_TO_MM3 for c, v in rec["reference_volumes_ml"].items()}
    sh = rec["activation_shape"]
    twitch = SystolicTwitch({"LV": 1.0, "RV": 1.0}, sh["t_on_s"], sh["t_peak_s"], sh["t_off_s"], sh["T_s"])
    design = Design(rec["design"], SysPulParameters.from_dict(cal.circulation), twitch)
    assert design.circulation_overrides() == pytest.approx({**cal.circulation, "R_ar_pul": rec["design"]["R_ar_pul"]})
    m, _ = surrogate_beat(design, laws, V_ref, ValveLaw(kind="smooth", eps=1e-3))
    m3 = metric_vector(rec["achieved"]["metrics_3d"])
    assert np.max(np.abs(metric_vector(m) - m3) / m3) < 0.03
