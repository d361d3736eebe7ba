"""Drivers that turn a validated case into files: passive inflation (and, later, coupled runs).

Each driver builds the heart (:func:`heartpatch.heart.build_heart`), runs it with rich progress output on rank 0,
and writes its results atomically with a provenance record (:mod:`heartpatch.output`).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mpi4py import MPI

from heartpatch.config import CaseConfig
from heartpatch.errors import SolverError
from heartpatch.output import FieldWriter, atomic_write_json, provenance, save_figure, write_snapshot_vtu
from heartpatch.units import KPA_TO_MMHG, ML_TO_MM3, MM3_TO_ML, MMHG_TO_KPA


def _console(comm):
    from rich.console import Console

    return Console(stderr=True, quiet=comm.rank != 0)


def plot_pv_curves(result, path: Path) -> Path:
    """PV curve(s) of an inflation in clinical units (mL, mmHg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    for c in result.pressure:
        V = [v * MM3_TO_ML for v in result.volume[c]]
        p = [q * KPA_TO_MMHG for q in result.pressure[c]]
        ax.plot(V, p, "o-", ms=3, label=c)
    ax.set_xlabel("cavity volume [mL]")
    ax.set_ylabel("pressure [mmHg]")
    ax.set_title("passive inflation")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)


def run_inflation(cfg: CaseConfig, out: str | Path, comm=MPI.COMM_WORLD) -> dict:
    """Passive inflation of the case's heart (SPEC 1-3); returns the summary written to ``out/summary.json``."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from heartpatch.heart import build_heart, lambda_f_function
    from heartpatch.inflation import inflate, inflate_to_volume

    out = Path(out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    console = _console(comm)
    t0 = time.perf_counter()
    with console.status("building heart: mesh, fibers, material"):
        heart = build_heart(cfg, comm, active=False)
    mech, solver = heart.mechanics, heart.solver
    t_build = time.perf_counter() - t0
    ndofs = mech.V.dofmap.index_map.size_global * mech.V.dofmap.index_map_bs
    console.print(
        f"[bold]{cfg.geometry.kind}[/] heart, resolution {cfg.geometry.resolution}: {ndofs} displacement dofs "
        f"(P{mech.degree}), cavities {', '.join(mech.cavities)}; built in {t_build:.1f} s"
    )
    lam_f, update_lambda_f = lambda_f_function(heart)
    writers = [
        FieldWriter(comm, out / "displacement.bp", [mech.u]),
        FieldWriter(comm, out / "lambda_f.bp", [lam_f]),
    ]

    def write_fields(load):
        update_lambda_f()
        for w in writers:
            w.write(load)

    write_fields(0.0)
    i = cfg.inflation
    with Progress(
        TextColumn("[bold blue]inflating"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
        TextColumn("{task.fields[state]}"), TimeElapsedColumn(), console=console,
    ) as progress:  # fmt: skip
        task = progress.add_task("inflate", total=1.0, state="")

        def callback(load):
            write_fields(load)
            p, V = mech.pressures(), mech.cavity_volumes()
            state = "  ".join(f"{c}: {p[c] * KPA_TO_MMHG:6.2f} mmHg {V[c] * MM3_TO_ML:7.2f} mL" for c in p)
            progress.update(task, completed=load, state=state)

        t1 = time.perf_counter()

        def given(lv, rv, factor):
            return {c: v * factor for c, v in (("LV", lv), ("RV", rv)) if v is not None}

        pressures = given(i.lv_pressure_mmHg, i.rv_pressure_mmHg, MMHG_TO_KPA)
        if pressures:
            mode = "pressure"
            result = inflate(mech, solver, pressures, steps=i.steps, callback=callback)
        else:
            mode = "volume"
            volumes = given(i.lv_volume_mL, i.rv_volume_mL, ML_TO_MM3)
            result = inflate_to_volume(mech, solver, volumes, steps=i.steps, callback=callback)
        t_solve = time.perf_counter() - t1
    for w in writers:
        w.close()
    if comm.rank == 0:
        result.write_csv(out / "pv.csv")
        plot_pv_curves(result, out / "pv.png")
    final = {
        c: {
            "pressure_mmHg": result.pressure[c][-1] * KPA_TO_MMHG,
            "volume_mL": result.volume[c][-1] * MM3_TO_ML,
            "reference_volume_mL": result.volume[c][0] * MM3_TO_ML,
        }
        for c in result.pressure
    }
    summary = {
        "mode": mode,
        "final": final,
        "dofs": ndofs,
        "seconds": {"build": t_build, "solve": t_solve},
        "solver": solver.stats.as_dict(),
        "provenance": provenance(cfg, heart.geometry.mesh_hash, comm),
    }
    if comm.rank == 0:
        atomic_write_json(out / "summary.json", summary)
    for c, f in final.items():
        console.print(
            f"{c}: {f['reference_volume_mL']:.1f} mL -> {f['volume_mL']:.1f} mL at {f['pressure_mmHg']:.2f} mmHg"
        )
    console.print(f"wrote {out}/pv.csv, pv.png, summary.json, displacement.bp, lambda_f.bp ({t_solve:.1f} s solve)")
    return summary


# --------------------------------------------------------------------------------------------------------------
# coupled heartbeat
# --------------------------------------------------------------------------------------------------------------
def build_circulation(cfg: CaseConfig):
    """The coupled-mode syspul model of ``[circulation]`` (SPEC 7)."""
    from heartpatch.circulation import SysPulModel, SysPulParameters, ValveLaw

    params = SysPulParameters.from_dict(cfg.circulation.parameters)
    valve = ValveLaw(kind=cfg.circulation.valve, eps=cfg.circulation.valve_eps)
    return SysPulModel(params=params, valve=valve, ventricles="coupled")


def build_activation(cfg: CaseConfig, params):
    """alpha_LV(t), alpha_RV(t) of ``[activation]``: a calibrated table or the documented default twitch."""
    from heartpatch.activation import ActivationTable, default_activation

    a = cfg.activation
    if a.table is not None:
        return ActivationTable.read_csv(a.table, T=params.T)
    return default_activation(a.alpha_max_lv, a.alpha_max_rv, params.t_ed, params.t_es, params.T)


def heartbeat_traces(hb) -> dict[str, np.ndarray]:
    """All traces of a coupled run in solver units: 3D pressures/volumes, alpha, 0D pressures and flows."""
    r = hb.result
    t = np.asarray(r.t)
    X = np.asarray(r.states)
    p_v = np.column_stack([r.p["LV"], r.p["RV"]])
    traces = {"t": t}
    for c in ("LV", "RV"):
        traces[f"p_{c}"] = np.asarray(r.p[c])
        traces[f"V_{c}"] = np.asarray(r.V3d[c])
        traces[f"alpha_{c}"] = np.asarray(r.alpha[c])
    for k, v in hb.circ.pressures(X, t, p_v).items():
        if k not in ("p_v_l", "p_v_r"):
            traces[k] = v
    traces.update(hb.circ.flows(X))
    traces["V_0D_LV"] = X[:, 2]
    traces["V_0D_RV"] = X[:, 12]
    traces["blood_volume"] = np.asarray(hb.circ.total_blood_volume(X))
    return traces


def write_traces_csv(traces: dict[str, np.ndarray], path: Path) -> Path:
    """Traces in reported units: pressures mmHg, volumes mL, flows mL/s, alpha kPa, time s."""
    cols, data = [], []
    for k, v in traces.items():
        if k == "t":
            cols.append("t_s"), data.append(v)
        elif k.startswith("p_"):
            cols.append(f"{k}_mmHg"), data.append(v * KPA_TO_MMHG)
        elif k.startswith("V_") or k == "blood_volume":
            cols.append(f"{k}_mL"), data.append(v * MM3_TO_ML)
        elif k.startswith("q_"):
            cols.append(f"{k}_mL_per_s"), data.append(v * MM3_TO_ML)
        else:
            cols.append(f"{k}_kPa"), data.append(v)
    from heartpatch.output import atomic_write_text

    arr = np.column_stack(data)
    lines = [",".join(cols)] + [",".join(f"{x:.8g}" for x in row) for row in arr]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def plot_pv_loops(traces: dict[str, np.ndarray], sl: slice, path: Path, title: str = "") -> Path:
    """LV and RV pressure-volume loops of the cycle ``sl`` (mL, mmHg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for ax, c in zip(axes, ("LV", "RV"), strict=True):
        ax.plot(traces[f"V_{c}"][sl] * MM3_TO_ML, traces[f"p_{c}"][sl] * KPA_TO_MMHG, "-", lw=1.8)
        ax.set_xlabel(f"{c} volume [mL]")
        ax.set_ylabel(f"{c} pressure [mmHg]")
        ax.grid(alpha=0.3)
        ax.set_title(f"{c} {title}".strip())
    fig.tight_layout()
    return save_figure(fig, path)


def cycle_metrics(traces: dict[str, np.ndarray], sl: slice) -> dict:
    """SPEC 9 metrics per ventricle over the cycle ``sl`` (valve-event definition of ED and ES)."""
    from heartpatch.metrics import ventricle_metrics

    t = traces["t"][sl]
    inflow = {"LV": "q_mv", "RV": "q_tv"}
    outflow = {"LV": "q_av", "RV": "q_pv"}
    out = {}
    for c in ("LV", "RV"):
        m = ventricle_metrics(
            t, traces[f"p_{c}"][sl], traces[f"V_{c}"][sl], traces[inflow[c]][sl], traces[outflow[c]][sl], "valves"
        )
        out[c] = m.as_dict()
    return out


def case_hash(cfg: CaseConfig) -> str:
    """Hash of everything in a case that changes its physics (not the cycle budget or output times).

    ``heartbeat.dt_min`` is left out too: it only decides when the step cut-back gives up, never the steps
    taken before, so a run that failed can be resumed from its last checkpoint with a smaller ``dt_min``.
    """
    import hashlib
    import json

    import heartpatch

    data = cfg.model_dump(mode="json")
    for key in ("max_cycles", "min_cycles", "output_times", "dt_min"):
        data["heartbeat"].pop(key, None)
    data.pop("name", None)
    text = json.dumps({"case": data, "version": heartpatch.__version__}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


#: what a failed run leaves in its output directory (see :func:`record_failure`)
FAILURE_FILES = ("failure.json", "failed_state.npz", "failed_traces.csv")
#: the results of a finished run
RESULT_FILES = ("metrics.json", "traces.csv", "pv_loops.png")


def _prepare_output(out: Path, resumed: bool) -> None:
    """Clear what a killed writer left (hidden temporaries) and, for a fresh start, another run's results."""
    from heartpatch.checkpoint import remove_temporaries

    remove_temporaries(out)
    remove_temporaries(out / "fields")
    if not resumed:
        for name in RESULT_FILES + FAILURE_FILES:
            (out / name).unlink(missing_ok=True)
        for old in (out / "fields").glob("cycle*_*.bp"):
            shutil.rmtree(old, ignore_errors=True)
        for old in (out / "fields").glob("cycle*_*.vtu"):
            old.unlink()


def record_failure(hb, cfg: CaseConfig, out: Path, exc: SolverError, chash: str, heart, comm) -> SolverError:
    """Save what a failed heartbeat leaves for diagnosis and restart; return the error to raise.

    Writes ``failed_state.npz`` (the last converged state, within the cycle: the heartbeat restores it before
    it gives up), ``failed_traces.csv`` (every step up to it) and ``failure.json`` (where it failed: cycle,
    time, phase; the message; provenance). ``checkpoint.npz``, the end of the last finished cycle, is kept:
    the run resumes from it (e.g. after lowering ``heartbeat.dt_min``, which does not change the case hash).
    """
    r = hb.result
    ckpt = out / "checkpoint.npz"
    where = {"cycle": len(r.cycle_start_index), "t": hb.t, "phase": hb.phase(hb.t)}
    hb.save(out / "failed_state.npz", case_hash=chash, cycle_end=False, failure=str(exc),
            mesh_hash=heart.geometry.mesh_hash, degree=heart.mechanics.degree)  # fmt: skip
    from heartpatch.checkpoint import read_state

    done = read_state(ckpt).get("cycles_done") if ckpt.is_file() else None
    if comm.rank == 0:
        write_traces_csv(heartbeat_traces(hb), out / "failed_traces.csv")
        atomic_write_json(out / "failure.json", {
            "name": cfg.name, "status": "failed", "error": str(exc), "error_type": type(exc).__name__,
            "last_good_state": where, "step_cuts": r.step_cuts,
            "checkpoint": {"file": ckpt.name, "cycles_done": done} if done is not None else None,
            "provenance": provenance(cfg, heart.geometry.mesh_hash, comm),
        })  # fmt: skip
    resume = (f"; resume from {ckpt} (after cycle {done}) e.g. with a smaller heartbeat.dt_min" if done
              else "; no cycle finished, so a re-run starts from the beginning")  # fmt: skip
    return type(exc)(
        f"{exc}. Last good state (cycle {where['cycle']}, t = {where['t']:.4f} s, {where['phase']}) saved to "
        f"{out / 'failed_state.npz'}{resume}"
    )


def run_case(cfg: CaseConfig, out: str | Path, comm=MPI.COMM_WORLD, restart: str | Path | None = None,
             resume: bool = True, progress: Callable[[int, float, str], None] | None = None) -> dict:  # fmt: skip
    """One coupled case (SPEC 7): cycles until periodic, then metrics, traces, PV loops and 3D fields.

    Writes in ``out``: ``metrics.json`` (last cycle, with provenance), ``traces.csv`` (every step of every
    cycle), ``pv_loops.png``, ``fields/*.bp`` (displacement, lambda_f, active stress at
    ``heartbeat.output_times`` of the last cycle) and ``checkpoint.npz`` (end of the last finished cycle).

    ``restart``: start from another run's checkpoint (e.g. a periodic healthy beat). ``resume``: if ``out``
    already holds a checkpoint of this same case (same :func:`case_hash`), continue it: a run killed at any
    point loses at most the cycle in progress. ``progress(k, t, phase)`` is called after every step (cycle index
    ``k`` from 0, time ``t`` in s, phase label), e.g. by the study runner for its progress display.
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from heartpatch.heart import build_heart, cell_average, lambda_f_function
    from heartpatch.heartbeat import CoupledHeartbeat, TimeStepping
    from heartpatch.mechanics import GeneralizedAlpha

    out = Path(out)
    if comm.rank == 0:
        (out / "fields").mkdir(parents=True, exist_ok=True)
    comm.barrier()
    console = _console(comm)
    hbc = cfg.heartbeat
    t0 = time.perf_counter()
    dynamics = GeneralizedAlpha(rho=hbc.rho, rho_inf=hbc.rho_inf) if hbc.mode == "dynamic" else None
    with console.status("building heart: mesh, fibers, material"):
        heart = build_heart(cfg, comm, dynamics=dynamics)
    circ = build_circulation(cfg)
    activation = build_activation(cfg, circ.params)
    stepping = TimeStepping(hbc.dt_active, hbc.dt_passive, hbc.dt_min)
    hb = CoupledHeartbeat(heart.mechanics, heart.solver, heart.alpha, activation, circ, stepping)
    T = circ.params.T
    hb.stops = [f * T for f in hbc.output_times]
    chash = case_hash(cfg)
    ckpt = out / "checkpoint.npz"
    resumed = False
    if resume and ckpt.is_file():
        from heartpatch.checkpoint import read_state

        if read_state(ckpt).get("case_hash") == chash:
            hb.load(ckpt, resume=True)
            resumed = True
            console.print(f"resuming from {ckpt} after cycle {len(hb.result.cycle_start_index)}")
    if restart is not None and not resumed:
        hb.load(restart)
    if comm.rank == 0:
        _prepare_output(out, resumed)
    comm.barrier()
    mech = heart.mechanics
    ndofs = mech.V.dofmap.index_map.size_global * mech.V.dofmap.index_map_bs
    console.print(
        f"[bold]{cfg.name}[/]: {cfg.geometry.kind} heart ({cfg.geometry.resolution}), {ndofs} dofs (P{mech.degree}), "
        f"{hbc.mode}, built in {time.perf_counter() - t0:.1f} s; activation: {activation.source}"
    )
    lam_f, update_lambda_f = lambda_f_function(heart)
    # active stress S_a : e_f (x) e_f (kPa), cell averaged
    S_a_ff, update_S_a = cell_average(heart.active_fiber_stress, heart.geometry.mesh, mech.quadrature_degree,
                                      "active_stress")  # fmt: skip

    writers = {}
    snapshot_cells = {"lambda_f": lam_f, "active_stress": S_a_ff}
    if heart.tissue is not None:
        snapshot_cells["region"] = heart.tissue.region

    def on_step(k, t):
        # fields at the output times of the current cycle
        tm = t - k * T
        for f in hbc.output_times:
            if abs(tm - f * T) < 1e-9 or (f == 0.0 and abs(tm - T) < 1e-9):
                if k not in writers:
                    writers[k] = [
                        FieldWriter(comm, out / "fields" / f"cycle{k:02d}_displacement.bp", [mech.u]),
                        FieldWriter(comm, out / "fields" / f"cycle{k:02d}_cellwise.bp", [lam_f, S_a_ff]),
                    ]  # fmt: skip
                update_lambda_f()
                update_S_a()
                for w in writers[k]:
                    w.write(tm)
                # the same state as one self-contained VTU (deformed shape, lambda_f, S_a, regions): the report's
                # fiber-stretch pictures read it, and ParaView opens it without the ADIOS2 reader
                write_snapshot_vtu(out / "fields" / f"cycle{k:02d}_{f:.3f}T.vtu", heart.geometry.mesh,
                                   {"displacement": mech.u}, snapshot_cells, comm)  # fmt: skip

    with Progress(
        TextColumn("[bold blue]cycle {task.fields[cycle]}"), BarColumn(), TextColumn("{task.fields[phase]}"),
        TextColumn("{task.fields[state]}"), TimeElapsedColumn(), console=console,
    ) as bar:  # fmt: skip
        task = bar.add_task("beat", total=T, cycle=1, phase="", state="")

        def prog(k, t, phase):
            p, V = mech.pressures(), mech.cavity_volumes()
            state = f"LV {p['LV'] * KPA_TO_MMHG:6.1f} mmHg {V['LV'] * MM3_TO_ML:6.1f} mL"
            bar.update(task, completed=t - k * T, cycle=k + 1, phase=phase, state=state)
            if progress is not None:
                progress(k, t, phase)
            on_step(k, t)

        def on_cycle(k):
            for w in writers.pop(k - 1, []):
                w.close()
            if comm.rank == 0:  # keep the fields of the last finished cycle only
                for old in (out / "fields").glob(f"cycle{k - 1:02d}_*.bp"):
                    shutil.rmtree(old, ignore_errors=True)
                for old in (out / "fields").glob(f"cycle{k - 1:02d}_*.vtu"):
                    old.unlink(missing_ok=True)
            hb.save(ckpt, case_hash=chash, cycle_end=True, mesh_hash=heart.geometry.mesh_hash, degree=mech.degree)
            err = hb.result.periodicity_errors[-1]
            console.print(f"cycle {k + 1}: {hb.result.cycle_seconds[-1]:.1f} s, periodicity error {err:.2e}")

        try:
            hb.run(max_cycles=hbc.max_cycles, tol=hbc.periodicity_tol, min_cycles=hbc.min_cycles, progress=prog,
                   on_cycle=on_cycle, prefit=hbc.prefit, accelerate=hbc.accelerate)  # fmt: skip
        except SolverError as exc:
            for ws in writers.values():
                for w in ws:
                    w.close()
            raise record_failure(hb, cfg, out, exc, chash, heart, comm) from exc
    for ws in writers.values():
        for w in ws:
            w.close()
    traces = heartbeat_traces(hb)
    i0 = hb.result.cycle_start_index[-1]
    sl = slice(i0, len(traces["t"]))
    metrics = cycle_metrics(traces, sl)
    r = hb.result
    summary = {
        "name": cfg.name,
        "metrics": metrics,
        "cycles": len(r.cycle_start_index),
        "periodicity_errors": r.periodicity_errors,
        "periodic": bool(r.periodicity_errors and r.periodicity_errors[-1] < hbc.periodicity_tol),
        "seconds_per_cycle": r.cycle_seconds,
        "steps_last_cycle": len(traces["t"]) - 1 - i0,
        "newton_iterations_per_step_last_cycle": float(np.mean(r.newton_iterations[i0 + 1:])),
        "step_cuts": r.step_cuts,
        "dofs": ndofs,
        "activation": activation.source,
        "solver": heart.solver.stats.as_dict(),
        "provenance": provenance(cfg, heart.geometry.mesh_hash, comm),
    }
    if comm.rank == 0:
        write_traces_csv(traces, out / "traces.csv")
        plot_pv_loops(traces, sl, out / "pv_loops.png", title=cfg.name)
        atomic_write_json(out / "metrics.json", summary)
        for name in FAILURE_FILES:  # an earlier attempt's failure, now superseded
            (out / name).unlink(missing_ok=True)
    for c in ("LV", "RV"):
        m = metrics[c]
        console.print(
            f"{c}: EDV {m['edv_ml']:.1f} mL  ESV {m['esv_ml']:.1f} mL  SV {m['sv_ml']:.1f} mL  EF {m['ef']:.3f}  "
            f"SW {m['sw_j']:.3f} J  peak {m['p_peak_mmhg']:.1f} mmHg"
        )
    return summary
