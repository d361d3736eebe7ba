"""The stored calibrated default heart (``heartpatch/data/calibration/``, SPEC 8) and the calibration's files.

A calibration directory holds ``calibration.json`` (the record of how it was obtained: commands, residuals, the
coupled and physiology checks, provenance), ``activation.csv`` (the alpha table), ``material.toml`` (the
``[material]`` overrides) and ``healthy.toml`` (a case using all of it). Also here: the minimal TOML writer of the
case snippets, reading a ``[material]`` snippet back, and the restart checkpoint of the calibrated state.
"""

from __future__ import annotations

import datetime as _dt
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from heartpatch.activation import ActivationTable
from heartpatch.checkpoint import save_checkpoint
from heartpatch.config import read_toml
from heartpatch.errors import ConfigError
from heartpatch.output import atomic_write_json, atomic_write_text

if TYPE_CHECKING:
    from heartpatch.calibration.activation import ActivationFit


@dataclass(frozen=True)
class Calibration:
    """A stored calibration: ``[material]`` overrides, the 0D initial pressures, the alpha table and its record."""

    material: dict
    circulation: dict
    activation: ActivationTable
    record: dict
    table_path: Path

    def case_overrides(self) -> dict:
        """Sections to merge into a case: ``[material]``, ``[circulation.parameters]``, ``[activation] table``."""
        return {
            "material": dict(self.material),
            "circulation": {"parameters": dict(self.circulation)},
            "activation": {"table": str(self.table_path)},
        }


def default_calibration_dir() -> Path:
    """Directory of the stored default calibration inside the package."""
    return Path(__file__).parent.parent / "data" / "calibration"


def load_calibration(directory: str | Path) -> Calibration:
    """Read a calibration directory (``calibration.json`` + ``activation.csv``)."""
    d = Path(directory)
    rec_path = d / "calibration.json"
    if not rec_path.is_file():
        raise ConfigError(f"no calibration record {rec_path}")
    record = json.loads(rec_path.read_text())
    table_path = d / record.get("activation_table", "activation.csv")
    table = ActivationTable.read_csv(
        table_path, T=float(record["T_s"]), source=f"calibration {d.name}: {record.get('summary', '')}".strip()
    )
    return Calibration(
        dict(record["material"]), dict(record.get("circulation_initial_pressures_kpa", {})), table, record, table_path
    )


def load_default_calibration() -> tuple[dict, ActivationTable]:
    """The healthy default (SPEC 8): ``[material]`` overrides and the alpha table of the stored calibration.

    The 0D initial pressures that go with it are in ``load_calibration(default_calibration_dir()).circulation``.
    """
    cal = load_calibration(default_calibration_dir())
    return cal.material, cal.activation


def store_calibration(
    passive_dir: str | Path,
    active_dir: str | Path,
    dest: str | Path,
    commands: list[str] | None = None,
    physiology: dict | None = None,
    coupled_check: dict | None = None,
) -> Path:
    """Assemble a calibration directory from the outputs of ``calibrate passive`` and ``calibrate activation``:
    ``calibration.json`` (how it was obtained), ``activation.csv``, ``material.toml`` and ``healthy.toml``."""
    passive = json.loads((Path(passive_dir) / "passive.json").read_text())
    active = json.loads((Path(active_dir) / "activation.json").read_text())
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(active_dir) / "activation.csv", dest / "activation.csv")
    prov = active["provenance"]
    geo = prov["config"]["geometry"]
    record = {
        "summary": f"healthy {geo['kind']} heart, {geo['resolution']} mesh, P{prov['config']['numerics']['degree']}",
        "material": passive["material"],
        "circulation_initial_pressures_kpa": active.get("circulation_initial_pressures_kpa", {}),
        "activation_table": "activation.csv",
        "T_s": active["targets"]["T_s"],
        "commands": commands or [passive.get("command", ""), active.get("command", "")],
        "passive": {k: passive[k] for k in ("targets", "residuals", "converged", "history", "solves", "seconds")},
        "activation": {
            k: active[k]
            for k in ("targets", "residuals", "reference_volumes_ml", "newton_iterations", "seconds")
            if k in active
        },
        "coupled_check": coupled_check if coupled_check is not None else active.get("coupled_check"),
        "physiology_check": physiology,
        "mesh_hash": prov["mesh_hash"],
        "heartpatch_version": prov["heartpatch_version"],
        "dolfinx_version": prov["dolfinx_version"],
        "date": passive["provenance"]["created"],
        "stored": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "geometry": geo,
        "numerics": prov["config"]["numerics"],
    }
    atomic_write_json(dest / "calibration.json", record)
    header = "default healthy calibration; see calibration.json"
    atomic_write_text(dest / "material.toml", toml_dumps({"material": passive["material"]}, header=header))
    atomic_write_text(
        dest / "healthy.toml",
        toml_dumps(
            {
                "name": "healthy",
                "geometry": {"kind": geo["kind"], "resolution": geo["resolution"]},
                "numerics": {"degree": prov["config"]["numerics"]["degree"]},
                "material": passive["material"],
                "circulation": {"parameters": record["circulation_initial_pressures_kpa"]},
                "activation": {"table": "activation.csv"},
            },
            header="the stored default healthy heart (SPEC 8); see calibration.json",
        ),
    )
    return dest


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))


def toml_dumps(data: dict, header: str = "") -> str:
    """A minimal TOML writer for case snippets: tables of scalars/lists, nested tables, None values skipped."""
    lines = [f"# {ln}" for ln in header.splitlines()] if header else []

    def table(prefix: str, d: dict):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and v is not None}
        subs = {k: v for k, v in d.items() if isinstance(v, dict) and v}
        if prefix and (scalars or not subs):
            lines.append(f"\n[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        for k, v in subs.items():
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines).lstrip("\n") + "\n"


def read_material_snippet(path: str | Path) -> dict:
    """The ``[material]`` table of a TOML file (e.g. ``material.toml`` written by the passive calibration)."""
    data = read_toml(path)
    mat = data.get("material")
    if not isinstance(mat, dict):
        raise ConfigError(f"{path}: no [material] table")
    return mat


def write_initial_state(fit: ActivationFit, heart, path: str | Path) -> Path:
    """Checkpoint of the calibrated periodic state at t = 0 (3D state, pressures, shifted 0D state) for
    ``heartpatch run --restart`` / ``run_case(..., restart=)``: a healthy run then starts on the target cycle."""
    if fit.targets.states is None:
        raise ConfigError("an initial-state checkpoint needs 0D targets (with a circulation state)")
    mech = heart.mechanics
    mech.u.x.array[:] = fit.u0
    mech.u.x.scatter_forward()
    mech.set_pressures(fit.p0)
    state = {
        "t": 0.0,
        "pressures": fit.p0,
        "x": np.asarray(fit.targets.states[0]),
        "cycles_done": 0,
        "first_step": False,
    }
    save_checkpoint(path, {"u": mech.u}, state, mech.geometry.mesh.comm)
    return Path(path)
