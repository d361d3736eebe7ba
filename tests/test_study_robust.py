"""A study runner that owns its workers, one writer per variant (issue 19).

The claim file (``variants/<name>.lock``) is tested on its own: exclusive, released, stale when its processes are
dead or its pid is reused, a lease for another host. Then real runs of ``heartpatch study`` on a tiny study (two
variants, coarse BiV, P1, two large-step cycles: ~30 s each on one core), as a user would: two runners at once on
one directory, a runner killed with SIGKILL (its process group, as a shell does) mid-variant and resumed, a runner
stopped with Ctrl-C (SIGINT).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from _cases import HEARTPATCH, cli, tiny_study
from heartpatch.rundir import RunDirectory
from heartpatch.study import VARIANTS_DIR, variant_run
from heartpatch.study.claim import (
    LEASE_SECONDS,
    Claim,
    claim_path,
    describe,
    hostname,
    process_start,
    read_claim,
    try_claim,
)


# ==============================================================================================================
# the claim
# ==============================================================================================================
def _write_claim(path: Path, **record) -> None:
    path.write_text(json.dumps({"token": "old", "host": hostname(), "lease_seconds": LEASE_SECONDS, **record}))


def test_a_claim_is_exclusive_names_its_holder_and_is_released(tmp_path):
    mine = try_claim(tmp_path, "healthy")
    assert isinstance(mine, Claim) and claim_path(tmp_path, "healthy").is_file()
    held = try_claim(tmp_path, "healthy")
    assert isinstance(held, dict) and held["processes"][0] == {"pid": os.getpid(), "start": process_start(os.getpid())}
    assert describe(held).startswith(f"held by pid {os.getpid()} on host {hostname()}")
    assert isinstance(try_claim(tmp_path, "fibrotic"), Claim)  # one claim per variant
    mine.release()
    assert not claim_path(tmp_path, "healthy").exists()
    again = try_claim(tmp_path, "healthy")
    assert isinstance(again, Claim) and again.token != mine.token
    mine.release()  # no longer its own: leaves the new holder's claim alone
    assert again.owned()


def test_a_claim_of_dead_processes_or_of_a_reused_pid_is_stale_and_taken_over(tmp_path):
    path = claim_path(tmp_path, "v")
    dead = subprocess.Popen(["true"])
    dead.wait()
    _write_claim(path, processes=[{"pid": dead.pid, "start": 1}])
    taken = try_claim(tmp_path, "v")
    assert isinstance(taken, Claim) and read_claim(path)[0]["token"] == taken.token != "old"
    taken.release()
    # this process's pid, but another start time: the pid was reused, the claimer is gone
    _write_claim(path, processes=[{"pid": os.getpid(), "start": process_start(os.getpid()) - 1}])
    assert isinstance(try_claim(tmp_path, "v"), Claim)


def test_a_claim_of_another_host_holds_while_its_lease_is_fresh(tmp_path):
    path = claim_path(tmp_path, "v")
    _write_claim(path, host="node-elsewhere", processes=[{"pid": 1, "start": 1}])
    held = try_claim(tmp_path, "v")
    assert isinstance(held, dict) and describe(held).startswith("held by pid 1 on host node-elsewhere")
    old = time.time() - LEASE_SECONDS - 5
    os.utime(path, (old, old))  # its holder stopped renewing the lease
    assert isinstance(try_claim(tmp_path, "v"), Claim)


def test_a_claim_being_written_holds_for_a_while(tmp_path):
    path = claim_path(tmp_path, "v")
    path.write_text("")  # its creator between open(O_EXCL) and write
    assert try_claim(tmp_path, "v") == {}
    old = time.time() - 60
    os.utime(path, (old, old))
    assert isinstance(try_claim(tmp_path, "v"), Claim)


# ==============================================================================================================
# real runners
# ==============================================================================================================
TINY2 = tiny_study("tiny2", max_cycles=2, min_cycles=2)
NAMES = ("healthy", "fibrotic")


def _study_file(tmp_path: Path) -> Path:
    toml = tmp_path / "tiny2.toml"
    toml.write_text(TINY2)
    return toml


def _interactive_signals() -> None:
    """SIGINT as an interactive shell leaves it for a command (the default action), even when this test session
    itself was started in the background of a non-interactive shell, which ignores SIGINT for its children."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(toml: Path, out: Path, log: Path, *extra: str) -> subprocess.Popen:
    """``heartpatch study`` as a shell starts it: its own process group (a SIGKILL to it is a shell's kill)."""
    with open(log, "w") as f:
        return subprocess.Popen(
            [HEARTPATCH, "study", str(toml), "--out", str(out), "--jobs", "2", "--no-report", *extra],
            stdout=f,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_interactive_signals,
        )


def workers_of(out: Path) -> list[int]:
    """The live worker processes (``python -m heartpatch.study --worker DIR/...``) of results directory ``out``."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            args = (d / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if "--worker" in args and any(str(out) in a for a in args):
            pids.append(int(d.name))
    return pids


def wait_for(condition, timeout: float, what: str, poll: float = 0.2) -> float:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll)
    return time.monotonic() - t0


def work_dirs(out: Path) -> list[Path]:
    return sorted((out / VARIANTS_DIR).glob("*.tmp-*"))


def attempts(out: Path, name: str) -> int:
    """Workers started for variant ``name``: the ``=== <time> <command>`` headers of its run.log."""
    logs = list((out / VARIANTS_DIR).glob(f"{name}.tmp-*/run.log")) + [out / VARIANTS_DIR / name / "run.log"]
    return sum(log.read_text().count("\n=== ") for log in logs if log.is_file())


def lv(out: Path, name: str) -> dict:
    return variant_run(out, name).read_metrics()["metrics"]["LV"]


@pytest.fixture(scope="module")
def concurrent(tmp_path_factory):
    """Two runners started at once on one directory; their result is also the uninterrupted reference."""
    tmp = tmp_path_factory.mktemp("concurrent")
    toml, out = _study_file(tmp), tmp / "res"
    runners = [_start(toml, out, tmp / f"runner{i}.log") for i in (1, 2)]
    for r in runners:
        r.wait(timeout=600)
    return out, [r.returncode for r in runners], [(tmp / f"runner{i}.log").read_text() for i in (1, 2)]


@pytest.mark.slow
def test_two_concurrent_runners_compute_every_variant_once(concurrent):
    out, codes, logs = concurrent
    assert codes == [0, 0], logs
    for name in NAMES:
        assert attempts(out, name) == 1, name  # one worker per variant, over both runners
        rec = json.loads((out / VARIANTS_DIR / name / "variant.json").read_text())
        assert rec["name"] == name
    assert not list((out / VARIANTS_DIR).glob("*.lock*")) and not work_dirs(out)  # claims released
    # each runner reports each variant: computed by itself, or (after waiting for its claim) by the other one
    for name in NAMES:
        done = sum(f"done {name}" in log for log in logs)
        taken = sum(f"cached {name}: computed by another runner" in log for log in logs)
        assert (done, taken) == (1, 1), (name, logs)
    assert lv(out, "fibrotic")["sv_ml"] < lv(out, "healthy")["sv_ml"]


@pytest.mark.slow
def test_sigkill_of_the_runner_takes_its_workers_and_the_study_resumes_alike(concurrent, tmp_path):
    reference, _, _ = concurrent
    toml, out = _study_file(tmp_path), tmp_path / "res"
    runner = _start(toml, out, tmp_path / "killed.log")
    # mid-variant: both variants have finished their first cycle (checkpoint) and not their second
    wait_for(
        lambda: len(work_dirs(out)) == 2 and all(RunDirectory(w).has_checkpoint() for w in work_dirs(out)),
        400,
        "the first cycle of both variants",
        poll=0.1,
    )
    assert len(workers_of(out)) == 2
    os.killpg(runner.pid, signal.SIGKILL)  # the whole process group, as a shell's kill -9 -PGID
    runner.wait()
    gone = wait_for(lambda: not workers_of(out), 30, "the orphaned workers to stop")
    assert gone < 10.0, f"workers outlived their runner by {gone:.1f} s"
    assert not any(RunDirectory(w).has_metrics() for w in work_dirs(out))  # killed mid-variant
    for w in work_dirs(out):
        assert "stopped (its runner (pid" in (w / "run.log").read_text()
    res = cli("study", toml, "--out", out, "--jobs", "2", "--no-report", timeout=600)
    assert res.returncode == 0, res.stderr
    for name in NAMES:
        log = (out / VARIANTS_DIR / name / "run.log").read_text()
        assert attempts(out, name) == 2 and "resuming from" in log and "after cycle 1" in log
        got, ref = lv(out, name), lv(reference, name)
        for key in ("edv_ml", "esv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg"):
            assert got[key] == pytest.approx(ref[key], rel=1e-7), (name, key)
    assert not list((out / VARIANTS_DIR).glob("*.lock*"))


@pytest.mark.slow
def test_ctrl_c_stops_every_worker_and_prints_the_resume_command(tmp_path):
    toml, out = _study_file(tmp_path), tmp_path / "res"
    runner = _start(toml, out, tmp_path / "runner.log")

    def stepping():
        status = [json.loads((w / "status.json").read_text()) for w in work_dirs(out) if (w / "status.json").is_file()]
        return len(status) == 2 and all(s.get("stage") == "running" for s in status)

    wait_for(stepping, 400, "both variants to be stepping")
    os.killpg(runner.pid, signal.SIGINT)  # Ctrl-C in the terminal: the runner's group (workers have their own)
    t0 = time.monotonic()
    rc = runner.wait(timeout=120)
    seconds = time.monotonic() - t0
    out_text = (tmp_path / "runner.log").read_text()
    assert rc == 130, out_text
    assert seconds < 30.0
    assert workers_of(out) == []  # the runner waited for them
    assert f"heartpatch study {toml} --out {out} --jobs 2 --no-report" in out_text
    assert "resume with:" in out_text
    for w in work_dirs(out):
        log = (w / "run.log").read_text()
        assert "worker: stopping at the next step: SIGINT" in log and "worker: stopped (SIGINT)" in log
        assert json.loads((w / "error.json").read_text())["type"] == "Interrupted"
    assert not list((out / VARIANTS_DIR).glob("*.lock*")) and not list((out / VARIANTS_DIR).glob("*.failed.json"))


# ==============================================================================================================
# runners on a Dask cluster: the tasks outlive a cancelled future, so they watch the runner's lease
# ==============================================================================================================
@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c.scheduler_address


def _stepping(out: Path) -> bool:
    status = [json.loads((w / "status.json").read_text()) for w in work_dirs(out) if (w / "status.json").is_file()]
    return len(status) == 2 and all(s.get("stage") == "running" for s in status)


@pytest.mark.slow
def test_ctrl_c_of_a_dask_study_stops_the_workers_on_the_cluster(dask_cluster, tmp_path):
    toml, out = _study_file(tmp_path), tmp_path / "res"
    runner = _start(toml, out, tmp_path / "runner.log", "--scheduler", dask_cluster)
    wait_for(lambda: _stepping(out), 400, "both variants to be stepping on the cluster")
    assert len(workers_of(out)) == 2 and list((out / VARIANTS_DIR).glob(".runner-*.json"))
    os.killpg(runner.pid, signal.SIGINT)
    rc = runner.wait(timeout=150)
    text = (tmp_path / "runner.log").read_text()
    assert rc == 130, text
    assert workers_of(out) == []  # stopped (by their Dask tasks) before the runner returned
    assert "resume with:" in text and f"--scheduler {dask_cluster}" in text
    for w in work_dirs(out):
        log = (w / "run.log").read_text()
        assert "runner: its study runner stopped; stopping the worker" in log, log
        assert "worker: stopped (SIGINT)" in log
        assert json.loads((w / "error.json").read_text())["type"] == "Interrupted"
    assert not list((out / VARIANTS_DIR).glob("*.lock*")) and not list((out / VARIANTS_DIR).glob(".runner-*"))
    assert not list((out / VARIANTS_DIR).glob("*.failed.json"))


@pytest.mark.slow
def test_sigkill_of_a_dask_study_runner_stops_the_workers_on_the_cluster(dask_cluster, tmp_path):
    toml, out = _study_file(tmp_path), tmp_path / "res"
    runner = _start(toml, out, tmp_path / "runner.log", "--scheduler", dask_cluster)
    wait_for(lambda: _stepping(out), 400, "both variants to be stepping on the cluster")
    os.killpg(runner.pid, signal.SIGKILL)
    runner.wait()
    gone = wait_for(lambda: not workers_of(out), 90, "the workers of the killed runner to stop")
    assert gone < 45.0, f"workers outlived their runner by {gone:.1f} s"
    for w in work_dirs(out):
        assert f"runner: its study runner (pid {runner.pid}) is gone" in (w / "run.log").read_text()
    wait_for(lambda: not list((out / VARIANTS_DIR).glob("*.lock")), 30, "the claims to be released")
