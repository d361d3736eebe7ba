"""The mesh cache: generated geometries stored under a content hash, written atomically.

Entries live in ``$HEARTPATCH_CACHE/meshes/<hash>/`` (default ``~/.cache/heartpatch/meshes/<hash>/``) as
geometry directories of :func:`heartpatch.geometry.io.write_geometry`. An entry is written to a temporary
sibling directory and renamed into place, so a reader never sees a half-written mesh.
"""

from __future__ import annotations

import heartpatch  # noqa: F401  (orders MPI before petsc4py/dolfinx)

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from mpi4py import MPI

from heartpatch.geometry.io import METADATA_FILE, read_geometry, write_geometry
from heartpatch.geometry.model import Geometry


def default_cache_dir() -> Path:
    """``$HEARTPATCH_CACHE/meshes`` if the variable is set, else ``~/.cache/heartpatch/meshes``."""
    root = os.environ.get("HEARTPATCH_CACHE")
    return (Path(root).expanduser() if root else Path.home() / ".cache" / "heartpatch") / "meshes"


def cached_geometry(
    key: str, comm: MPI.Comm, cache_dir: str | Path | None | bool, generate: Callable[[], Geometry]
) -> Geometry:
    """The geometry stored under ``key``, or ``generate()`` stored there atomically.

    Parameters
    ----------
    key
        The content hash (:func:`heartpatch.geometry.geometry_hash`); the entry's directory name.
    comm
        Communicator of the mesh (rank 0 looks the entry up).
    cache_dir
        Root of the cache: ``None`` or ``True`` for :func:`default_cache_dir`, ``False`` for no caching.
    generate
        Builds the geometry on a cache miss.
    """
    root = None if cache_dir is False else (default_cache_dir() if cache_dir in (None, True) else Path(cache_dir))
    entry = root / key if root is not None else None
    hit = comm.bcast(entry is not None and (entry / METADATA_FILE).is_file() if comm.rank == 0 else None, root=0)
    if hit:
        return read_geometry(entry, comm)
    geometry = generate()
    if entry is None:
        return geometry
    # the run that generated the mesh reads it back like every later run: the same cell and dof numbering, so the
    # same round-off (a built mesh's numbering differs, and with single-precision factors a large-step tiny heart
    # then took another step at a valve landing: EDV 7e-4 off between the first run and a resumed one)
    store_atomically(geometry, entry)
    return read_geometry(entry, comm)


def store_atomically(geometry: Geometry, entry: Path) -> None:
    """Write to a temporary sibling directory, then rename it to ``entry`` (never a half-written cache)."""
    comm = geometry.mesh.comm
    tmp = None
    if comm.rank == 0:
        entry.parent.mkdir(parents=True, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=f".{entry.name}.", suffix=".tmp", dir=entry.parent)
        os.chmod(tmp, 0o755)
    tmp = Path(comm.bcast(tmp, root=0))
    write_geometry(geometry, tmp)
    if comm.rank == 0:
        try:
            os.rename(tmp, entry)
        except OSError:  # another process stored the same mesh first
            shutil.rmtree(tmp, ignore_errors=True)
    comm.barrier()
