"""The run directory owns the file names and the traces format: what it writes it reads back."""

import numpy as np
import pytest

from heartpatch.rundir import RunDirectory, read_traces, write_traces
from heartpatch.units import KPA_TO_MMHG, MM3_TO_ML


def _traces(n=5):
    t = np.linspace(0.0, 1.0, n)
    return {"t": t, "p_LV": 1.0 + t, "V_LV": 1e5 * (1 + t), "alpha_LV": 50 * t, "q_av": 3e3 * t,
            "blood_volume": np.full(n, 5e6)}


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
