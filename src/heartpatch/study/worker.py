"""The process of one variant (``python -m heartpatch.study --worker JOB``), which dies with its runner.

A worker is started in a session of its own (a Ctrl-C in the terminal reaches the runner only, which stops its
workers in order), so a runner killed with SIGKILL would leave it running. Each worker therefore watches, in a
thread, the process that started it (``job["runner"]``: pid and start time; this works as well when the worker is
a grandchild under ``mpiexec -n M`` or a child of a Dask worker) and its claim on the variant
(:mod:`heartpatch.study.claim`, whose lease it renews). When the runner is gone, the claim is no longer its own, or
the worker gets SIGINT / SIGTERM, it stops **at the next time step** (the progress callback raises
:class:`WorkerStopped`, on every MPI rank at the same step), leaving the checkpoint of its last finished cycle for
the next attempt. Escalation, for a step that does not come: KeyboardInterrupt in the main thread after
:data:`STEP_GRACE` s (at once while the model is still being built), ``os._exit`` :data:`EXIT_GRACE` s later.
"""

from __future__ import annotations

import _thread
import json
import os
import signal
import threading
import time
import traceback
from pathlib import Path

from mpi4py import MPI

from heartpatch.config import CaseConfig, validate
from heartpatch.errors import HeartpatchError
from heartpatch.run import run_case
from heartpatch.study.claim import REFRESH_SECONDS, is_alive, read_claim
from heartpatch.study.store import StatusFile, write_error

#: how long a stop request waits for the next time step before the main thread is interrupted (s)
STEP_GRACE = float(os.environ.get("HEARTPATCH_STOP_GRACE", "20"))
#: how long after that the process is ended outright (s)
EXIT_GRACE = 10.0
#: how often the watch looks at the runner and the claim (s)
POLL_SECONDS = 0.5


class WorkerStopped(KeyboardInterrupt):
    """The worker was asked to stop (its runner is gone, a signal, its claim lost); raised at a step boundary."""


class Stopper:
    """Stop requests of a worker: from its watch thread, from signals; honoured at the next step (:meth:`check`)."""

    def __init__(self, comm, job: dict, status: StatusFile):
        self.comm, self.status = comm, status
        self.runner = job.get("runner")
        claim = job.get("claim") or {}
        self.claim_path = Path(claim["path"]) if claim.get("path") else None
        self.claim_token = claim.get("token")
        self.reason: str | None = None
        self.requested_at: float | None = None
        self.stepping = False  # inside the heartbeat (steps come); before it, a request interrupts at once
        self.interrupted = False
        self._done = threading.Event()

    # -------------------------------------------------------------------------------------------------- requests
    def request(self, reason: str) -> None:
        if self.reason is None:
            self.reason, self.requested_at = reason, time.monotonic()
            print(f"worker: stopping at the next step: {reason}", flush=True)

    def on_signal(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.reason is not None or not self.stepping:
            self.interrupted = True
            raise WorkerStopped(self.reason or f"{name}")
        self.request(name)

    def check(self) -> None:
        """At a step boundary: stop here if asked (the same step on every MPI rank)."""
        stop = self.reason is not None
        if self.comm.size > 1:
            stop = self.comm.allreduce(stop, op=MPI.LOR)
        if stop:
            self.interrupted = True
            raise WorkerStopped(self.reason or "another rank was asked to stop")

    def progress(self, k: int, t: float, phase: str) -> None:
        """run_case's progress callback: the status file, then the stop check."""
        self.stepping = True
        self.status.progress(k, t, phase)
        self.check()

    # ----------------------------------------------------------------------------------------------------- watch
    def start(self) -> None:
        threading.Thread(target=self._watch, name="runner-watch", daemon=True).start()

    def stop_watching(self) -> None:
        self._done.set()

    def _watch(self) -> None:
        last_refresh = 0.0
        while not self._done.wait(POLL_SECONDS):
            if self.runner is not None and not is_alive(self.runner):
                self.request(f"its runner (pid {self.runner['pid']}) is gone")
            if self.claim_path is not None and self.comm.rank == 0:
                info, _ = read_claim(self.claim_path)
                if info is None or info.get("token") != self.claim_token:
                    self.request(f"its claim {self.claim_path.name} is no longer its own")
                elif time.monotonic() - last_refresh > REFRESH_SECONDS:
                    last_refresh = time.monotonic()
                    try:
                        os.utime(self.claim_path)
                    except OSError:
                        pass
            if self.reason is None:
                continue
            waited = time.monotonic() - self.requested_at
            if not self.interrupted and (waited > STEP_GRACE or not self.stepping):
                self.interrupted = True
                _thread.interrupt_main()
            if waited > (STEP_GRACE if self.stepping else 0.0) + EXIT_GRACE:
                print(f"worker: no step boundary within {waited:.0f} s, exiting", flush=True)
                os._exit(130)


def worker_main(job_file: str | Path) -> int:
    """Entry point of a variant's process: run its case in its work directory; errors go to ``error.json``.

    Exit code 0 done, 130 stopped (:class:`Stopper`), else the error's exit code.
    """
    job_file = Path(job_file)
    tmp = job_file.parent
    comm = MPI.COMM_WORLD
    job = json.loads(job_file.read_text())
    status = StatusFile(tmp, comm.rank == 0, int(job["data"].get("heartbeat", {}).get("max_cycles", 0)))
    stopper = Stopper(comm, job, status)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, stopper.on_signal)
    stopper.start()
    try:
        if stopper.claim_path is not None and comm.rank == 0:
            info, _ = read_claim(stopper.claim_path)
            if info is None or info.get("token") != stopper.claim_token:
                raise WorkerStopped(f"no claim on this variant ({stopper.claim_path} is not this job's)")
        cfg = validate(CaseConfig, job["data"], source=f"variant '{job['name']}'")
        status.update(stage="building", max_cycles=cfg.heartbeat.max_cycles)
        run_case(cfg, tmp, comm, restart=job.get("restart"), resume=True, progress=stopper.progress)
        return 0
    except BaseException as exc:  # every failure is recorded for the study table
        stopper.stop_watching()
        if isinstance(exc, KeyboardInterrupt):
            reason = stopper.reason or str(exc) or "interrupted"
            print(f"worker: stopped ({reason}); the next attempt resumes from the last finished cycle", flush=True)
            if comm.rank == 0:
                write_error(tmp, {"type": "Interrupted", "message": reason, "traceback": None})
            return 130
        if comm.rank == 0:
            user = isinstance(exc, HeartpatchError)
            write_error(
                tmp,
                {
                    "type": type(exc).__name__,
                    "message": str(exc) if user or str(exc) else repr(exc),
                    "traceback": None if user else traceback.format_exc(),
                },
            )
        traceback.print_exc()
        if isinstance(exc, HeartpatchError):
            return exc.exit_code
        if comm.size > 1:
            comm.Abort(1)
        return 1
    finally:
        stopper.stop_watching()
