"""The run directory owns the file names and the traces format: what it writes it reads back."""

import numpy as np
import pytest

from heartpatch.rundir import RunDirectory, read_traces, write_traces
from heartpatch.units import KPA_TO_MMHG, MM3_TO_ML


def _traces(n=5):
    t = np.linspace(0.0, 1.0, n)
    return {
        "t": t,
        "p_LV": 1.0 + t,
        "V_LV": 1e5 * (1 + t),
        "alpha_LV": 50 * t,
        "q_av": 3e3 * t,
        "blood_volume": np.full(n, 5e6),
    }


def test_traces_round_trip_in_solver_units_and_file_in_reported_units(tmp_path):
    tr = _traces()
    path = write_traces(tr, tmp_path / "traces.csv")
    header = path.read_text().splitlines()[0].split(",")
    assert header == ["t_s", "p_LV_mmHg", "V_LV_mL", "alpha_LV_kPa", "q_av_mL_per_s", "blood_volume_mL"]
    first = np.array(path.read_text().splitlines()[-1].split(","), dtype=float)
    assert first[1] == pytest.approx(2.0 * KPA_TO_MMHG, rel=1e-7)
    assert first[2] == pytest.approx(2e5 * MM3_TO_ML, rel=1e-7)
    back = read_traces(path)
    assert list(back) == list(tr)
    for k in tr:
        np.testing.assert_allclose(back[k], tr[k], rtol=1e-7, atol=1e-12)


def test_snapshots_and_last_cycle(tmp_path):
    rd = RunDirectory(tmp_path / "run")
    rd.create()
    for k in (0, 1, 2):
        for f in (0.0, 0.2):
            rd.snapshot(k, f).write_text("x")
        rd.field_series(k, "displacement").mkdir()
    assert rd.snapshot(1, 0.2).name == "cycle01_0.200T.vtu"
    assert set(rd.snapshots()) == {(k, f) for k in (0, 1, 2) for f in (0.0, 0.2)}
    assert rd.last_snapshot(0.2) == rd.snapshot(2, 0.2)
    assert rd.last_snapshot(0.5) is None
    rd.clear_cycle_fields(2)
    assert rd.last_snapshot(0.2) == rd.snapshot(1, 0.2)
    assert not rd.field_series(2, "displacement").exists() and rd.field_series(1, "displacement").exists()
    with pytest.raises(ValueError, match="unknown field series"):
        rd.field_series(0, "stress")


def test_last_cycle_traces_and_fresh_start(tmp_path):
    rd = RunDirectory(tmp_path)
    rd.create()
    rd.write_traces(_traces(9))
    rd.write_metrics({"steps_last_cycle": 3})
    last = rd.last_cycle_traces()
    assert len(last["t"]) == 4 and last["t"][-1] == pytest.approx(1.0)
    rd.failure.write_text("{}")
    rd.snapshot(0, 0.2).write_text("x")
    rd.prepare(resumed=True)
    assert rd.has_metrics() and rd.failure.exists()
    rd.prepare(resumed=False)
    assert not rd.has_metrics() and not rd.traces.exists() and not rd.failure.exists() and not rd.snapshots()
    assert rd.cycles_done() is None and rd.checkpoint_state() == {}


def _beats(loops, n=120):
    """Traces of consecutive 1 s cycles of elliptic PV loops (EDV, ESV, peak in mL, mL, kPa) with valve flows."""
    th = np.linspace(0.0, 2.0 * np.pi, n)
    parts = {k: [] for k in ("t", "p_LV", "V_LV", "q_mv", "q_av")}
    for k, (edv, esv, peak) in enumerate(loops):
        rate = 0.5 * (edv - esv) * 1e3 * np.sin(th)
        for key, x in (
            ("t", k + th / (2 * np.pi)),
            ("p_LV", 0.5 * peak * (1 + np.sin(th))),
            ("V_LV", 1e3 * (0.5 * (edv + esv) + 0.5 * (edv - esv) * np.cos(th))),
            ("q_mv", np.maximum(-rate, 0.0)),
            ("q_av", np.maximum(rate, 0.0)),
        ):
            parts[key].append(x[0 if k == 0 else 1 :])
    tr = {k: np.concatenate(v) for k, v in parts.items()}
    tr.update(p_RV=0.3 * tr["p_LV"], V_RV=0.7 * tr["V_LV"], q_tv=tr["q_mv"], q_pv=tr["q_av"])
    return tr, n - 1


def test_uncertainty_of_an_older_result_is_recomputed_from_its_traces(tmp_path):
    """metrics.json without an uncertainty (written before it was stored): the change of every metric from the
    previous cycle, from traces.csv; one cycle only, or traces without the previous cycle: unknown, with why."""
    from heartpatch.metrics import cycle_metrics

    loops = [(130.0, 60.0, 14.0), (121.0, 61.0, 15.0), (120.0, 60.5, 15.2)]
    tr, steps = _beats(loops)
    rd = RunDirectory(tmp_path / "run")
    rd.create()
    rd.write_traces(tr)
    last = cycle_metrics(tr, slice(len(tr["t"]) - 1 - steps, None))
    rd.write_metrics({"metrics": last, "cycles": 3, "steps_last_cycle": steps})
    u = rd.uncertainty()
    assert "traces.csv" in u["from"]
    assert u["LV"]["edv_ml"] == pytest.approx(1.0, rel=1e-3)  # 121 -> 120 mL
    assert u["LV"]["esv_ml"] == pytest.approx(0.5, rel=1e-3)
    assert u["LV"]["sv_ml"] == pytest.approx(0.5, rel=1e-3)
    assert u["RV"]["edv_ml"] == pytest.approx(0.7, rel=1e-3)
    assert u["LV"]["p_peak_mmhg"] == pytest.approx(0.2 * KPA_TO_MMHG, rel=1e-3)
    prev = rd.previous_cycle_traces()
    assert prev["t"][0] == pytest.approx(1.0) and prev["t"][-1] == pytest.approx(2.0)
    # a stored uncertainty is what is returned
    rd.write_metrics({"metrics": last, "cycles": 3, "steps_last_cycle": steps, "uncertainty": {"LV": {"sv_ml": 9}}})
    assert rd.uncertainty() == {"LV": {"sv_ml": 9}}
    # one cycle: unknown
    rd.write_metrics({"metrics": last, "cycles": 1, "steps_last_cycle": steps})
    u = rd.uncertainty()
    assert u["LV"] is None and u["RV"] is None and "1 cycle" in u["unknown"]
    # the traces of a run restarted from another's state lack the cycles before the restart
    rd.write_traces({k: v[-steps - 1 :] for k, v in tr.items()})
    rd.write_metrics({"metrics": last, "cycles": 3, "steps_last_cycle": steps})
    u = rd.uncertainty()
    assert u["LV"] is None and "previous cycle" in u["unknown"]
