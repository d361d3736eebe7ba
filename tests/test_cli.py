"""The command-line program end to end on small cases: inflate, run, show."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from _cases import ONE_CYCLE, tiny_case
from typer.testing import CliRunner

from heartpatch.cli import app

runner = CliRunner()


def invoke(*args):
    result = runner.invoke(app, list(args))
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result


def test_help_lists_the_commands():
    result = invoke("--help")
    assert result.exit_code == 0
    for cmd in ("mesh", "inflate", "run", "show", "circulation"):
        assert cmd in result.output


def test_command_table_is_what_the_program_offers():
    """cli.COMMANDS names every subcommand: nothing registered outside it, nothing in it unregistered."""
    import typer.main

    from heartpatch.cli import COMMANDS

    assert set(typer.main.get_command(app).commands) == set(COMMANDS)


def test_inflate_writes_pv_curve_fields_and_provenance(tmp_path):
    out = tmp_path / "inf"
    result = invoke(
        "inflate",
        "--lv-pressure",
        "4",
        "--rv-pressure",
        "2",
        "--steps",
        "2",
        "--resolution",
        "coarse",
        "--degree",
        "1",
        "--out",
        str(out),
    )
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(open(out / "pv.csv")))
    assert len(rows) >= 3
    assert float(rows[-1]["p_LV_mmHg"]) == pytest.approx(4.0)
    assert float(rows[-1]["V_LV_mL"]) > float(rows[0]["V_LV_mL"])
    summary = json.loads((out / "summary.json").read_text())
    prov = summary["provenance"]
    assert prov["mesh_hash"] and prov["heartpatch_version"]
    assert prov["config"]["geometry"]["resolution"] == "coarse"
    for name in ("pv.png", "displacement.bp", "lambda_f.bp"):
        assert (out / name).exists()


def test_run_writes_metrics_traces_loops_fields(tmp_path):
    case = tmp_path / "case.toml"
    case.write_text(tiny_case(heartbeat=ONE_CYCLE))
    out = tmp_path / "run"
    result = invoke("run", str(case), "--out", str(out))
    assert result.exit_code == 0, result.output
    m = json.loads((out / "metrics.json").read_text())
    for c in ("LV", "RV"):
        assert m["metrics"][c]["sv_ml"] > 0
        assert 0 < m["metrics"][c]["ef"] < 1
    assert m["provenance"]["mesh_hash"]
    header = open(out / "traces.csv").readline().split(",")
    assert "p_LV_mmHg" in header and "q_av_mL_per_s" in header
    assert (out / "pv_loops.png").exists() and (out / "checkpoint.npz").exists()
    assert any((out / "fields").glob("*displacement.bp"))
    # the self-contained snapshot at t = 0.2 T: every cell, the displacement at the vertices, fiber stretch
    import meshio

    snap = meshio.read(out / "fields" / "cycle00_0.200T.vtu")
    assert snap.cells_dict["tetra"].shape[0] > 1000
    lam = snap.cell_data["lambda_f"][0]
    assert np.all(np.isfinite(lam)) and 0.7 < lam.min() and lam.max() < 1.4 and lam.std() > 1e-3
    assert np.abs(snap.point_data["displacement"]).max() > 0.1  # mm: the heart has filled


def test_snapshot_vtu_holds_the_fields_at_the_vertices(tmp_path):
    """A P2 displacement that is linear in x is written exactly at the vertices; DG0 values cell by cell."""
    import meshio
    from dolfinx import fem, mesh
    from mpi4py import MPI

    from heartpatch.output import write_snapshot_vtu

    domain = mesh.create_unit_cube(MPI.COMM_WORLD, 3, 3, 3)
    u = fem.Function(fem.functionspace(domain, ("Lagrange", 2, (3,))))
    u.interpolate(lambda x: np.vstack([2 * x[0], x[1] - x[2], 0.5 + 0 * x[0]]))
    c = fem.Function(fem.functionspace(domain, ("DG", 0)))
    c.interpolate(lambda x: x[0] + 10 * x[1])
    path = write_snapshot_vtu(tmp_path / "s.vtu", domain, {"displacement": u}, {"c": c})
    snap = meshio.read(path)
    X, U = snap.points, snap.point_data["displacement"]
    assert np.allclose(U, np.c_[2 * X[:, 0], X[:, 1] - X[:, 2], np.full(len(X), 0.5)])
    centres = X[snap.cells_dict["tetra"]].mean(axis=1)
    assert np.allclose(snap.cell_data["c"][0], centres[:, 0] + 10 * centres[:, 1])
    assert snap.cells_dict["tetra"].shape[0] == domain.topology.index_map(3).size_global


def test_show_renders_a_patched_heart(tmp_path):
    case = tmp_path / "case.toml"
    case.write_text(
        '[geometry]\nresolution = "coarse"\n[infarct]\n[patch]\nkind = "transmural"\nfibers = "longitudinal"\n'
    )
    out = tmp_path / "show"
    result = invoke("show", str(case), "--out", str(out))
    assert result.exit_code == 0, result.output
    for name in ("regions.png", "patch.png", "fibers.png", "tissue.vtu"):
        assert (out / name).stat().st_size > 1000
