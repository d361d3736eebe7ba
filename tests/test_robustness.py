"""Robustness (issue 7): bad input, solver failure, crash safety, reproducibility.

- Every user input is validated before any compute, with ONE message naming the field and what is allowed,
  and exit code 2 (no traceback unless --debug).
- A failing solve (Newton divergence, NaN/Inf, an inverted element, a non-positive cavity volume) cuts the
  step back; if it persists the run stops with exit code 3 saying where (cycle, time, phase), with the last
  good state saved.
- Results and checkpoints are written atomically; a run killed by SIGKILL resumes from its checkpoint and
  loses no finished work.
- The same case gives the same metrics on 1 and 2 MPI ranks and on a re-run, and every output records the
  configuration, package version and mesh hash that produced it.

The three real heartbeats (uninterrupted on 1 rank, on 2 ranks, killed and resumed) run concurrently in
subprocesses on the tiny case (coarse BiV, P1, 2 cycles).
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import heartpatch
from _meshes import gmsh_box
from heartpatch.cli import app
from heartpatch.errors import ConfigError, HeartpatchError, MeshError, MissingTagError, SolverError

VENV_BIN = Path(sys.executable).parent
HEARTPATCH = str(VENV_BIN / "heartpatch")
MPIEXEC = str(VENV_BIN / "mpiexec")

#: the brief's tiny case: one cycle takes ~6-10 s on one core
TINY = """\
name = "tiny"
[geometry]
resolution = "coarse"
[numerics]
degree = 1
[heartbeat]
dt_active = 0.01
dt_passive = 0.05
dt_min = 0.001
max_cycles = 2
min_cycles = 2
output_times = [0.0, 0.2]
"""
METRIC_KEYS = ("edv_ml", "esv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg")

runner = CliRunner()


def write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text))
    return path


def check(*args) -> tuple[int, str, BaseException | None]:
    """``heartpatch check ...`` in process: (exit code, output, the user error raised or None)."""
    result = runner.invoke(app, ["check", *map(str, args)])
    exc = result.exception
    if exc is not None and not isinstance(exc, HeartpatchError | SystemExit):
        raise exc
    code = exc.exit_code if isinstance(exc, HeartpatchError) else result.exit_code
    return code, result.output, exc if isinstance(exc, HeartpatchError) else None


def cli(*args, env=None, timeout=120) -> subprocess.CompletedProcess:
    """The installed ``heartpatch`` program in a subprocess."""
    return subprocess.run([HEARTPATCH, *map(str, args)], capture_output=True, text=True, env=env, timeout=timeout)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """A mesh cache shared by the in-process tests and the subprocesses, holding the coarse BiV."""
    from heartpatch.geometry import biv_ellipsoid

    root = tmp_path_factory.mktemp("cache")
    biv_ellipsoid(resolution="coarse", cache_dir=root / "meshes")
    return root


@pytest.fixture(scope="module")
def env(cache) -> dict:
    return dict(os.environ, HEARTPATCH_CACHE=str(cache))


# ==============================================================================================================
# Real runs of the tiny case, started once and in parallel
# ==============================================================================================================
class Runs:
    """The reference run (1 rank) and the 2-rank run, in the background; the kill test runs meanwhile."""

    def __init__(self, root: Path, env: dict):
        self.root, self.env = root, env
        self.case = write(root / "tiny.toml", TINY)
        self.out = {"1": root / "ranks1", "2": root / "ranks2"}
        self.procs = {
            "1": self._start([HEARTPATCH, "run", self.case, "--out", self.out["1"]]),
            "2": self._start([MPIEXEC, "-n", "2", HEARTPATCH, "run", self.case, "--out", self.out["2"]]),
        }

    def _start(self, cmd) -> subprocess.Popen:
        return subprocess.Popen(list(map(str, cmd)), env=self.env, start_new_session=True, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip

    def result(self, key: str) -> Path:
        p = self.procs[key]
        output, _ = p.communicate(timeout=600)
        assert p.returncode == 0, output
        return self.out[key]

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


@pytest.fixture(scope="module")
def runs(tmp_path_factory, env):
    r = Runs(tmp_path_factory.mktemp("runs"), env)
    yield r
    r.stop()


def read_traces(path: Path) -> dict[str, np.ndarray]:
    with open(path) as fh:
        rows = list(csv.reader(fh))
    data = np.array(rows[1:], dtype=float)
    return {name: data[:, j] for j, name in enumerate(rows[0])}


def stray_temporaries(directory: Path) -> list[Path]:
    return [p for p in directory.rglob("*") if ".tmp" in p.name]


def test_killed_run_resumes_from_its_checkpoint_and_loses_no_finished_work(runs, env, tmp_path):
    """SIGKILL of the whole process group during cycle 2; the same command resumes after cycle 1 and ends with
    the same metrics, continuous traces and no temporaries; a re-run of the finished run computes nothing."""
    out = tmp_path / "killed"
    cmd = [HEARTPATCH, "run", str(runs.case), "--out", str(out)]
    p = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not (out / "checkpoint.npz").is_file():
        assert p.poll() is None, "the run ended before its first checkpoint"
        assert time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(0.5)  # into cycle 2
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL
    assert not (out / "metrics.json").exists()  # nothing that looks like a finished result
    from heartpatch.checkpoint import inspect_checkpoint

    state = inspect_checkpoint(out / "checkpoint.npz").state
    assert state["cycles_done"] == 1 and state["cycle_end"] is True and state["degree"] == 1

    resumed = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from" in resumed.stderr and "after cycle 1" in resumed.stderr
    assert "cycle 1:" not in resumed.stderr  # cycle 1 was not recomputed
    m = json.loads((out / "metrics.json").read_text())
    assert m["cycles"] == 2 and len(m["seconds_per_cycle"]) == 2 and len(m["periodicity_errors"]) == 2
    for c in ("LV", "RV"):
        assert all(np.isfinite(m["metrics"][c][k]) for k in METRIC_KEYS)
    tr = read_traces(out / "traces.csv")
    t = tr["t_s"]
    assert t[0] == 0.0 and t[-1] == pytest.approx(2.0) and np.all(np.diff(t) > 0)  # continuous, no repeats
    assert np.count_nonzero(np.isclose(t, 1.0)) == 1
    assert np.allclose(tr["V_LV_mL"], tr["V_0D_LV_mL"], rtol=1e-6)  # the coupling held across the resume
    assert np.ptp(tr["blood_volume_mL"]) / tr["blood_volume_mL"][0] < 1e-7  # and blood was conserved
    assert sorted(p.name for p in (out / "fields").iterdir()) == [  # the last cycle's fields only
        "cycle01_0.000T.vtu", "cycle01_0.200T.vtu", "cycle01_cellwise.bp", "cycle01_displacement.bp"]
    assert stray_temporaries(out) == []

    # same result as the uninterrupted run; cycle 1 (restored from the checkpoint) identical to print precision
    ref = runs.result("1")
    m_ref = json.loads((ref / "metrics.json").read_text())
    for c in ("LV", "RV"):
        for k in METRIC_KEYS:
            assert m["metrics"][c][k] == pytest.approx(m_ref["metrics"][c][k], rel=1e-6), (c, k)
    tr_ref = read_traces(ref / "traces.csv")
    first = t <= 1.0 + 1e-12
    assert np.array_equal(t, tr_ref["t_s"])
    for k in tr:
        assert np.allclose(tr[k][first], tr_ref[k][first], rtol=1e-7, atol=1e-6), k

    # a finished run, run again: resumes after cycle 2, computes no cycle, reports the same metrics
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert "after cycle 2" in again.stderr and "cycle 2:" not in again.stderr
    m2 = json.loads((out / "metrics.json").read_text())
    assert m2["metrics"] == m["metrics"] and m2["seconds_per_cycle"] == m["seconds_per_cycle"]


def test_same_metrics_on_one_and_two_ranks_with_provenance(runs):
    """1 vs 2 MPI ranks: equal to solver tolerance; metrics.json records config, version and mesh hash."""
    from heartpatch.config import load_case
    from heartpatch.geometry import BiVParameters, geometry_hash

    m1 = json.loads((runs.result("1") / "metrics.json").read_text())
    m2 = json.loads((runs.result("2") / "metrics.json").read_text())
    for c in ("LV", "RV"):
        for k in METRIC_KEYS:
            assert m2["metrics"][c][k] == pytest.approx(m1["metrics"][c][k], rel=1e-6), (c, k)
    assert m1["cycles"] == m2["cycles"] == 2
    cfg = load_case(runs.case)
    for m, size in ((m1, 1), (m2, 2)):
        prov = m["provenance"]
        assert prov["mpi_size"] == size
        assert prov["heartpatch_version"] == heartpatch.__version__
        assert prov["mesh_hash"] == geometry_hash("biv", BiVParameters(), "coarse")
        assert prov["config"] == cfg.model_dump(mode="json")


# ==============================================================================================================
# Malformed configurations: one message naming the field and what is allowed, exit code 2
# ==============================================================================================================
BAD_CASES = {
    "unknown key": ("[material]\nbff = 1.0\n", "unknown key 'material.bff'; did you mean 'b_ff'?"),
    "wrong type": ('[numerics]\ndegree = "two"\n', "numerics.degree: Input should be 1 or 2"),
    "negative radius": ("[geometry.parameters]\nlv_endo_r_short = -3.0\n",
                        "geometry.parameters: biv geometry parameter lv_endo_r_short = -3.0 must be a positive length"),
    "unknown geometry parameter": ("[geometry.parameters]\nrv_wal = 6.0\n",
                                   "unknown biv parameter 'rv_wal' (did you mean 'rv_wall'?)"),
    "nested ellipsoids": ("[geometry.parameters]\nlv_epi_r_short = 20.0\n", "lv_epi_r_short = 20.0 must exceed"),
    "negative activation": ("[activation]\nalpha_max_rv = -1.0\n",
                            "activation.alpha_max_rv: Input should be greater than or equal to 0"),
    "period shorter than systole": ("[circulation.parameters]\nT = 0.5\n", "must satisfy 0 < t_ed < t_es < T"),
    "twitch beyond the period": ("[circulation.parameters]\nT = 0.7\n", "the ventricular twitch [t_ed, t_ed + 1.8"),
    "period in ms": ("[circulation.parameters]\nT = 800.0\nt_ed = 200.0\nt_es = 530.0\n",
                     "T = 800 s; the cycle length is in seconds, allowed 0.1 <= T <= 5 s"),
    "unknown circulation parameter": ("[circulation.parameters]\nR_ar_sy = 1e-4\n",
                                      "circulation.parameters: unknown parameter 'R_ar_sy' (did you mean 'R_ar_sys'?)"),
    "negative resistance": ("[circulation.parameters]\nR_ven_sys = -1e-5\n", "'R_ven_sys' must be > 0"),
    "output time outside the cycle": ("[heartbeat]\noutput_times = [0.2, 1.5]\n",
                                      "heartbeat.output_times are fractions of the period, each in [0, 1)"),
    "step too coarse for the twitch": ("[heartbeat]\ndt_active = 0.09\ndt_passive = 0.1\n",
                                       "heartbeat.dt_active = 0.09 s cannot resolve the ventricular twitch"),
    "step order": ("[heartbeat]\ndt_min = 0.1\n", "heartbeat needs dt_min <= dt_active <= dt_passive"),
    "missing mesh file": ('[geometry]\nkind = "file"\npath = "nowhere.msh"\n', "geometry.path: file not found"),
    "missing activation table": ('[activation]\ntable = "nowhere.csv"\n', "activation.table: file not found"),
    "path without kind file": ('[geometry]\npath = "heart.msh"\n',
                               "geometry.path is used only with geometry.kind = 'file'"),
    "LV geometry for the heartbeat": ('[geometry]\nkind = "lv"\n', "geometry.kind = 'lv' has no RV"),
    "verification-law parameters": ("[material.parameters]\nC = 2.0\n",
                                    "material.parameters applies to the verification laws"),
    "unknown law parameter": ('[material]\nlaw = "guccione"\n[material.parameters]\nb_ff = 2.0\n',
                              "unknown parameter of law 'guccione' 'b_ff' (did you mean 'b_f'?)"),
    "infarct radii": ("[infarct]\ncore_radius = 20.0\nborder_radius = 10.0\n",
                      "infarct.border_radius = 10.0 mm must exceed infarct.core_radius = 20.0 mm"),
    "infarct centre off the wall": ("[infarct]\ncentre = [0.0, 0.0, -40.0]\n", "mm from the LV epicardium"),
    "infarct centre under the RV": ("[infarct]\ncentre = [0.0, 38.2, -40.0]\n", "lies under the RV"),
    "border zone reaching the base": ("[infarct]\nborder_radius = 80.0\n",
                                      "infarct.border_radius = 80 mm reaches the base (valve plane)"),
    "surface patch reaching the base": ('[infarct]\n[patch]\nkind = "surface"\nradius = 70.0\n',
                                        "patch.radius = 70 mm reaches the base"),
    "patch without infarct": ("[patch]\nactivation = 0.5\n", "patch: a patch needs an infarct"),
    "surface patch with fibers": ('[infarct]\n[patch]\nkind = "surface"\nfibers = "native"\n',
                                  "patch.fibers applies to transmural patches only"),
    "invalid TOML": ("[geometry\n", "invalid TOML"),
}  # fmt: skip


@pytest.mark.parametrize("name", list(BAD_CASES))
def test_bad_case_gets_one_clear_message(name, tmp_path, monkeypatch):
    """Each malformed case: a ConfigError (exit code 2) whose message names the field and the allowed values."""
    import heartpatch.geometry.idealized as geo

    monkeypatch.setattr(geo, "_generated_geometry", lambda *a, **k: pytest.fail("validation built a mesh"))
    text, expected = BAD_CASES[name]
    code, _, exc = check(write(tmp_path / "case.toml", text))
    assert isinstance(exc, ConfigError) and code == 2
    assert expected in str(exc)
    assert len(str(exc).splitlines()) == 1


def test_all_problems_of_a_case_are_listed_together(tmp_path):
    case = write(tmp_path / "case.toml", '[geometry]\nkind = "lv"\n[circulation.parameters]\nT = 0.5\n')
    _, _, exc = check(case)
    lines = str(exc).splitlines()
    assert lines[0] == "2 problems in case 'case':"
    assert "geometry.kind = 'lv' has no RV" in lines[1] and "0 < t_ed < t_es < T" in lines[2]


def test_inflation_targets_are_validated(tmp_path):
    both = write(tmp_path / "both.toml", "[inflation]\nlv_pressure_mmHg = 8.0\nlv_volume_mL = 150.0\n")
    _, _, exc = check(both, "--for", "inflate")
    assert "not both and not neither" in str(exc)
    rv_on_lv = write(tmp_path / "lv.toml", '[geometry]\nkind = "lv"\n[inflation]\nrv_pressure_mmHg = 4.0\n')
    _, _, exc = check(rv_on_lv, "--for", "inflate")
    assert "an RV target (rv_pressure_mmHg / rv_volume_mL) needs an RV" in str(exc)
    ok = write(tmp_path / "ok.toml", '[geometry]\nkind = "lv"\nresolution = "coarse"\n[inflation]\nlv_pressure_mmHg = 8.0\n')
    code, output, exc = check(ok, "--for", "inflate")
    assert exc is None and code == 0 and "valid for heartpatch inflate" in output


def test_a_valid_case_is_summarized_without_meshing(tmp_path, monkeypatch):
    import heartpatch.geometry.idealized as geo
    from heartpatch.geometry import BiVParameters, geometry_hash

    monkeypatch.setattr(geo, "_generated_geometry", lambda *a, **k: pytest.fail("check built a mesh"))
    code, output, exc = check(write(tmp_path / "tiny.toml", TINY))
    assert exc is None and code == 0
    assert "valid for heartpatch run" in output
    assert geometry_hash("biv", BiVParameters(), "coarse")[:12] in output  # the mesh hash, computed not meshed
    assert "T = 1 s, t_ed = 0.2 s, t_es = 0.53 s" in output


def test_run_and_inflate_validate_before_building_anything(tmp_path, monkeypatch):
    """The whole case (here: the circulation timing, an inflation target) is checked before any mesh."""
    import heartpatch.heart
    import heartpatch.study_runs

    def computing(*args, **kwargs):
        pytest.fail("a computation started before the case was validated")

    for mod, name in ((heartpatch.heart, "build_heart"), (heartpatch.study_runs, "run_case"),
                      (heartpatch.study_runs, "run_inflation")):  # fmt: skip
        monkeypatch.setattr(mod, name, computing)
    case = write(tmp_path / "case.toml", "[circulation.parameters]\nt_es = 0.9\n")
    result = runner.invoke(app, ["run", str(case), "--out", str(tmp_path / "out")])
    assert isinstance(result.exception, ConfigError) and "'t_es' (0.9): the ventricular twitch" in str(result.exception)
    result = runner.invoke(app, ["run", str(case), "--restart", str(tmp_path / "none.npz")])
    assert isinstance(result.exception, ConfigError) and "--restart: checkpoint not found" in str(result.exception)
    result = runner.invoke(app, ["inflate", "--lv-pressure", "8", "--lv-volume", "150"])
    assert isinstance(result.exception, ConfigError) and "not both and not neither" in str(result.exception)


def test_program_prints_one_line_and_exit_code_and_traceback_only_with_debug(tmp_path, env):
    bad = write(tmp_path / "bad.toml", "[heartbeat]\nmax_cycles = 0\n")
    r = cli("check", bad, env=env)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"error: {bad}: heartbeat.max_cycles: Input should be greater than or equal to 1 (got 0)"
    ]
    assert "Traceback" not in r.stderr
    r = cli("--debug", "check", bad, env=env)
    assert r.returncode == 2 and "Traceback" in r.stderr and "ConfigError" in r.stderr
    r = cli("run", tmp_path / "missing.toml", env=env)
    assert r.returncode == 2 and r.stderr.strip() == f"error: case file not found: {tmp_path / 'missing.toml'}"
    r = cli("run", bad, "--out", "/proc/heartpatch-not-writable", env=env)  # validation first: still the config
    assert r.returncode == 2 and "heartbeat.max_cycles" in r.stderr


# --------------------------------------------------------------------------------------------------------------
# activation tables
# --------------------------------------------------------------------------------------------------------------
def _table(tmp_path, text: str) -> Path:
    path = tmp_path / "alpha.csv"
    path.write_text(text)
    return write(tmp_path / "case.toml", f'[activation]\ntable = "{path}"\n')


GOOD_TABLE = "t_s,alpha_LV_kPa,alpha_RV_kPa\n" + "".join(f"{t:.2f},{50 * t:.3f},{30 * t:.3f}\n" for t in np.arange(0, 1.01, 0.1))


@pytest.mark.parametrize(
    "text, expected",
    [
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,x\n1,2,3\n", "not a table of numbers with the header"),
        ("", "not a table of numbers"),
        ("t_s,alpha_LV_kPa\n0,1\n0.5,2\n1,1\n", "no column alpha_RV_kPa (columns: alpha_LV_kPa)"),
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,1\n0.5,-2,1\n1,1,1\n", "alpha_LV must be finite and >= 0 kPa"),
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,1\n0.5,2,1\n0.4,1,1\n", "strictly increasing"),
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,1\n0.2,2,1\n0.4,1,1\n", "covers [0, 0.4] s, but one whole cycle"),
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,1\n0.6,2,1\n1.2,1,1\n", "times must lie in [0, T = 1.0] s"),
    ],
)
def test_bad_activation_table(tmp_path, text, expected):
    _, _, exc = check(_table(tmp_path, text))
    assert isinstance(exc, ConfigError) and expected in str(exc) and "activation.table" in str(exc)


def test_good_activation_table_and_its_exclusive_keys(tmp_path):
    case = _table(tmp_path, GOOD_TABLE)
    code, output, exc = check(case)
    assert exc is None and code == 0 and "peak alpha LV 50 kPa, RV 30 kPa" in output
    case.write_text(case.read_text() + "alpha_max_lv = 80.0\n")
    _, _, exc = check(case)
    assert "activation.alpha_max_lv scales the default twitch only" in str(exc)


# --------------------------------------------------------------------------------------------------------------
# meshes: tags, inverted and degenerate elements
# --------------------------------------------------------------------------------------------------------------
def lv_box_mesh(path: Path, size: float = 6.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A box [0,10]x[0,20]x[0,30] with LV_ENDO (x = 0), EPI (x = 10), BASE (z = 30): an LV-only tagging.

    Writes the gmsh .msh with named groups; returns points, tets, tagged triangles and their tags (1, 3, 4).
    """
    groups = {"LV_ENDO": (1, "x", 0.0), "EPI": (3, "x", 10.0), "BASE": (4, "z", 30.0)}
    return gmsh_box(groups, size, path)[:4]


def _vtu(path: Path, points, tets, tris, values) -> Path:
    import meshio

    meshio.write(path, meshio.Mesh(points, [("tetra", tets), ("triangle", tris)],
                                   cell_data={"gmsh:physical": [np.zeros(len(tets), int), values]}))  # fmt: skip
    path.with_suffix(".json").write_text(json.dumps({"markers": {"LV_ENDO": 1, "EPI": 3, "BASE": 4}}))
    return path


def _mesh_case(tmp_path, mesh: Path, extra: str = "") -> Path:
    return write(tmp_path / f"{mesh.stem}.toml", f'[geometry]\nkind = "file"\npath = "{mesh}"\n{extra}')


def test_biv_case_on_an_lv_only_mesh_names_the_missing_tag(tmp_path):
    mesh = tmp_path / "lv_box.msh"
    lv_box_mesh(mesh)
    _, _, exc = check(_mesh_case(tmp_path, mesh))
    assert isinstance(exc, MissingTagError) and exc.exit_code == 2 and exc.tag == "RV_ENDO"
    assert str(exc) == (f"geometry.path {mesh} has no surface tag 'RV_ENDO' (needed by the coupled BiV heartbeat "
                        "(heartpatch run)); tags present: LV_ENDO=1, EPI=3, BASE=4")  # fmt: skip
    lv = _mesh_case(tmp_path, mesh, "[inflation]\nlv_pressure_mmHg = 8.0\n")
    code, output, exc = check(lv, "--for", "inflate")  # an LV inflation needs no RV
    assert exc is None and code == 0 and "tags LV_ENDO=1, EPI=3, BASE=4" in output
    rv = _mesh_case(tmp_path, mesh, "[inflation]\nrv_pressure_mmHg = 4.0\n")
    _, _, exc = check(rv, "--for", "inflate")
    assert isinstance(exc, MissingTagError) and "'RV_ENDO' (needed by passive inflation)" in str(exc)
    geo_params = _mesh_case(tmp_path, mesh, "[geometry.parameters]\nrv_wall = 4.0\n")
    _, _, exc = check(geo_params)
    assert "geometry.parameters applies to the built-in hearts" in str(exc)


def test_inverted_and_degenerate_elements_are_refused(tmp_path):
    points, tets, tris, values = lv_box_mesh(tmp_path / "box.msh")
    interior = np.flatnonzero(np.all((points > 1e-6) & (points < np.array([10, 20, 30]) - 1e-6), axis=1))
    v = int(interior[0])
    cell = tets[np.flatnonzero((tets == v).any(axis=1))[0]]
    a, b, c = points[[k for k in cell if k != v]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    inverted, flat = points.copy(), points.copy()
    inverted[v] -= 2.0 * ((points[v] - a) @ n) * n  # mirrored through the opposite face
    flat[v] -= ((points[v] - a) @ n) * n  # onto the opposite face: zero volume
    _, _, exc = check(_mesh_case(tmp_path, _vtu(tmp_path / "inverted.vtu", inverted, tets, tris, values)))
    assert isinstance(exc, MeshError) and exc.exit_code == 2
    assert "inverted/overlapping tetrahedra" in str(exc) and "repair the mesh" in str(exc)
    _, _, exc = check(_mesh_case(tmp_path, _vtu(tmp_path / "flat.vtu", flat, tets, tris, values)))
    assert isinstance(exc, MeshError) and "1 degenerate (zero-volume)" in str(exc)
    stl = tmp_path / "heart.stl"
    stl.write_text("solid heart\n")
    _, _, exc = check(_mesh_case(tmp_path, stl))
    assert isinstance(exc, MeshError) and "unsupported mesh format '.stl'" in str(exc)


# --------------------------------------------------------------------------------------------------------------
# restart checkpoints
# --------------------------------------------------------------------------------------------------------------
def fake_checkpoint(path: Path, fields=("u",), **state) -> Path:
    arrays = {}
    for f in fields:
        arrays[f"{f}__X"] = np.zeros((4, 3))
        arrays[f"{f}__values"] = np.zeros((4, 3))
    arrays["state__x"] = np.zeros(18)
    arrays["state__json"] = np.frombuffer(json.dumps(state).encode(), dtype=np.uint8)
    np.savez(path, **arrays)
    return path


def test_restart_checkpoint_is_validated(tmp_path):
    case = write(tmp_path / "tiny.toml", TINY)
    dynamic = write(tmp_path / "dyn.toml", TINY.replace("[heartbeat]\n", '[heartbeat]\nmode = "dynamic"\n'))
    _, _, exc = check(case, "--restart", tmp_path / "none.npz")
    assert str(exc) == f"--restart: checkpoint not found: {tmp_path / 'none.npz'}"
    (tmp_path / "text.npz").write_text("not a checkpoint")
    _, _, exc = check(case, "--restart", tmp_path / "text.npz")
    assert "is not a heartpatch checkpoint" in str(exc) and "not an .npz archive" in str(exc)
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    _, _, exc = check(case, "--restart", tmp_path / "other.npz")
    assert "is not a heartpatch checkpoint" in str(exc)
    p2 = fake_checkpoint(tmp_path / "p2.npz", degree=2, cycle_end=True)
    _, _, exc = check(case, "--restart", p2)
    assert "holds P2 displacements, this case has numerics.degree = 1" in str(exc)
    quasi = fake_checkpoint(tmp_path / "quasi.npz", degree=1, cycle_end=True)
    _, _, exc = check(dynamic, "--restart", quasi)
    assert "written by a quasi-static run (no fields u_n, v_n, a_n)" in str(exc)
    mid = fake_checkpoint(tmp_path / "failed.npz", degree=1, cycle_end=False, t=0.3)
    _, _, exc = check(case, "--restart", mid)
    assert "is the last good state of a failed run (t = 0.3 s, within a cycle)" in str(exc)
    other_mesh = fake_checkpoint(tmp_path / "mesh.npz", degree=1, cycle_end=True, mesh_hash="0" * 64)
    _, _, exc = check(case, "--restart", other_mesh)
    assert "was written for another mesh" in str(exc)
    code, output, exc = check(case, "--restart", fake_checkpoint(tmp_path / "ok.npz", degree=1, cycles_done=3))
    assert exc is None and code == 0 and "state after 3 cycle(s)" in output


# ==============================================================================================================
# Solver failure: cut-back, then a clean stop that says where, with the last good state kept
# ==============================================================================================================
@pytest.fixture(scope="module")
def heart(cache):
    from heartpatch.config import CaseConfig
    from heartpatch.heart import build_heart

    cfg = CaseConfig.model_validate({"geometry": {"resolution": "coarse"}, "numerics": {"degree": 1}})
    return build_heart(cfg, cache_dir=cache / "meshes")


def fresh_heartbeat(heart, dt_min=1e-3):
    """A heartbeat from the unloaded state on the shared heart."""
    from heartpatch.config import CaseConfig
    from heartpatch.heartbeat import CoupledHeartbeat, TimeStepping
    from heartpatch.study_runs import build_activation, build_circulation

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
    monkeypatch.setattr(hb.mech, "cavity_volumes",
                        lambda: {"LV": 1.0e5, "RV": -1.0} if in_step["on"] else volumes())  # fmt: skip
    with pytest.raises(SolverError, match=r"heartbeat failed at t = 0\.0\d+ s \(cycle 1, phase: .*\) even with "
                                          r"dt = .*: a cavity volume became non-positive"):  # fmt: skip
        hb.run_cycle()
    assert hb.t == 0.0 and hb.result.step_cuts == 3  # 0.05 -> 0.025 -> 0.0125 (< 2 dt_min: give up)


def test_diverging_run_exits_3_saying_where_and_keeps_the_last_good_state(tmp_path, env):
    """Newton limited to one iteration cannot converge: the step is cut back, then the run stops (exit 3) with
    cycle, time and phase; failure.json and the last good state are written, no metrics, no temporaries."""
    case = write(tmp_path / "diverge.toml", TINY.replace("degree = 1\n", "degree = 1\nmax_iterations = 1\n")
                 .replace("dt_min = 0.001", "dt_min = 0.005"))  # fmt: skip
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


def test_dt_min_does_not_change_the_case_hash():
    """A run that failed at dt_min resumes from its checkpoint with a smaller dt_min; other steps start anew."""
    from heartpatch.config import CaseConfig
    from heartpatch.study_runs import case_hash

    base = CaseConfig.model_validate({"heartbeat": {"dt_min": 1e-3}})
    assert case_hash(base) == case_hash(CaseConfig.model_validate({"heartbeat": {"dt_min": 1e-4}}))
    assert case_hash(base) != case_hash(CaseConfig.model_validate({"heartbeat": {"dt_min": 1e-3, "dt_active": 4e-3}}))


# ==============================================================================================================
# Crash safety of the writers themselves
# ==============================================================================================================
WRITER = """
import sys, numpy as np
from pathlib import Path
import heartpatch
from mpi4py import MPI
from dolfinx import fem, mesh
from heartpatch.checkpoint import save_checkpoint
from heartpatch.output import atomic_write_json
out = Path(sys.argv[1])
domain = mesh.create_unit_cube(MPI.COMM_WORLD, 4, 4, 4)
u = fem.Function(fem.functionspace(domain, ("Lagrange", 1, (3,))))
big = np.arange(3_000_000, dtype=float)
for i in range(1_000_000):
    u.x.array[:] = i
    save_checkpoint(out / "checkpoint.npz", {"u": u}, {"i": i, "x": big + i})
    atomic_write_json(out / "metrics.json", {"i": i, "values": list(range(20000))})
"""


def test_sigkill_during_a_write_leaves_the_previous_complete_files(tmp_path):
    """Killed while a checkpoint is being written (its temporary exists): the checkpoint and metrics on disk
    are complete and consistent; the temporary left behind is removed on resume."""
    from heartpatch.checkpoint import inspect_checkpoint, remove_temporaries

    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    p = subprocess.Popen([sys.executable, str(script), str(tmp_path)], start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while True:  # wait for a second write to be under way
            assert p.poll() is None and time.monotonic() < deadline
            if (tmp_path / "checkpoint.npz").exists() and list(tmp_path.glob(".checkpoint.npz.*.tmp.npz")):
                break
            time.sleep(0.002)
        os.killpg(p.pid, signal.SIGKILL)
    finally:
        p.wait()
    left = stray_temporaries(tmp_path)
    assert left and all(f.name.startswith(".") for f in left)  # hidden: never mistaken for results
    info = inspect_checkpoint(tmp_path / "checkpoint.npz")
    with np.load(tmp_path / "checkpoint.npz") as data:
        i = info.state["i"]
        assert np.array_equal(data["state__x"], np.arange(3_000_000, dtype=float) + i)
        assert np.all(data["u__values"] == i)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["values"] == list(range(20000)) and metrics["i"] in (i - 1, i)
    assert sorted(remove_temporaries(tmp_path)) == sorted(left) and stray_temporaries(tmp_path) == []
    assert oct((tmp_path / "metrics.json").stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
