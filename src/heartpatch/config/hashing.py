"""Which case keys the hashes see: keys added after results were computed, and solver choices of one converged state.

A run's case hash and a study's cache key hash the case as dumped (``model_dump(mode="json")``) through
:func:`without_neutral_keys`, so adding a key or a solver path does not invalidate every cached study and
calibration (tests/test_checkpoint.py pins two hashes).
"""

from __future__ import annotations

import copy
import json
import hashlib
import zipfile
from pathlib import Path

import numpy as np

from heartpatch.config.case import BoundaryConfig
from heartpatch.errors import ConfigError

#: Case keys added after results were computed, with the value that means "as before" (the code path that existed
#: then): a case that leaves such a key at that value hashes as it did before the key existed (the run's case hash
#: and the study's cache key), so the studies and calibrations computed before stay cached. A path to a whole
#: section maps to its default table.
HASH_NEUTRAL: dict[tuple[str, ...], object] = {
    # user meshes in other layouts and units, landmarks given in the case (issue 16)
    ("geometry", "boundary_path"): None,
    ("geometry", "units"): "mm",
    ("geometry", "landmarks"): None,
    # fibres from a file (issue 16): the rule-based fibres of SPEC 2
    ("fibers", "source"): "rule",
    ("fibers", "path"): None,
    ("fibers", "sheet_path"): None,
    # a transmural patch's fibres at any helix angle (issue 17): the named orientations of SPEC 5
    ("patch", "fiber_angle"): None,
    # the volumetric penalty in pure displacement and modified Newton (issue 18)
    ("numerics", "incompressibility"): "penalty",
    ("numerics", "newton"): "modified",
    # solver paths of the same converged state (issue 13; also in HASH_AS)
    ("numerics", "jit"): "default",
    ("numerics", "refresh"): "iterations",
    ("numerics", "factor_precision"): "double",
    ("heartbeat", "surrogate"): "syspul",
    # a dynamic run from rest without a quasi-static lead-in (issue 14 item 5; quasi-static runs: HASH_AS_QUASISTATIC)
    ("heartbeat", "lead_in"): "none",
    # the phase steps as they are, no bracketing of valve events (issue 13)
    ("heartbeat", "valve_events"): "step",
    # the first beat from another run's 0D state (issue 15: a finer mesh from a coarser one's periodic state)
    ("heartbeat", "start_state"): None,
    # how the heart is held: the paper's clamped base and no springs (issue 16)
    ("boundary",): BoundaryConfig().model_dump(mode="json"),
}


#: Solver choices that do not change the converged state (the same solution within the Newton tolerance): hashed as
#: the value given here whatever the case says, so the results of either path serve each other and the results
#: computed before the default changed stay valid. Anderson-accelerated modified Newton reproduces plain modified
#: Newton's healthy-beat metrics to 9e-10 relative, and so do the fast kernels (benchmarks/results/heartbeat_paths.md,
#: issue 13).
HASH_AS: dict[tuple[str, ...], object] = {
    ("numerics", "acceleration"): "none",
    ("numerics", "jit"): "default",
    ("numerics", "refresh"): "iterations",
    ("numerics", "factor_precision"): "double",
    # the path to the periodic state, not the state (the periodicity uncertainty measures what is left)
    ("heartbeat", "surrogate"): "syspul",
}


#: Keys a quasi-static run does not use (rho = 0 there): in a case with ``heartbeat.mode = "quasistatic"`` they are
#: hashed as the value given here (the default when the quasi-static results were computed) whatever the case says,
#: so a change of the dynamic default (rho_inf 0.8 -> 0.0, 2026-12-17) leaves every quasi-static hash as it was.
HASH_AS_QUASISTATIC: dict[tuple[str, ...], object] = {
    ("heartbeat", "rho"): 1.055e-6,
    ("heartbeat", "rho_inf"): 0.8,
    ("heartbeat", "lead_in"): "none",
}


def _table_of(data: dict, path: tuple[str, ...]) -> tuple[dict | None, str]:
    """The table of a dumped case that holds the key ``path[-1]`` (None if a parent is missing), and that key."""
    *parents, key = path
    table = data
    for k in parents:
        table = table.get(k) if isinstance(table, dict) else None
    return (table if isinstance(table, dict) else None), key


def without_neutral_keys(data: dict) -> dict:
    """A case as dumped (``model_dump(mode="json")``) without the :data:`HASH_NEUTRAL` keys at their neutral value,
    and with the :data:`HASH_AS` keys (and in a quasi-static case the :data:`HASH_AS_QUASISTATIC` ones) at their
    hashed value (a copy; ``data`` is not changed)."""
    data = copy.deepcopy(data)
    quasistatic = (data.get("heartbeat") or {}).get("mode", "quasistatic") == "quasistatic"
    for path, value in [*HASH_AS.items(), *(HASH_AS_QUASISTATIC.items() if quasistatic else ())]:
        table, key = _table_of(data, path)
        if table is not None and key in table:
            table[key] = value
    for path, neutral in HASH_NEUTRAL.items():
        table, key = _table_of(data, path)
        if table is not None and key in table and table[key] == neutral:
            del table[key]
    beat = data.get("heartbeat")
    if isinstance(beat, dict) and beat.get("start_state"):  # what starts the run, wherever the file lies
        beat["start_state"] = start_state_digest(beat["start_state"])
    for path in INPUT_FILES:  # the files a case reads, by what they hold: a moved checkout keeps its hashes
        table, key = _table_of(data, path)
        if table is not None and table.get(key):
            table[key] = file_digest(table[key])
    return data


#: The input files of a case, hashed by their content (:func:`file_digest`), not by where they lie.
INPUT_FILES: tuple[tuple[str, ...], ...] = (
    ("geometry", "path"),
    ("geometry", "boundary_path"),
    ("fibers", "path"),
    ("fibers", "sheet_path"),
    ("activation", "table"),
)


def file_digest(path: str | Path) -> str:
    """``sha256:<16 hex>`` of a file's bytes; the path itself if the file cannot be read (validation says why)."""
    try:
        return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
    except OSError:
        return str(path)


def read_start_state(path: str | Path) -> np.ndarray:
    """The 0D state ``x`` that ``heartbeat.start_state`` names: a checkpoint's (``checkpoint.npz``; its fields are
    not read, so any mesh's serves) or a JSON file ``{"x": [...], ...}`` holding a 0D state alone (one kept in a
    benchmark record, :func:`heartpatch.checkpoint.write_start_state`); :class:`ConfigError` if it is neither."""
    path = Path(path)
    try:
        if path.suffix == ".json":
            x = json.loads(path.read_text())["x"]
        else:
            with np.load(path, allow_pickle=False) as data:
                x = data["state__x"].copy()
        x = np.asarray(x, dtype=float)
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        raise ConfigError(
            f'{path} holds no 0D state: it is neither a heartpatch checkpoint nor a JSON file {{"x": [...]}} '
            f"({type(exc).__name__}: {exc})"
        ) from None
    if x.ndim != 1 or x.size == 0 or not np.all(np.isfinite(x)):
        raise ConfigError(f"{path}: its 0D state is not a finite vector (shape {x.shape})")
    return x


def start_state_digest(path: str | Path) -> str:
    """The hash of a checkpoint's 0D state (``heartbeat.start_state`` is hashed by what it holds, not its path)."""
    try:
        x = np.ascontiguousarray(read_start_state(path), dtype=float)
    except ConfigError as exc:
        raise ConfigError(f"heartbeat.start_state: {exc}") from None
    return "x:" + hashlib.sha256(x.tobytes()).hexdigest()[:16]
