"""The result store of a study on disk: what is finished, what is in progress, what failed (SPEC 10).

::

    DIR/study.json                         the resolved study (every variant's case, hashes, groups, paper values)
    DIR/run.json                           the last invocation of the runner (jobs, ranks, wall time, states)
    DIR/variants/<name>/                   a finished variant: its run directory (:class:`heartpatch.rundir.RunDirectory`)
                                           with the record ``variant.json`` (hash, case hash, version, wall time)
    DIR/variants/<name>.tmp-<case hash>/   the variant being computed: the run's files and the worker's job.json,
                                           status.json, run.log and error.json; renamed to <name>/ when complete
    DIR/variants/<name>.failed.json        the last failed attempt (hash, message, return code, log)

A directory without a valid record is never read as a result, a re-run skips every variant whose record matches its
hash (cached), and an interrupted variant resumes from the checkpoint of its work directory. The files of the run
itself (metrics, traces, checkpoint, fields) are named by :class:`~heartpatch.rundir.RunDirectory` only.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
import uuid
from pathlib import Path

from heartpatch.errors import ConfigError
from heartpatch.output import atomic_write_json
from heartpatch.rundir import RunDirectory
from heartpatch.study.spec import Study, Variant

VARIANTS_DIR = "variants"
RECORD = "variant.json"
STATUS = "status.json"
ERROR = "error.json"
JOB = "job.json"
LOG = "run.log"
STUDY_JSON = "study.json"
RUN_JSON = "run.json"


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


# ==============================================================================================================
# Where things are
# ==============================================================================================================
def variants_path(out: str | Path) -> Path:
    """The folder of every variant's directory, work directory and failure record: ``DIR/variants``."""
    return Path(out) / VARIANTS_DIR


def variant_dir(out: str | Path, name: str) -> Path:
    """Where the finished variant ``name`` lives: ``variants/<name>``."""
    return variants_path(out) / name


def variant_run(out: str | Path, name: str) -> RunDirectory:
    """The run directory of the finished variant ``name`` (its metrics, traces, checkpoint and fields)."""
    return RunDirectory(variant_dir(out, name))


def _work_path(variants_dir: Path, name: str, case_hash: str) -> Path:
    return variants_dir / f"{name}.tmp-{case_hash}"


def _failed_path(variants_dir: Path, name: str) -> Path:
    return variants_dir / f"{name}.failed.json"


def work_dir(out: str | Path, variant: Variant) -> Path:
    """Where ``variant`` is computed (and resumed after an interruption): ``variants/<name>.tmp-<case hash>``."""
    return _work_path(variants_path(out), variant.name, variant.case_hash)


def job_path(work: Path) -> Path:
    """The job of the worker computing in the work directory ``work``."""
    return work / JOB


def write_job(work: Path, job: dict) -> Path:
    """The job of the worker computing in ``work`` (:func:`heartpatch.study.runner.make_job`)."""
    return atomic_write_json(job_path(work), job)


def log_path(work: Path) -> Path:
    """The log (stdout and stderr) of the workers that computed in ``work``."""
    return work / LOG


# ==============================================================================================================
# Records
# ==============================================================================================================
def finished_record(out: str | Path, name: str) -> dict | None:
    """The ``variant.json`` record of a finished variant, or None (missing, half-written or not a result)."""
    d = variant_dir(out, name)
    rec = _read_json(d / RECORD)
    if rec is None or rec.get("name") != name or not RunDirectory(d).has_metrics():
        return None
    return rec


def failure_record(out: str | Path, name: str) -> dict | None:
    """The failure record ``variants/<name>.failed.json`` of the last failed attempt, or None."""
    return _read_json(_failed_path(variants_path(out), name))


def cycles_done(directory: Path) -> int | None:
    """Cycles in a variant directory's checkpoint (None without one)."""
    return RunDirectory(directory).cycles_done()


def can_continue(directory: Path, max_cycles: int) -> bool:
    """A run of the same physics in ``directory`` can be continued: it has not done more cycles than allowed."""
    done = cycles_done(directory)
    return done is not None and done <= max_cycles


def plan_study(study: Study, out: str | Path) -> dict[str, str]:
    """What a run would do with each variant: "cached", "resume" (continue an unfinished or shorter run of the
    same physics from its checkpoint) or "run" (from the start)."""
    plan = {}
    for v in study.variants.values():
        rec = finished_record(out, v.name)
        max_cycles = v.config["heartbeat"]["max_cycles"]
        if rec is not None and rec.get("hash") == v.hash:
            plan[v.name] = "cached"
        elif can_continue(work_dir(out, v), max_cycles) or (
            rec is not None
            and rec.get("case_hash") == v.case_hash
            and can_continue(variant_dir(out, v.name), max_cycles)
        ):
            plan[v.name] = "resume"
        else:
            plan[v.name] = "run"
    return plan


def write_study_json(study: Study, out: str | Path) -> Path:
    """The resolved study (every variant's case, hash, groups, references, paper values) for the report."""
    return atomic_write_json(Path(out) / STUDY_JSON, study.to_dict())


def read_study_json(out: str | Path) -> Study:
    """The study a results directory was computed for (see :func:`write_study_json`)."""
    path = Path(out) / STUDY_JSON
    d = _read_json(path)
    if d is None:
        raise ConfigError(f"{out} is not a study results directory (no readable {STUDY_JSON})")
    return Study.from_dict(d)


def write_run_json(out: str | Path, record: dict) -> Path:
    """``run.json``: the last invocation of the runner (its settings, wall time and every variant's state)."""
    return atomic_write_json(Path(out) / RUN_JSON, record)


def read_run_json(out: str | Path) -> dict | None:
    """The ``run.json`` record of the last invocation of the runner, or None (never run, or unreadable)."""
    return _read_json(Path(out) / RUN_JSON)


# ==============================================================================================================
# A variant's work directory: prepared, published or recorded as failed
# ==============================================================================================================
def prepare_work_dir(variants_dir: Path, name: str, case_hash: str, max_cycles: int) -> Path:
    """The work directory ``<name>.tmp-<case hash>`` for the next attempt at a variant, ready for its worker.

    Work directories of other physics are removed; one that ran more cycles than now allowed is started afresh
    (a fresh run is what this configuration gives); without one, a finished result of the same physics (only
    the cycle budget or the output times changed) is copied to continue from, else an empty one is made. The
    previous attempt's error, status and record are removed.
    """
    variants_dir.mkdir(parents=True, exist_ok=True)
    final = variants_dir / name
    tmp = _work_path(variants_dir, name, case_hash)
    for stale in variants_dir.glob(f"{name}.tmp-*"):
        if stale != tmp and stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
    if tmp.exists() and RunDirectory(tmp).has_checkpoint() and not can_continue(tmp, max_cycles):
        shutil.rmtree(tmp)
    if not tmp.exists():
        rec = finished_record(variants_dir.parent, name)
        if rec is not None and rec.get("case_hash") == case_hash and can_continue(final, max_cycles):
            shutil.copytree(final, tmp, ignore=shutil.ignore_patterns(RECORD))
        else:
            tmp.mkdir()
    for f in (ERROR, STATUS, RECORD):
        (tmp / f).unlink(missing_ok=True)
    return tmp


def _publish(tmp: Path, final: Path) -> None:
    """Move a complete work directory into place; an old result is moved aside first, then deleted."""
    old = None
    if final.exists():
        old = final.with_name(f"{final.name}.old-{uuid.uuid4().hex[:8]}")
        final.rename(old)
    tmp.rename(final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def publish_variant(variants_dir: Path, name: str, tmp: Path, record: dict) -> Path:
    """Write the record into the finished work directory ``tmp``, rename it to ``variants/<name>`` and drop the
    failure record of an earlier attempt; returns the published directory."""
    atomic_write_json(tmp / RECORD, record)
    (tmp / STATUS).unlink(missing_ok=True)
    final = variants_dir / name
    _publish(tmp, final)
    _failed_path(variants_dir, name).unlink(missing_ok=True)
    return final


def record_failure(variants_dir: Path, name: str, record: dict) -> Path:
    """``variants/<name>.failed.json``: the failed attempt (its work directory stays for the next one)."""
    return atomic_write_json(_failed_path(variants_dir, name), record)


def is_finished(work: Path) -> bool:
    """The worker in ``work`` finished its run (it wrote the metrics)."""
    return RunDirectory(work).has_metrics()


def write_error(work: Path, record: dict) -> Path:
    """``error.json``: what stopped the worker in ``work`` (type, message, traceback)."""
    return atomic_write_json(work / ERROR, record)


def error_type(work: Path) -> str | None:
    """The type of what stopped the worker in ``work`` (``error.json``), e.g. "Interrupted", or None."""
    err = _read_json(work / ERROR)
    return None if err is None else err.get("type")


def error_message(work: Path, rc: int) -> str:
    """Why the worker in ``work`` failed: its ``error.json``, else its exit code and the tail of its log."""
    err = _read_json(work / ERROR)
    if err is not None:
        return f"{err.get('type', 'Error')}: {err.get('message', '')}".strip()
    try:
        tail = log_path(work).read_text().strip().splitlines()[-3:]
    except OSError:
        tail = []
    return f"worker exited with code {rc}" + (": " + " | ".join(tail) if tail else "")


# ==============================================================================================================
# The worker's progress
# ==============================================================================================================
class StatusFile:
    """The worker's progress (stage, cycle, phase) in ``status.json`` of its work directory, rewritten at most
    once a second."""

    def __init__(self, work: Path, active: bool, max_cycles: int):
        self.path, self.active, self.max_cycles = work / STATUS, active, max_cycles
        self.state = {"stage": "starting", "cycle": 0, "max_cycles": max_cycles, "phase": "", "started": time.time()}
        self._last = 0.0
        self._lock = threading.Lock()

    def update(self, force: bool = True, **kw) -> None:
        with self._lock:
            self.state.update(kw)
            now = time.monotonic()
            if self.active and (force or now - self._last > 1.0):
                self._last = now
                atomic_write_json(self.path, self.state)

    def progress(self, k: int, t: float, phase: str) -> None:
        """run_case's progress callback: cycle index k (from 0), time t [s], phase label."""
        self.update(force=False, stage="running", cycle=k + 1, phase=phase)


def read_status(work: Path) -> dict | None:
    """The last progress the worker in ``work`` reported (see :class:`StatusFile`), or None."""
    return _read_json(work / STATUS)


def clear_status(work: Path) -> None:
    """Forget the progress of an earlier attempt (before the variant is queued again)."""
    (work / STATUS).unlink(missing_ok=True)
