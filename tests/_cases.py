"""The tiny case and the ways the tests run heartpatch on a case (not a test module).

``check`` runs ``heartpatch check`` in process, ``cli`` the installed program in a subprocess; the tiny case is the
brief's (coarse BiV, P1, 2 cycles).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from typer.testing import CliRunner

from heartpatch.cli import app
from heartpatch.errors import HeartpatchError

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


def stray_temporaries(directory: Path) -> list[Path]:
    return [p for p in directory.rglob("*") if ".tmp" in p.name]
