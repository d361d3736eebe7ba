"""Checkpoints of a coupled run: the 3D fields and the 0D state at the end of a cycle, for restart.

Fields are stored with the coordinates of their degrees of freedom and matched on reading by nearest
coordinates, so a checkpoint written on N MPI ranks can be read on M ranks (and after any mesh renumbering),
as long as the mesh and the function space are the same.

Crash safety: a checkpoint is written to a hidden temporary file in the same directory, flushed to disk and
renamed over the old one (``os.replace`` is atomic on POSIX), so a run killed at any moment - even by
SIGKILL, which no handler can catch - leaves the previous complete checkpoint. A kill can leave the hidden
temporary behind; :func:`remove_temporaries` clears those when the run is resumed.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mpi4py import MPI
from scipy.spatial import cKDTree

from heartpatch.errors import ConfigError
from heartpatch.output import atomic_file

#: names of the hidden temporaries written by the atomic writers of heartpatch (checkpoints, results, figures)
TEMPORARY_PATTERNS = (".*.tmp", ".*.tmp.*")


def _owned(f):
    V = f.function_space
    n = V.dofmap.index_map.size_local
    bs = V.dofmap.index_map_bs
    X = V.tabulate_dof_coordinates()[:n]
    return X, f.x.array[: n * bs].reshape(n, bs)


def gather_function(f) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
    """Dof coordinates and values of ``f`` on rank 0 (``(None, None)`` elsewhere)."""
    comm = f.function_space.mesh.comm
    X, vals = _owned(f)
    Xs, Vs = comm.gather(X, root=0), comm.gather(vals, root=0)
    if comm.rank != 0:
        return None, None
    return np.concatenate(Xs), np.concatenate(Vs)


def scatter_function(f, X_saved: np.ndarray, vals_saved: np.ndarray, tol: float = 1e-6) -> None:
    """Assign ``f`` from saved (coordinates, values) by matching dof coordinates."""
    V = f.function_space
    bs = V.dofmap.index_map_bs
    X = V.tabulate_dof_coordinates()
    dist, idx = cKDTree(X_saved).query(X)
    scale = max(1.0, float(np.abs(X_saved).max()))
    if dist.size and dist.max() > tol * scale:
        raise ConfigError(
            "checkpoint does not match this mesh (a degree of freedom is "
            f"{dist.max():.3g} mm from every saved one); was it written for another geometry or degree?"
        )
    if vals_saved.shape[1] != bs:
        raise ConfigError(f"checkpoint field has {vals_saved.shape[1]} components, this space {bs}")
    f.x.array[:] = vals_saved[idx].reshape(-1)
    f.x.scatter_forward()


def _write_npz_atomically(path: Path, arrays: dict) -> None:
    """``np.savez`` through :func:`heartpatch.output.atomic_file` (hidden temporary, fsync, rename)."""
    with atomic_file(path) as tmp:
        np.savez(tmp, **arrays)


def save_checkpoint(path: str | Path, functions: dict, state: dict, comm=MPI.COMM_WORLD) -> Path | None:
    """Write fields (``name -> dolfinx Function``) and a JSON-able ``state`` dict (numpy arrays allowed).

    Collective; rank 0 writes the file atomically. A failure to write (disk full, permissions) is raised as
    ``OSError`` on every rank, so no rank is left waiting.
    """
    path = Path(path)
    arrays = {}
    for name, f in functions.items():
        X, vals = gather_function(f)
        if comm.rank == 0:
            arrays[f"{name}__X"] = X
            arrays[f"{name}__values"] = vals
    error = None
    if comm.rank == 0:
        plain = {}
        for k, v in state.items():
            if isinstance(v, np.ndarray):
                arrays[f"state__{k}"] = v
            else:
                plain[k] = v
        arrays["state__json"] = np.frombuffer(json.dumps(plain).encode(), dtype=np.uint8)
        try:
            _write_npz_atomically(path, arrays)
        except OSError as exc:
            error = f"cannot write checkpoint {path}: {exc.strerror or exc}"
    error = comm.bcast(error, root=0)
    if error:
        raise OSError(error)
    return path if comm.rank == 0 else None


def load_checkpoint(path: str | Path, functions: dict) -> dict:
    """Read a checkpoint into ``functions`` (matched by name) and return its state dict."""
    path = Path(path)
    info = inspect_checkpoint(path)
    with np.load(path) as data:
        for name, f in functions.items():
            if name not in info.fields:
                raise ConfigError(
                    f"checkpoint {path} has no field '{name}' (it has {', '.join(info.fields) or 'none'})"
                )
            scatter_function(f, data[f"{name}__X"], data[f"{name}__values"])
        state = dict(info.state)
        for k in data.files:
            if k.startswith("state__") and k != "state__json":
                state[k.removeprefix("state__")] = data[k].copy()
    return state


@dataclass
class CheckpointInfo:
    """What a checkpoint holds, read without touching its fields.

    Attributes
    ----------
    path : Path
    fields : list of str
        Names of the stored fields (``u``; ``u_n``, ``v_n``, ``a_n`` for a dynamic run).
    state : dict
        The JSON part of the state (time, pressures, cycle count, case hash, ...).
    arrays : list of str
        Names of the array entries of the state (0D state ``x``, traces).
    """

    path: Path
    fields: list[str] = field(default_factory=list)
    state: dict = field(default_factory=dict)
    arrays: list[str] = field(default_factory=list)


def inspect_checkpoint(path: str | Path) -> CheckpointInfo:
    """Open a checkpoint and list its contents; :class:`ConfigError` if it is missing or is not one."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"checkpoint not found: {path}" + (" (it is a directory)" if path.is_dir() else ""))
    try:
        with np.load(path, allow_pickle=False) as data:
            files = list(data.files)
            state = json.loads(bytes(data["state__json"]).decode())
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        why = "not an .npz archive" if not zipfile.is_zipfile(path) else f"unreadable or incomplete: {exc}"
        raise ConfigError(
            f"{path} is not a heartpatch checkpoint (a checkpoint.npz written by 'heartpatch run'); it is {why}"
        ) from None
    fields = sorted(k.removesuffix("__X") for k in files if k.endswith("__X") and f"{k[:-3]}__values" in files)
    arrays = sorted(k.removeprefix("state__") for k in files if k.startswith("state__") and k != "state__json")
    if not isinstance(state, dict) or "u" not in fields or "x" not in arrays:
        raise ConfigError(f"{path} is not a heartpatch checkpoint: it lacks the displacement 'u' or the 0D state 'x'")
    return CheckpointInfo(path, fields, state, arrays)


def write_start_state(path: str | Path, x, **about) -> Path:
    """Write a 0D state alone as JSON (``{"x": [...], **about}``; floats round-trip exactly, so it hashes as the
    checkpoint it came from, :func:`heartpatch.config.hashing.start_state_digest`), atomically; read back by
    :func:`heartpatch.config.hashing.read_start_state`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"x": [float(v) for v in np.asarray(x, dtype=float)], **about}, indent=1) + "\n"
    with atomic_file(path) as tmp:
        Path(tmp).write_text(text)
    return path


def read_state(path: str | Path) -> dict:
    """The JSON part of a checkpoint's state (cheap: no fields are read); {} for an unreadable file."""
    try:
        with np.load(path) as data:
            return json.loads(bytes(data["state__json"]).decode())
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return {}


def remove_temporaries(directory: str | Path) -> list[Path]:
    """Delete the hidden temporaries that a killed writer left in ``directory`` (not recursive); return them.

    Call this only when no other process writes in ``directory`` (at the start of a run or a resume).
    """
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = sorted({p for pattern in TEMPORARY_PATTERNS for p in directory.glob(pattern) if p.is_file()})
    for p in stale:
        p.unlink(missing_ok=True)
    return stale
