"""Checkpoints (issue 7): a restart checkpoint is validated before the run; results and checkpoints are written
atomically (a SIGKILL during a write leaves the previous complete files); the time-step floor dt_min is not part of
the case hash, so a run that failed at dt_min resumes with a smaller one.

A real run killed and resumed from its checkpoint is in test_reproducibility.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from _cases import TINY, check, stray_temporaries, write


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
    # a quasi-static state starts a dynamic run (the wall at rest in it, CoupledHeartbeat.load)
    quasi = fake_checkpoint(tmp_path / "quasi.npz", degree=1, cycle_end=True)
    code, _, exc = check(dynamic, "--restart", quasi)
    assert exc is None and code == 0
    mid = fake_checkpoint(tmp_path / "failed.npz", degree=1, cycle_end=False, t=0.3)
    _, _, exc = check(case, "--restart", mid)
    assert "is the last good state of a failed run (t = 0.3 s, within a cycle)" in str(exc)
    other_mesh = fake_checkpoint(tmp_path / "mesh.npz", degree=1, cycle_end=True, mesh_hash="0" * 64)
    _, _, exc = check(case, "--restart", other_mesh)
    assert "was written for another mesh" in str(exc)
    code, output, exc = check(case, "--restart", fake_checkpoint(tmp_path / "ok.npz", degree=1, cycles_done=3))
    assert exc is None and code == 0 and "state after 3 cycle(s)" in output


def test_dt_min_does_not_change_the_case_hash():
    """A run that failed at dt_min resumes from its checkpoint with a smaller dt_min; other steps start anew."""
    from heartpatch.config import CaseConfig
    from heartpatch.run import case_hash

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


#: the hashes of two cases as computed before any key of HASH_NEUTRAL existed (commit d96b1e3, version 0.2.0)
PINNED_HASHES = {
    "default": ({}, "3845f34cd98e0a29"),
    "surface patch on the coarse infarcted heart": (
        {"infarct": {"kappa": 10.7}, "patch": {"kind": "surface"}, "geometry": {"resolution": "coarse"}},
        "5009b8f38c83a8cc",
    ),
}


def test_new_case_keys_at_their_neutral_value_keep_the_computed_hashes():
    """A key added to the case schema must not invalidate every cached study and calibration: at the value that
    means "as before" it is left out of the hash (config.HASH_NEUTRAL). A deliberate change of the physics of the
    default case changes these pinned hashes (and the package version) on purpose."""
    from heartpatch.config import CaseConfig
    from heartpatch.run import case_hash

    for what, (data, expected) in PINNED_HASHES.items():
        assert case_hash(CaseConfig.model_validate(data)) == expected, what


def test_a_quasi_static_case_hashes_the_dynamic_keys_it_does_not_use_as_before():
    """rho and rho_inf act only in dynamic runs: a quasi-static case hashes as it did when rho_inf defaulted to 0.8
    (its results stay cached), while a dynamic case hashes the spectral radius it really runs with."""
    from heartpatch.config import CaseConfig
    from heartpatch.run import case_hash

    def h(**heartbeat):
        return case_hash(CaseConfig.model_validate({"heartbeat": heartbeat}))

    assert CaseConfig().heartbeat.rho_inf == 0.0
    assert h() == h(rho_inf=0.8) == h(rho_inf=0.3, rho=2e-6) == PINNED_HASHES["default"][1]
    assert h(mode="dynamic") != h(mode="dynamic", rho_inf=0.8) != h()
    assert h(mode="dynamic", rho_inf=0.0) == h(mode="dynamic")


def test_a_dynamic_case_starts_from_its_quasi_static_lead_in(tmp_path):
    """heartbeat.lead_in = "quasistatic" (the default): a dynamic case not started from a checkpoint first runs
    its quasi-static twin to the end of its cycles in out/lead_in and beats from that state; a re-run resumes the
    dynamic run itself without computing the lead-in again; lead_in = "none" starts from rest."""
    from _cases import FAST_BEATS, tiny_case

    from heartpatch.config import load_case
    from heartpatch.run import LEAD_IN, run_case

    def case(**heartbeat):
        path = tmp_path / f"case_{len(list(tmp_path.glob('case_*')))}.toml"
        path.write_text(tiny_case(heartbeat={**FAST_BEATS, "mode": "dynamic", **heartbeat}))
        return load_case(path)

    out = tmp_path / "run"
    summary = run_case(case(), out)
    lead = out / LEAD_IN
    assert (lead / "checkpoint.npz").is_file() and summary["lead_in"]["cycles"] == 1
    assert json.loads((lead / "metrics.json").read_text())["provenance"]["config"]["heartbeat"]["mode"] == "quasistatic"
    first = np.genfromtxt(out / "traces.csv", delimiter=",", names=True)
    end_of_lead = np.genfromtxt(lead / "traces.csv", delimiter=",", names=True)
    for c in ("V_LV_mL", "V_RV_mL"):  # the dynamic beat starts where the quasi-static lead-in ended
        assert abs(first[c][0] - end_of_lead[c][-1]) < 1e-6
        assert abs(first[c][0] - end_of_lead[c][0]) > 1e-3  # ... not from rest
    stamp = (lead / "metrics.json").stat().st_mtime_ns
    again = run_case(case(), out)
    assert (lead / "metrics.json").stat().st_mtime_ns == stamp and again["metrics"] == summary["metrics"]
    (out / "checkpoint.npz").unlink()  # killed before the first dynamic beat ended: the finished lead-in is kept
    anew = run_case(case(), out)
    assert (lead / "metrics.json").stat().st_mtime_ns == stamp
    assert anew["metrics"]["LV"]["sv_ml"] == pytest.approx(summary["metrics"]["LV"]["sv_ml"], rel=1e-9)
    plain = tmp_path / "plain"
    run_case(case(lead_in="none"), plain)
    assert not (plain / LEAD_IN).exists()
