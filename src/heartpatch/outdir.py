"""Output directories checked before any compute: every command's ``--out`` goes through :func:`check_output_dir`.

A command that computes for minutes and only then finds that it cannot write its results loses the work, so each
command checks its output directory first: it exists and is a directory, or it can be created (its nearest
existing ancestor is a directory we may write to); and it is writable. Otherwise a :class:`ConfigError` (one
``error:`` line, exit code 2). Nothing is created here (a command refused later for another reason leaves no
empty directory behind).

Writability is tested for real in the directory or, for one still to be created, in its nearest existing
ancestor (a temporary file is created and removed: this catches a read-only file system, also for root), after
the permission bits (``os.access``, which root bypasses).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from heartpatch.errors import ConfigError


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """Return ``path`` if results can be written there (module docstring), else raise :class:`ConfigError`."""
    p = Path(path).expanduser()
    where = f"{option} {path}"
    if p.exists():
        if not p.is_dir():
            raise ConfigError(f"{where}: exists and is not a directory (give a directory for the results)")
        if not _can_write_in(p):
            raise ConfigError(f"{where}: directory is not writable")
        return p
    ancestor = p.absolute().parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ConfigError(f"{where}: cannot be created: {ancestor} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK) or not _can_write_in(ancestor):
        raise ConfigError(f"{where}: cannot be created: {ancestor} is not writable")
    return p


def _can_write_in(directory: Path) -> bool:
    """A file can be created (and is removed again) in ``directory``."""
    try:
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".heartpatch-write-test-")
    except OSError:
        return False
    os.close(fd)
    os.unlink(probe)
    return True
