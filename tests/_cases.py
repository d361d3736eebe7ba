"""The tiny case and the ways the tests run heartpatch on a case (not a test module).

``check`` runs ``heartpatch check`` in process, ``cli`` the installed program in a subprocess; the tiny case is the
brief's (coarse BiV, P1, 2 cycles). ``tiny_case`` writes it with any section changed (also as a study's or design's
``[base]``), ``tiny_study`` the tiny study every runner test uses; no test writes the tiny case out by hand.
"""

from __future__ import annotations

import json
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

#: the sections of the brief's tiny case (coarse BiV, P1, 2 cycles): one cycle takes ~6-10 s on one core
TINY_SECTIONS = {
    "geometry": {"resolution": "coarse"},
    "numerics": {"degree": 1},
    "heartbeat": {
        "dt_active": 0.01,
        "dt_passive": 0.05,
        "dt_min": 0.001,
        "max_cycles": 2,
        "min_cycles": 2,
        "output_times": [0.0, 0.2],
    },
}
#: [heartbeat] of a one-cycle run of the tiny case (the output at 0.2 T)
ONE_CYCLE = {"max_cycles": 1, "min_cycles": None, "output_times": [0.2]}
#: [heartbeat] of the study and design runners' tiny variants: one cycle of large steps from rest (no PV prefit),
#: so that healthy, fibrotic and patched variants start from the same state and compare like with like
FAST_BEATS = {
    "max_cycles": 1,
    "min_cycles": None,
    "prefit": False,
    "dt_active": 0.05,
    "dt_passive": 0.2,
    "dt_min": None,
    "output_times": [0.2],
}
#: the two variants of every tiny study: the healthy heart and the fibrotic one (an infarct with kappa = 10.7)
HEALTHY_AND_FIBROTIC = """\
[variants.healthy]
group = "baseline"
[variants.fibrotic]
group = "baseline"
infarct = { kappa = 10.7 }
"""


def tiny_case(name: str | None = "tiny", base: bool = False, **sections: dict) -> str:
    """The tiny case as TOML text, any of its sections overridden or added.

    Parameters
    ----------
    name : str or None
        The case's ``name``; None leaves it out (a study's or a design's ``[base]`` has none).
    base : bool
        Write the sections as ``[base.<section>]`` for a study or design file (which continues the text).
    **sections : dict
        Per section, keys set over the tiny case's (a value None leaves the key out); a section the tiny case
        has not is added after its own.
    """
    merged = {k: dict(v) for k, v in TINY_SECTIONS.items()}
    for section, keys in sections.items():
        merged.setdefault(section, {}).update(keys)
    lines = [f"name = {json.dumps(name)}"] if name is not None else []
    for section, keys in merged.items():
        lines.append(f"[base.{section}]" if base else f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in keys.items() if v is not None]
    return "\n".join(lines) + "\n"


def tiny_study(name: str, variants: str = "", **heartbeat) -> str:
    """A study (TOML text) of the tiny heart in :data:`FAST_BEATS` (``heartbeat`` keys set over them): the
    variants healthy and fibrotic (:data:`HEALTHY_AND_FIBROTIC`), then ``variants``, more TOML."""
    head = f'[study]\nname = "{name}"\nhealthy = "healthy"\n'
    return head + tiny_case(None, base=True, heartbeat={**FAST_BEATS, **heartbeat}) + HEALTHY_AND_FIBROTIC + variants


#: the brief's tiny case as a file's text
TINY = tiny_case()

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
