"""FFCx's JIT cache as concurrent runs need it: a long wait for a form another process compiles, no stale entries.

DOLFINx compiles each form once per machine into ``~/.cache/fenics`` (``dolfinx.jit.get_options()["cache_dir"]``).
The first process to need a form creates ``libffcx_forms_<hash>.c`` exclusively and compiles it; every other process
waits for ``<...>.c.cached`` to appear, by default for **10 s**, then fails with "JIT compilation timed out". Two
variants of a study (or two test workers) that build the same heart compile the same forms at once, and the paper's
law takes longer than 10 s to compile on a loaded machine, so the waiting one failed. And a process killed while it
compiled (SIGKILL, an out-of-memory kill) leaves its ``.c`` file without a ``.cached`` marker: every later run waited
and failed until somebody removed it by hand.

Importing this module (every module that builds forms does) therefore

- raises the wait to :data:`TIMEOUT` seconds (``HEARTPATCH_JIT_TIMEOUT``, default 900), and
- moves aside (renames to ``.c.stale``) every ``.c`` file of the cache that has no ``.c.cached`` marker and is older
  than :data:`STALE_SECONDS` (``HEARTPATCH_JIT_STALE_SECONDS``, default 600: no compile of heartpatch's forms
  takes ten minutes), so the next process that needs the form compiles it again.
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sysconfig
import time
from pathlib import Path

import heartpatch  # noqa: F401  (orders MPI before dolfinx)
import dolfinx.jit

#: how long a process waits for a form that another one compiles (s)
TIMEOUT = int(os.environ.get("HEARTPATCH_JIT_TIMEOUT", "900"))
#: a cache entry being compiled for longer than this is the leftover of a killed process (s)
STALE_SECONDS = float(os.environ.get("HEARTPATCH_JIT_STALE_SECONDS", "600"))


def cache_dir() -> Path:
    """The JIT cache directory DOLFINx uses (its options files and defaults)."""
    return Path(dolfinx.jit.get_options()["cache_dir"]).expanduser()


def stale_entries(directory: str | Path | None = None, now: float | None = None) -> list[Path]:
    """The ``.c`` files of ``directory`` (default :func:`cache_dir`) that a killed compile left behind."""
    directory = cache_dir() if directory is None else Path(directory)
    now = time.time() if now is None else now
    stale = []
    for c in directory.glob("*.c"):
        try:
            if not c.with_suffix(".c.cached").exists() and now - c.stat().st_mtime > STALE_SECONDS:
                stale.append(c)
        except FileNotFoundError:  # finished or moved meanwhile
            continue
    return stale


def clear_stale(directory: str | Path | None = None) -> list[Path]:
    """Rename the :func:`stale_entries` to ``.c.stale`` (the next process that needs the form compiles it)."""
    moved = []
    for c in stale_entries(directory):
        try:
            os.replace(c, c.with_suffix(".c.stale"))
            moved.append(c)
        except OSError:
            continue
    return moved


def configure() -> None:
    """The wait of :data:`TIMEOUT` s for every later form, and the cache cleared of stale entries."""
    _, doc = dolfinx.jit.DOLFINX_DEFAULT_JIT_OPTIONS["timeout"]
    dolfinx.jit.DOLFINX_DEFAULT_JIT_OPTIONS["timeout"] = (TIMEOUT, doc)
    try:
        clear_stale()
    except OSError:  # no cache yet, or not readable: nothing to clear
        pass


#: the value-safe parts of -ffast-math (no -ffinite-math-only: a diverged state must still show as NaN/Inf);
#: reassociation changes the kernels' sums at round-off level only
_SAFE_FAST_MATH = [
    "-fno-math-errno",
    "-fno-trapping-math",
    "-fassociative-math",
    "-fno-signed-zeros",
    "-freciprocal-math",
]


@functools.cache
def host_march() -> str | None:
    """The compiler's name for this CPU (what ``-march=native`` means here, e.g. ``"skylake-avx512"``), or None.

    The fast kernels are compiled for it by name rather than with ``-march=native``: FFCx keys its cache by the
    compile flags, so a cache shared by machines of different CPUs (a cluster's home directory) keeps one kernel
    per CPU instead of handing one CPU's instructions to another."""
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        return None
    try:
        out = subprocess.run(
            [cc, "-march=native", "-Q", "--help=target"], capture_output=True, text=True, timeout=30
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in out.splitlines():
        words = line.split()
        if len(words) == 2 and words[0] == "-march=" and words[1] != "native":
            return words[1]
    return None


def kernel_options(kind: str) -> dict | None:
    """JIT options of the residual and tangent kernels (the assembly hot spots).

    ``"fast"``: -O3 for this CPU (:func:`host_march`) and the value-safe fast-math flags: the tangent assembles in
    ~0.6x the time with the same converged state (healthy-beat metrics within 9e-10 relative,
    benchmarks/results/heartbeat_paths.md). ``"default"``: DOLFINx's flags (``-O2 -g0``), returned as None.
    """
    if kind == "default":
        return None
    if kind != "fast":
        raise ValueError(f"jit must be 'fast' or 'default' (got {kind!r})")
    march = host_march()
    return {"cffi_extra_compile_args": ["-O3", *([f"-march={march}"] if march else []), *_SAFE_FAST_MATH]}


configure()
