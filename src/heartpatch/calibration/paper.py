"""Calibration of the healthy heart to the paper's healthy heart (SPEC 8, 10): ``heartpatch calibrate paper``.

Method (the record ``calibration.json`` repeats it):

1. Passive (SPEC 8): the Klotz fit (:mod:`heartpatch.calibration.passive`) through the paper's LV EDV
   (SV / EF = 214.2 mL) at an end-diastolic pressure of 12 mmHg (the paper gives none: the upper end of the normal
   range, for a dilated post-MI ventricle), the RV through 160 mL at 5 mmHg (a normal adult RV).
2. Activation: :class:`heartpatch.activation.SystolicTwitch`, exactly zero from ``t_off`` to the next onset
   (SPEC 8: "alpha is zero outside systole"); its onset is the circulation's end of diastole ``t_ed`` (SPEC 7),
   its timing fixed (``t_off`` one time, or one per ventricle through ``twitch``), its two peaks unknowns. The
   record checks the filling criterion (alpha below 1 % of its peak whenever the inflow valve is open, last
   cycle) on every 3D beat, with its isovolumic bound: a quasi-static ventricle's inflow valve opens when its
   isovolumic pressure ``p_es + k alpha`` falls to the atrial pressure, at ``alpha = (p_at - p_es) / k``
   whatever the relaxation's timing (:func:`~heartpatch.calibration.pvsurrogate.alpha_during_filling`). On the
   coarse heart that bound is ~4 % (LV) and ~17 % (RV) of the peak: the atria (SPEC 7) hold 5-6 mmHg at the
   opening while the passive ventricles at their end-systolic volumes hold ~1 and ~0 mmHg, so no choice of
   ``t_off`` (per ventricle or not) makes alpha vanish before the valve opens; alpha is exactly zero from
   ``t_off`` on, a few ms after the opening.
3. Circulation: the systemic arterial resistance and compliance (afterload), the blood volume (the initial
   systemic venous pressure of a run from the unloaded heart, which sets the filling pressure) and the pulmonary
   arterial resistance (the RV's afterload: with the SPEC 7 value the RV peak exceeds 35 mmHg) are unknowns.
4. The six unknowns are solved for LV EDV, SV, peak pressure, SW, the RV peak (in 25-35 mmHg) and the RV EDV
   (in 150-200 mL, around the passive fit's 160 mL: it bounds how the blood divides between the systemic veins
   and the lungs) on
   the 0D surrogate of the 3D ventricles (:mod:`heartpatch.calibration.pvsurrogate`), fitted to every coupled 3D
   beat run so far, with the defect of the last 3D beat added (output space mapping). Each new design is run as a
   coupled 3D periodic beat from the unloaded heart (``run_case`` with its PV prefit; optionally, ``warm``, from
   the previous periodic state with the new design's blood volume: the same periodic beat, but measured on the
   coarse heart it needed more cycles than the prefit from rest, 0.37, 0.14, 0.026 against 1.8, 0.021, 0.0027), until the 3D metrics meet the targets (SV, peak,
   SW within 3 %, EF within 0.01, RV peak in range) or the run budget is spent.

The inverse of the activation from 0D target traces (``heartpatch calibrate activation``) stays available; it
reproduces the generic 0D elastance heart, not the paper's heart, and needs alpha > 0 during filling.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from heartpatch.activation import SystolicTwitch
from heartpatch.calibration.klotz import EDPoint
from heartpatch.calibration.passive import PassiveFitOptions, PassiveTargets, run_passive_calibration
from heartpatch.calibration.pvsurrogate import (
    FILLING_ALPHA_THRESHOLD,
    METRIC_NAMES,
    UNKNOWNS,
    Design,
    PaperTargets,
    alpha_during_filling,
    blood_volume,
    fit_surrogate,
    metric_vector,
    solve_surrogate,
    surrogate_beat,
)
from heartpatch.calibration.store import write_calibration_files
from heartpatch.circulation import P_VEN_SYS, SysPulModel, ValveLaw
from heartpatch.config import CaseConfig, with_overrides
from heartpatch.errors import ConfigError
from heartpatch.heart import circulation_parameters
from heartpatch.output import atomic_file, atomic_write_json
from heartpatch.progress import rank_console
from heartpatch.rundir import RunDirectory
from heartpatch.run import run_case
from heartpatch.units import ML_TO_MM3, MMHG_TO_KPA

PAPER_EDP_MMHG = {"LV": 12.0, "RV": 5.0}
"""End-diastolic pressures of the passive fit [mmHg] (the paper gives none; see the module docstring)."""
RV_EDV_ML = 160.0
"""The RV end-diastolic volume of the passive fit [mL] (a normal adult RV)."""

FIRST_GUESS = {
    "alpha_peak_LV": 130.0,
    "alpha_peak_RV": 130.0,
    "R_ar_sys": 1.9e-4,
    "tau_ar_sys": 1.0311433159,
    "p_ven_sys_0": 2.4,
}
"""First design before any 3D beat: peaks [kPa] (the inverse calibration's peaks were 103 / 132 kPa for a
93 mmHg LV peak), R_ar_sys [kPa s/mm^3] for a mean pressure of ~100 mmHg at the target cardiac output, C_ar_sys =
tau / R with the SPEC 7 time constant [s], p_ven_sys_0 [kPa] for more blood than the inverse calibration's 2.08 kPa
(LV EDV 186 mL); R_ar_pul from the case (SPEC 7)."""


def _design_case(cfg: CaseConfig, design: Design, table: Path, max_cycles: int) -> CaseConfig:
    overrides = {f"circulation.parameters.{k}": v for k, v in design.circulation_overrides().items()}
    overrides.update({"activation.table": str(table), "heartbeat.max_cycles": max_cycles})
    return with_overrides(cfg, overrides, "paper calibration design")


def warm_start(checkpoint: Path, design: Design, V_ref: dict, dest: Path) -> Path:
    """A copy of a periodic run's ``checkpoint`` for ``design``: the same 3D state and 0D state, with the systemic
    venous pressure shifted so that the 0D state holds the blood volume of ``design`` (that of its run from the
    unloaded heart, :func:`~heartpatch.calibration.pvsurrogate.blood_volume`). The run started from it settles
    on the same periodic beat as from rest (the beat is set by the parameters and the blood volume), in fewer
    cycles."""
    P = design.circulation()
    with np.load(checkpoint) as data:
        arrays = {k: data[k].copy() for k in data.files}
    x = arrays["state__x"]
    model = SysPulModel(P, ventricles="coupled")
    x[P_VEN_SYS] += (blood_volume(P, V_ref) - float(model.total_blood_volume(x))) / P.C_ven_sys
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(dest) as tmp:
        np.savez(tmp, **arrays)
    return dest


def _run_design(
    cfg: CaseConfig, design: Design, out: Path, max_cycles: int, comm, restart: Path | None = None
) -> tuple[dict, dict, dict]:
    """A coupled 3D periodic beat of ``design`` (from the unloaded heart, or from ``restart``); (metrics, traces,
    run summary).

    A finished run of the same design in ``out`` (``design.json`` and ``run/metrics.json``) is reused, so an
    interrupted calibration continues where it stopped."""
    out.mkdir(parents=True, exist_ok=True)
    table, rd = out / "activation.csv", RunDirectory(out / "run")
    key = {"theta": design.theta, "max_cycles": max_cycles, "material": cfg.material.model_dump(mode="json")}
    done = out / "design.json"
    if done.is_file() and rd.has_metrics() and json.loads(done.read_text()) == json.loads(json.dumps(key)):
        summary = rd.read_metrics()
        return summary["metrics"], rd.read_traces(), summary
    if comm.rank == 0:
        design.activation().table(source="paper calibration design").write_csv(table)
        done.unlink(missing_ok=True)
    comm.Barrier()
    summary = run_case(_design_case(cfg, design, table, max_cycles), out / "run", comm=comm, restart=restart)
    if comm.rank == 0:
        atomic_write_json(done, key)
    return summary["metrics"], rd.read_traces(), summary


def _passive_points(passive: dict, V_ref: dict) -> dict:
    """The passive calibration's model points (V, p) per ventricle (solver units): the LV inflation curve, both
    ED points and the unloaded state (p = 0)."""
    pts = {c: ([V_ref[c]], [0.0]) for c in ("LV", "RV")}
    for q in passive["residuals"]["lv_curve_points"]:
        pts["LV"][0].append(q["V_model_ml"] * ML_TO_MM3)
        pts["LV"][1].append(q["p_mmhg"] * MMHG_TO_KPA)
    for c, ed in passive["targets"]["ed"].items():
        pts[c][0].append(ed["edv_ml"] * ML_TO_MM3 + passive["residuals"]["ed_volume_mismatch_ml"][c] * ML_TO_MM3)
        pts[c][1].append(ed["edp_mmhg"] * MMHG_TO_KPA)
    return {c: (np.array(v), np.array(p)) for c, (v, p) in pts.items()}


def run_paper_calibration(
    cfg: CaseConfig,
    out: str | Path,
    material: Path | None = None,
    targets: PaperTargets | None = None,
    twitch: SystolicTwitch | None = None,
    max_runs: int = 6,
    max_cycles: int = 8,
    warm: bool = False,
    comm=MPI.COMM_WORLD,
    command: str = "",
) -> dict:
    """Calibrate ``cfg``'s healthy heart to the paper's healthy heart (module docstring); write ``out``.

    ``out`` receives ``passive/`` (the Klotz fit, unless ``material`` names the ``passive.json`` directory of an
    earlier one), ``design_<k>/`` (each 3D run with its table; with ``warm``, each after the first starts from the
    previous one's periodic state with the new blood volume, :func:`warm_start`), and the calibration files ``calibration.json``,
    ``activation.csv``, ``material.toml`` and ``healthy.toml`` (the case of the calibrated heart).

    ``twitch`` sets the activation's timing (its peaks are unknowns): by default one ``t_off`` for both ventricles,
    the shape of the stored calibrations; a per-ventricle ``t_off`` dict is written to the table and the record.
    """
    t_start = time.perf_counter()
    targets = targets or PaperTargets()
    out = Path(out)
    console = rank_console(comm)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    cfg = cfg.model_copy(update={"infarct": None, "patch": None})
    # 1. passive
    if material is None:
        ptargets = PassiveTargets.klotz(
            EDPoint(targets.edv_ml, PAPER_EDP_MMHG["LV"]), EDPoint(RV_EDV_ML, PAPER_EDP_MMHG["RV"])
        )
        run_passive_calibration(cfg, ptargets, out / "passive", PassiveFitOptions(), comm, command=command)
        passive_dir = out / "passive"
    else:
        passive_dir = Path(material)
    passive = json.loads((passive_dir / "passive.json").read_text())
    if "reference_volumes_ml" not in passive:
        raise ConfigError(
            f"{passive_dir / 'passive.json'} has no reference_volumes_ml (written by calibrate passive since the "
            "paper calibration); rerun calibrate passive"
        )
    V_ref = {c: v * ML_TO_MM3 for c, v in passive["reference_volumes_ml"].items()}
    cfg = with_overrides(cfg, {f"material.{k}": v for k, v in passive["material"].items()}, "passive calibration")
    P = circulation_parameters(cfg)
    valve = ValveLaw(kind=cfg.circulation.valve, eps=cfg.circulation.valve_eps)
    twitch = twitch or SystolicTwitch({"LV": 1.0, "RV": 1.0}, t_on=P.t_ed, T=P.T)
    g = FIRST_GUESS
    theta = {
        "alpha_peak_LV": g["alpha_peak_LV"],
        "alpha_peak_RV": g["alpha_peak_RV"],
        "R_ar_sys": g["R_ar_sys"],
        "C_ar_sys": g["tau_ar_sys"] / g["R_ar_sys"],
        "p_ven_sys_0": g["p_ven_sys_0"],
        "R_ar_pul": P.R_ar_pul,
    }
    design = Design(theta, P, twitch)
    extra = _passive_points(passive, V_ref)
    history, traces_all = [], []
    best = None
    for k in range(max_runs):
        console.print(f"[bold]design {k}[/]: " + ", ".join(f"{n} = {design.theta[n]:.5g}" for n in UNKNOWNS))
        restart = None
        if k > 0 and warm:
            restart = out / f"design_{k}" / "start.npz"
            if comm.rank == 0:
                warm_start(RunDirectory(out / f"design_{k - 1}" / "run").checkpoint, design, V_ref, restart)
            comm.Barrier()
        metrics, traces, summary = _run_design(cfg, design, out / f"design_{k}", max_cycles, comm, restart)
        errors = targets.errors(metrics)
        t = np.asarray(traces["t"])
        sl = slice(int(np.searchsorted(t, t[-1] - P.T - 1e-9)), t.size)
        filling = alpha_during_filling(traces, sl, design.activation())
        entry = {
            "design": dict(design.theta),
            "metrics_3d": metrics,
            "errors": errors,
            "alpha_during_filling": filling,
            "periodicity_error": (summary.get("periodicity_errors") or [None])[-1],
            "cycles": summary.get("cycles"),
            "periodic": summary.get("periodic"),
            "start": "previous design's periodic state (warm_start)"
            if (out / f"design_{k}" / "start.npz").is_file()
            else "rest (unloaded heart, PV prefit)",
        }
        traces_all.append(traces)
        console.print(
            f"  3D: LV EDV {metrics['LV']['edv_ml']:.1f} mL, SV {metrics['LV']['sv_ml']:.2f} mL, EF "
            f"{metrics['LV']['ef']:.4f}, peak {metrics['LV']['p_peak_mmhg']:.1f} mmHg, "
            f"SW {metrics['LV']['sw_j']:.4f} J; RV peak {metrics['RV']['p_peak_mmhg']:.1f} mmHg; "
            f"targets met: {errors['met']}"
        )
        if best is None or _score(errors) < _score(best[1]["errors"]):
            best = (k, entry, design)
        if errors["met"]:
            history.append(entry)
            break
        laws, rms = fit_surrogate(traces_all, extra)
        m_s, _ = surrogate_beat(design, laws, V_ref, valve)
        defect = metric_vector(metrics) - metric_vector(m_s)
        new, rec = solve_surrogate(design, laws, V_ref, targets, defect, valve)
        entry["surrogate"] = {
            "laws": {c: dataclasses.asdict(v) for c, v in laws.items()},
            "fit_rms_mmhg": {c: r / MMHG_TO_KPA for c, r in rms.items()},
            "metrics_at_design": m_s,
            "defect": dict(zip(METRIC_NAMES, defect.tolist(), strict=True)),
            "next_design": dict(new.theta),
            "solve": {k2: (v.tolist() if isinstance(v, np.ndarray) else v) for k2, v in rec.items()},
        }
        history.append(entry)
        design = new
    k_best, entry, design = best
    record = _record(cfg, targets, passive, passive_dir, design, entry, k_best, history, command, t_start)
    if comm.rank == 0:
        _write_calibration(out, out / f"design_{k_best}", cfg, design, passive, record)
    comm.Barrier()  # every rank returns once the files exist (--store copies them next)
    console.print(f"wrote {out}/calibration.json, activation.csv, material.toml, healthy.toml (design {k_best})")
    return record


def _score(errors: dict) -> float:
    rel = errors["LV_relative"]
    return max(abs(rel["sv_ml"]), abs(rel["p_peak_mmhg"]), abs(rel["sw_j"]), 3.0 * abs(errors["LV_ef_absolute"]))


def _record(cfg, targets, passive, passive_dir, design, entry, k_best, history, command, t_start) -> dict:
    geo = cfg.geometry.model_dump(mode="json", exclude_none=True)
    filling = entry["alpha_during_filling"]
    return {
        "summary": f"paper healthy heart, {cfg.geometry.kind} {cfg.geometry.resolution} mesh, P{cfg.numerics.degree}",
        "method": "paper",
        "method_description": (__doc__ or "").split("Method (the record ``calibration.json`` repeats it):")[-1].strip(),
        "targets": targets.as_dict(),
        "achieved": {
            "metrics_3d": entry["metrics_3d"],
            "errors": entry["errors"],
            "met": entry["errors"]["met"],
            "periodicity_error": entry["periodicity_error"],
            "cycles": entry["cycles"],
            "design_run": f"design_{k_best}",
        },
        "alpha_during_filling": {
            "definition": "filling = inflow valve open (mitral / tricuspid flow > 0) over the last cycle of the 3D run",
            "criterion": f"alpha < {FILLING_ALPHA_THRESHOLD:g} x its peak whenever the inflow valve is open",
            "criterion_met": bool(all(filling[c]["criterion_met"] for c in ("LV", "RV"))),
            "isovolumic_bound": (
                "alpha at which a quasi-static ventricle's inflow valve opens whatever the relaxation's timing: "
                "(p_at - p_es) / k with p = p_es + k alpha measured on the last two isovolumic samples before the "
                "opening; above the threshold, no t_off meets the criterion at this end-systolic volume and atrial "
                "pressure"
            ),
            **filling,
        },
        "design": dict(design.theta),
        "activation_shape": {
            "kind": "SystolicTwitch",
            "t_on_s": design.twitch.t_on,
            "t_peak_s": design.twitch.t_peak,
            "t_off_s": design.twitch.t_off if not isinstance(design.twitch.t_off, dict) else design.twitch.ends(),
            "t_off_rule": "one t_off for both ventricles"
            if not design.twitch.per_ventricle
            else "per-ventricle t_off (given to the calibration)",
            "T_s": design.twitch.T,
            "peak_kpa": design.activation().peak,
        },
        "material": passive["material"],
        "passive": {k: passive[k] for k in ("targets", "residuals", "converged", "solves", "seconds")},
        "passive_edp_mmhg": PAPER_EDP_MMHG,
        "reference_volumes_ml": passive["reference_volumes_ml"],
        "circulation_initial_pressures_kpa": design.circulation_overrides(),
        "activation_table": "activation.csv",
        "T_s": design.twitch.T,
        "history": history,
        "commands": [command, passive.get("command", "")] if command else [passive.get("command", "")],
        "seconds": time.perf_counter() - t_start,
        "geometry": geo,
        "numerics": cfg.numerics.model_dump(mode="json"),
        "passive_dir": str(passive_dir),
    }


def _write_calibration(out: Path, run_dir: Path, cfg: CaseConfig, design: Design, passive: dict, record: dict):
    shutil.copyfile(run_dir / "activation.csv", out / "activation.csv")
    metrics = RunDirectory(run_dir / "run").read_metrics()
    record = {**record, "mesh_hash": metrics.get("provenance", {}).get("mesh_hash")}
    for key in ("heartpatch_version", "dolfinx_version"):
        record[key] = metrics.get("provenance", {}).get(key)
    write_calibration_files(
        out,
        record,
        passive["material"],
        {"kind": cfg.geometry.kind, "resolution": cfg.geometry.resolution},
        cfg.numerics.degree,
        design.circulation_overrides(),
        header="healthy heart calibrated to the paper's healthy heart (heartpatch calibrate paper); "
        "see calibration.json",
    )
