"""Outputs other tools open (issue 16, items 5 and 6): the last cycle as a ParaView time series (.pvd of VTU
snapshots), and plain progress lines at a steady rate when the output is not a terminal (CI logs, batch jobs)."""

from __future__ import annotations

import io
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from _cases import ONE_CYCLE, runner, tiny_case, write
from rich.console import Console

from heartpatch.cli import app
from heartpatch.output import read_pvd, write_pvd
from heartpatch.progress import PlainProgress, format_elapsed, wants_plain
from heartpatch.rundir import RunDirectory


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_plain_progress_prints_at_a_steady_rate():
    """A line on the first step, then when 10 s or 25 steps passed since the last one, whichever is first."""
    out = io.StringIO()
    console = Console(file=out, width=60)  # a StringIO is not a terminal
    assert wants_plain(console)
    clock = Clock()
    p = PlainProgress(console, "tiny", every_seconds=10.0, every_steps=25, clock=clock)
    printed = []
    for i in range(100):  # 1 s per step for 100 s: by time, every 10 steps
        clock.t = float(i)
        if p.step(f"cycle {1 + i // 50}", f"t = {0.01 * i:.3f} s", "filling"):
            printed.append(i)
    assert printed == list(range(0, 100, 10))
    lines = out.getvalue().splitlines()
    assert len(lines) == 10  # never wrapped, even past the console width
    assert lines[3] == "[heartpatch] tiny: cycle 1, t = 0.300 s, filling, step 31, elapsed 0:00:30"
    assert lines[-1].startswith("[heartpatch] tiny: cycle 2, t = 0.900 s")
    clock2 = Clock()
    fast = PlainProgress(Console(file=io.StringIO()), "x", every_seconds=10.0, every_steps=25, clock=clock2)
    hits = [i for i in range(60) if fast.step("s")]  # no wall time passes: by steps
    assert hits == [0, 25, 50]
    assert format_elapsed(3725.9) == "1:02:05"


def test_no_plain_lines_on_a_terminal(monkeypatch):
    out = io.StringIO()
    tty = Console(file=out, force_terminal=True)
    assert not wants_plain(tty)
    assert not PlainProgress(tty, "x").step("a") and out.getvalue() == ""
    monkeypatch.setenv("HEARTPATCH_PROGRESS", "plain")
    assert wants_plain(tty)
    monkeypatch.setenv("HEARTPATCH_PROGRESS", "live")
    assert not wants_plain(Console(file=io.StringIO()))


def test_pvd_lists_the_last_cycle_snapshots_in_time_order(tmp_path):
    rd = RunDirectory(tmp_path / "run")
    rd.create()
    for k in (0, 1):
        for f in (0.4, 0.0, 0.2):
            rd.snapshot(k, f).write_text("vtu")
    path = rd.write_last_cycle_series(1, T=0.8)
    assert path == rd.fields / "last_cycle.pvd"
    root = ET.parse(path).getroot()
    assert root.get("type") == "Collection"
    entries = read_pvd(path)
    assert [t for t, _ in entries] == pytest.approx([0.0, 0.16, 0.32])
    assert [p.name for _, p in entries] == ["cycle01_0.000T.vtu", "cycle01_0.200T.vtu", "cycle01_0.400T.vtu"]
    assert all(p.is_file() for _, p in entries)
    # relative names: the run directory can be moved
    assert all("/" not in d.get("file") for d in root.iter("DataSet"))
    write_pvd(tmp_path / "x.pvd", [(1.0, tmp_path / "b.vtu"), (0.5, tmp_path / "a.vtu")])
    assert [p.name for _, p in read_pvd(tmp_path / "x.pvd")] == ["a.vtu", "b.vtu"]
    rd.prepare(resumed=False)  # a fresh start clears the series with the snapshots
    assert not path.exists() and not rd.snapshots()


def test_run_writes_a_last_cycle_series_and_plain_progress(tmp_path):
    """A one-cycle run: fields/last_cycle.pvd lists the snapshots at the output times, each opens with meshio and
    pyvista with the displacement, fibre stretch, active stress and wall label; the captured (non-terminal) output
    has plain progress lines with cycle, time, phase and elapsed time."""
    import meshio

    case = write(tmp_path / "case.toml", tiny_case(heartbeat={**ONE_CYCLE, "output_times": [0.0, 0.2, 0.4]}))
    out = tmp_path / "run"
    result = runner.invoke(app, ["run", str(case), "--out", str(out)])
    assert result.exit_code == 0, result.output
    rd = RunDirectory(out)
    entries = read_pvd(rd.last_cycle_series)
    from heartpatch.config import load_case
    from heartpatch.heart import circulation_parameters

    T = circulation_parameters(load_case(case)).T
    assert [t for t, _ in entries] == pytest.approx([0.0, 0.2 * T, 0.4 * T])
    assert [p.name for _, p in entries] == [f"cycle00_{f:.3f}T.vtu" for f in (0.0, 0.2, 0.4)]
    shapes, tension = [], []
    for _, p in entries:
        snap = meshio.read(p)
        tension.append(snap.cell_data["active_stress"][0].max())
        assert {"lambda_f", "active_stress", "ventricle_wall"} <= set(snap.cell_data)
        assert set(np.unique(snap.cell_data["ventricle_wall"][0])) == {0.0, 1.0, 2.0}
        shapes.append(snap.point_data["displacement"])
    # the heart moves between the output times, and one of them is in systole (active tension, kPa)
    assert np.abs(shapes[2] - shapes[0]).max() > 0.1
    assert max(tension) > 1.0
    import pyvista as pv

    reader = pv.get_reader(str(rd.last_cycle_series))
    assert reader.time_values == pytest.approx([0.0, 0.2 * T, 0.4 * T])
    reader.set_active_time_value(0.2 * T)
    block = reader.read()
    assert block[0].n_cells == len(meshio.read(entries[1][1]).cells_dict["tetra"])
    plain = [line for line in result.output.splitlines() if line.startswith("[heartpatch] tiny:")]
    assert len(plain) >= 2, result.output
    assert "cycle 1/1" in plain[-1] and " T)" in plain[-1] and "elapsed 0:" in plain[-1]
    assert any(ph in result.output for ph in ("filling", "ejection", "isovolumic"))


def test_study_progress_line_counts_the_variants():
    from heartpatch.study.runner import VariantState, progress_line

    states = {
        "a": VariantState("a", "healthy", "g", state="done"),
        "b": VariantState("b", "fibrotic", "g", state="running", detail="cycle 2/3, ejection"),
        "c": VariantState("c", "patch", "g"),
        "d": VariantState("d", "broken", "g", state="failed"),
    }
    assert progress_line(states) == "1 queued, 1 running, 1 done, 1 failed; running: fibrotic (cycle 2/3, ejection)"
