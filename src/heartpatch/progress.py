"""Progress that shows outside a terminal: plain lines at a steady rate for CI logs and batch jobs.

The long commands (``heartpatch run``, ``inflate``, ``study``) draw a rich live display on a terminal. Written to
a file or a pipe (a CI log, a SLURM job's output) a live display shows nothing until it stops, so there
:class:`PlainProgress` prints one self-contained line at a steady rate instead::

    [heartpatch] tiny: cycle 1, t = 0.310 s (0.39 T), ejection, LV 97.2 mmHg 84.1 mL, step 41, elapsed 0:00:23

A line is due every ``HEARTPATCH_PROGRESS_INTERVAL`` seconds of wall time (default 10) or every
:data:`EVERY_STEPS` steps, whichever comes first, and on the first step. The lines go through the command's
rich console, which is quiet on MPI ranks other than 0, so a parallel run prints each line once.
``HEARTPATCH_PROGRESS=plain`` forces the plain lines on a terminal too, ``live`` turns them off.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

#: a plain line at least every this many steps (besides the wall-time interval)
EVERY_STEPS = 25
#: default wall-time interval between plain lines, seconds
INTERVAL_SECONDS = 10.0


def rank_console(comm):
    """The rich console of a long command: on stderr, quiet on MPI ranks other than 0 of ``comm``."""
    from rich.console import Console

    return Console(stderr=True, quiet=comm.rank != 0)


def wants_plain(console) -> bool:
    """Whether ``console`` (a rich Console) should get plain progress lines: its stream is not a terminal.

    ``HEARTPATCH_PROGRESS=plain`` / ``live`` overrides the detection.
    """
    mode = os.environ.get("HEARTPATCH_PROGRESS", "auto").strip().lower()
    if mode == "plain":
        return True
    if mode == "live":
        return False
    return not console.is_terminal


def interval_seconds() -> float:
    """The wall-time interval of the plain lines: ``HEARTPATCH_PROGRESS_INTERVAL`` (s) or the default 10 s."""
    raw = os.environ.get("HEARTPATCH_PROGRESS_INTERVAL")
    try:
        value = float(raw) if raw else INTERVAL_SECONDS
    except ValueError:
        value = INTERVAL_SECONDS
    return value if value >= 0 else INTERVAL_SECONDS


def format_elapsed(seconds: float) -> str:
    """``H:MM:SS`` of a wall time in seconds."""
    s = int(max(seconds, 0.0))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class PlainProgress:
    """Plain progress lines at a steady rate, printed through a rich console (no markup, never wrapped).

    Parameters
    ----------
    console : rich.console.Console
        Where the lines go (quiet on ranks other than 0).
    label : str
        What is running (the case name), the start of every line.
    enabled : bool, optional
        Default: :func:`wants_plain` of the console.
    every_seconds, every_steps : optional
        The rate: a line when either many seconds or steps passed since the last one.
    clock : callable
        Wall time in seconds (for tests).
    """

    def __init__(
        self,
        console,
        label: str,
        enabled: bool | None = None,
        every_seconds: float | None = None,
        every_steps: int = EVERY_STEPS,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.console = console
        self.label = label
        self.enabled = wants_plain(console) if enabled is None else enabled
        self.every_seconds = interval_seconds() if every_seconds is None else every_seconds
        self.every_steps = max(int(every_steps), 1)
        self.clock = clock
        self.start = clock()
        self._last_time: float | None = None
        self._last_step = 0
        self.steps = 0
        self.lines = 0

    def due(self) -> bool:
        """Whether the next line is due (first step, interval elapsed or ``every_steps`` steps since the last)."""
        if self._last_time is None:
            return True
        return self.clock() - self._last_time >= self.every_seconds or self.steps - self._last_step >= self.every_steps

    def note(self, text: str) -> None:
        """One plain line now (e.g. the start of a long phase without steps), not counted as a step."""
        if self.enabled:
            elapsed = format_elapsed(self.clock() - self.start)
            self.console.print(
                f"[heartpatch] {self.label}: {text}, elapsed {elapsed}", markup=False, highlight=False, soft_wrap=True
            )

    def step(self, *parts: str, force: bool = False) -> bool:
        """One step done; print ``label: part, part, ..., step N, elapsed H:MM:SS`` if a line is due.

        Returns whether a line was printed.
        """
        self.steps += 1
        if not self.enabled or not (force or self.due()):
            return False
        now = self.clock()
        text = ", ".join(
            [*(p for p in parts if p), f"step {self.steps}", f"elapsed {format_elapsed(now - self.start)}"]
        )
        self.console.print(f"[heartpatch] {self.label}: {text}", markup=False, highlight=False, soft_wrap=True)
        self._last_time, self._last_step = now, self.steps
        self.lines += 1
        return True
