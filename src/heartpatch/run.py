"""The run pipeline: a validated case in, result files out (passive inflation, the coupled heartbeat).

Each driver builds the model of the case (:mod:`heartpatch.heart`), runs it with rich progress output on rank 0,
and writes its results atomically with a provenance record (:mod:`heartpatch.output`). A coupled run
(:func:`run_case`) goes top-down through four steps:

1. :func:`prepare_run`: heart, circulation, activation and time stepping; resume, restart or a fresh start
   -> a :class:`RunState`;
2. :func:`beat`: cycles until periodic, with progress, the 3D fields at the output times (:class:`CycleFields`)
   and a checkpoint per cycle (a failure leaves its files, :func:`record_failure`);
3. :func:`collect`: traces, SPEC 9 metrics of the last cycle and the summary -> a :class:`RunResult`;
4. :func:`write`: ``traces.csv``, ``pv_loops.png``, ``metrics.json``.

Every file of a coupled run is named and formatted by :class:`heartpatch.rundir.RunDirectory`.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI

import heartpatch
from heartpatch.circulation import V_V_L, V_V_R
from heartpatch.config import CaseConfig, with_overrides, without_neutral_keys
from heartpatch.config.hashing import read_start_state
from heartpatch.errors import ConfigError, SolverError
from heartpatch.heart import (
    HeartModel,
    build_heart,
    cell_average,
    coupled_heartbeat,
    lambda_f_function,
)
from heartpatch.heartbeat import CoupledHeartbeat
from heartpatch.inflation import inflate, inflate_to_volume
from heartpatch.mechanics import GeneralizedAlpha
from heartpatch.metrics import cycle_metrics as _cycle_metrics
from heartpatch.metrics import uncertainty_record
from heartpatch.output import FieldWriter, atomic_write_json, provenance, save_figure, write_snapshot_vtu
from heartpatch.progress import PlainProgress, rank_console
from heartpatch.rundir import RunDirectory
from heartpatch.units import KPA_TO_MMHG, ML_TO_MM3, MM3_TO_ML, MMHG_TO_KPA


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

    out = Path(out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    console = rank_console(comm)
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
        TextColumn("[bold blue]inflating"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TextColumn("{task.fields[state]}"),
        TimeElapsedColumn(),
        console=console,
    ) as progress:
        task = progress.add_task("inflate", total=1.0, state="")
        plain = PlainProgress(console, f"inflate {cfg.name}")

        def callback(load):
            write_fields(load)
            p, V = mech.pressures(), mech.cavity_volumes()
            state = "  ".join(f"{c}: {p[c] * KPA_TO_MMHG:6.2f} mmHg {V[c] * MM3_TO_ML:7.2f} mL" for c in p)
            progress.update(task, completed=load, state=state)
            plain.step(f"load {100 * load:.0f} %", " ".join(state.split()), force=load >= 1.0)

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
# coupled heartbeat: run_case = prepare_run -> beat -> collect -> write
# --------------------------------------------------------------------------------------------------------------
def case_hash(cfg: CaseConfig) -> str:
    """Hash of everything in a case that changes its physics (not the cycle budget or output times).

    ``heartbeat.dt_min`` is left out too: it only decides when the step cut-back gives up, never the steps
    taken before, so a run that failed can be resumed from its last checkpoint with a smaller ``dt_min``. Keys
    of :data:`heartpatch.config.HASH_NEUTRAL` at their neutral value are left out (the cases computed before they
    existed: :func:`~heartpatch.config.without_neutral_keys`).
    """
    data = cfg.model_dump(mode="json")
    for key in ("max_cycles", "min_cycles", "output_times", "dt_min"):
        data["heartbeat"].pop(key, None)
    data = without_neutral_keys(data)
    data.pop("name", None)
    text = json.dumps({"case": data, "version": heartpatch.__version__}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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


def cycle_metrics(traces: dict[str, np.ndarray], sl: slice) -> dict:
    """SPEC 9 metrics per ventricle over the cycle ``sl`` (valve-event definition of ED and ES);
    :func:`heartpatch.metrics.cycle_metrics`."""
    return _cycle_metrics(traces, sl)


def previous_cycle_metrics(traces: dict[str, np.ndarray], cycle_start_index: list[int]) -> tuple[dict | None, str]:
    """The metrics of the cycle before the last one (from its own samples), or (None, why) if there is none or
    its valve events cannot be found."""
    if len(cycle_start_index) < 2:
        return None, f"{len(cycle_start_index)} cycle(s) run: no previous cycle to compare with"
    try:
        return cycle_metrics(traces, slice(cycle_start_index[-2], cycle_start_index[-1] + 1)), ""
    except ConfigError as exc:
        return None, f"the previous cycle has no metrics: {exc}"


#: the subdirectory of a dynamic run that holds its quasi-static lead-in (``heartbeat.lead_in``)
LEAD_IN = "lead_in"


def run_case(
    cfg: CaseConfig,
    out: str | Path,
    comm=MPI.COMM_WORLD,
    restart: str | Path | None = None,
    resume: bool = True,
    progress: Callable[[int, float, str], None] | None = None,
) -> dict:
    """One coupled case (SPEC 7): cycles until periodic, then metrics, traces, PV loops and 3D fields.

    Writes in ``out`` (:class:`~heartpatch.rundir.RunDirectory`): ``metrics.json`` (last cycle, with
    provenance), ``traces.csv`` (every step of every cycle), ``pv_loops.png``, ``fields/`` (displacement,
    lambda_f, active stress at ``heartbeat.output_times`` of the last cycle) and ``checkpoint.npz`` (end of the
    last finished cycle).

    ``restart``: start from another run's checkpoint (e.g. a periodic healthy beat); without one, a dynamic case
    with ``heartbeat.lead_in = "quasistatic"`` starts from its quasi-static twin's periodic state, computed first in
    ``out/lead_in`` (:func:`quasistatic_lead_in`). ``resume``: if ``out``
    already holds a checkpoint of this same case (same :func:`case_hash`), continue it: a run killed at any
    point loses at most the cycle in progress. ``progress(k, t, phase)`` is called after every step (cycle index
    ``k`` from 0, time ``t`` in s, phase label), e.g. by the study runner for its progress display.
    """
    if restart is None and needs_lead_in(cfg, out, resume):
        restart = quasistatic_lead_in(cfg, out, comm, progress)
    run = prepare_run(cfg, out, comm, restart=restart, resume=resume)
    beat(run, progress)
    result = collect(run)
    lead = RunDirectory(Path(out) / LEAD_IN)
    if cfg.heartbeat.mode == "dynamic" and lead.has_metrics():
        done = lead.read_metrics()
        keys = ("cycles", "periodic", "periodicity_errors", "seconds_per_cycle")
        result.summary["lead_in"] = {"directory": LEAD_IN, **{k: done.get(k) for k in keys}}
    write(run, result)
    return result.summary


def needs_lead_in(cfg: CaseConfig, out: str | Path, resume: bool = True) -> bool:
    """A dynamic case with ``lead_in = "quasistatic"`` that does not continue its own checkpoint in ``out``."""
    hbc = cfg.heartbeat
    if hbc.mode != "dynamic" or hbc.lead_in != "quasistatic":
        return False
    own = RunDirectory(out).checkpoint_state().get("case_hash") if resume else None
    return own != case_hash(cfg)


def quasistatic_lead_in(cfg: CaseConfig, out: str | Path, comm=MPI.COMM_WORLD, progress=None) -> Path:
    """The quasi-static twin of a dynamic case to its periodic state in ``out/lead_in`` (resumed if killed):
    the start of the dynamic beats (SPEC 3 dynamics from the quasi-static periodic state, the wall at rest;
    :meth:`heartpatch.heartbeat.CoupledHeartbeat.load`). Returns its checkpoint."""
    twin = with_overrides(cfg, {"heartbeat.mode": "quasistatic"}, "heartbeat.lead_in")

    def lead_progress(k, t, phase):
        if progress is not None:
            progress(k, t, f"quasi-static lead-in, {phase}")

    lead = RunDirectory(Path(out) / LEAD_IN)
    if not (lead.has_metrics() and lead.checkpoint_state().get("case_hash") == case_hash(twin)):  # else: finished
        rank_console(comm).print(f"{cfg.name}: quasi-static lead-in to the periodic state in {lead.path}")
        run_case(twin, lead.path, comm, resume=True, progress=lead_progress)
    return lead.checkpoint


@dataclass
class RunState:
    """A coupled run ready to beat: the model of the case, its heartbeat and where it writes (:func:`prepare_run`)."""

    cfg: CaseConfig
    rundir: RunDirectory
    comm: object
    console: object
    heart: HeartModel
    heartbeat: CoupledHeartbeat
    activation: object
    case_hash: str
    resumed: bool

    @property
    def T(self) -> float:
        """The cycle length (s)."""
        return self.heartbeat.circ.params.T

    @property
    def dofs(self) -> int:
        V = self.heart.mechanics.V
        return V.dofmap.index_map.size_global * V.dofmap.index_map_bs

    def save_checkpoint(self, path: Path, **state) -> None:
        """The heartbeat's state with what identifies the case and its heart (for resume and restart checks)."""
        self.heartbeat.save(
            path,
            case_hash=self.case_hash,
            mesh_hash=self.heart.geometry.mesh_hash,
            degree=self.heart.mechanics.degree,
            **state,
        )


def start_from_state(hb, path, steps: int = 6) -> dict:
    """The first beat from another run's 0D state (``heartbeat.start_state``), instead of the PV prefit.

    Only the 0D state ``x`` is read (a checkpoint's, or a JSON file holding it alone:
    :func:`heartpatch.config.hashing.read_start_state`), so any mesh's run serves (e.g. a coarser one of the same heart): the heart
    at rest is inflated to its ventricular volumes at t = 0 and the rest of the closed loop takes the state as it
    is, with its total blood volume (:meth:`~heartpatch.heartbeat.CoupledHeartbeat.start_at`). Quasi-static.
    """
    y = read_start_state(path)
    if y.shape != hb.x.shape:
        raise ConfigError(f"heartbeat.start_state {path}: its 0D state has {y.size} values, this model {hb.x.size}")
    for c in ("LV", "RV"):
        hb.alpha[c].value = hb.activation(hb.t, c)
    if not hb.start_at(y, steps=steps):
        raise SolverError(f"the heart at rest could not be inflated to the volumes of heartbeat.start_state {path}")
    hb.first_step, hb.at_rest = True, False
    dV = {c: float(hb.x[i] - y[i]) for c, i in (("LV", V_V_L), ("RV", V_V_R))}
    hb.result.prefit = {"method": "start state", "path": str(path), "dV": dV}
    return hb.result.prefit


def prepare_run(
    cfg: CaseConfig, out: str | Path, comm=MPI.COMM_WORLD, restart: str | Path | None = None, resume: bool = True
) -> RunState:
    """Build the model of the case (heart, circulation, activation, time stepping) and decide where it starts.

    It continues the checkpoint in ``out`` if that is of the same case (``resume``), else starts from the
    ``restart`` checkpoint if given, else from rest; a fresh start clears an earlier run's results in ``out``.
    """
    rd = RunDirectory(out)
    if comm.rank == 0:
        rd.create()
    comm.barrier()
    console = rank_console(comm)
    hbc = cfg.heartbeat
    t0 = time.perf_counter()
    dynamics = GeneralizedAlpha(rho=hbc.rho, rho_inf=hbc.rho_inf) if hbc.mode == "dynamic" else None
    with console.status("building heart: mesh, fibers, material"):
        heart = build_heart(cfg, comm, dynamics=dynamics)
    hb = coupled_heartbeat(cfg, heart)
    circ, activation = hb.circ, hb.activation
    hb.stops = [f * circ.params.T for f in hbc.output_times]
    chash = case_hash(cfg)
    resumed = False
    if resume and rd.has_checkpoint() and rd.checkpoint_state().get("case_hash") == chash:
        hb.load(rd.checkpoint, resume=True)
        resumed = True
        console.print(f"resuming from {rd.checkpoint} after cycle {len(hb.result.cycle_start_index)}")
    if restart is not None and not resumed:
        hb.load(restart)
    elif hbc.start_state is not None and not resumed and hbc.mode == "quasistatic":
        info = start_from_state(hb, hbc.start_state)
        dV = ", ".join(f"{c} {v * MM3_TO_ML:+.2f} mL" for c, v in info["dV"].items())
        console.print(f"first beat from the 0D state of {hbc.start_state} (cavities off its volumes by {dV})")
    if comm.rank == 0:
        rd.prepare(resumed)
    comm.barrier()
    run = RunState(cfg, rd, comm, console, heart, hb, activation, chash, resumed)
    mech = heart.mechanics
    console.print(
        f"[bold]{cfg.name}[/]: {cfg.geometry.kind} heart ({cfg.geometry.resolution}), {run.dofs} dofs (P{mech.degree}), "
        f"{hbc.mode}, built in {time.perf_counter() - t0:.1f} s; activation: {activation.source}"
    )
    return run


class CycleFields:
    """The 3D fields at the ``heartbeat.output_times`` of each cycle, as files of the run directory.

    Per cycle: the displacement and the cellwise lambda_f and active stress ``S_a : e_f (x) e_f`` (kPa, cell
    averages) as ParaView series, and at each output time the same state as one self-contained VTU (deformed
    shape, lambda_f, S_a, regions): the report's fiber-stretch pictures read it, and ParaView opens it without
    the ADIOS2 reader. Only the fields of the last finished cycle (and the one in progress) are kept; at each cycle
    end ``fields/last_cycle.pvd`` lists that cycle's snapshots as one time series (ParaView opens it in one step).
    """

    def __init__(self, run: RunState):
        self.run = run
        heart, mech = run.heart, run.heart.mechanics
        self.lambda_f, self._update_lambda_f = lambda_f_function(heart)
        self.active_stress, self._update_active_stress = cell_average(
            heart.active_fiber_stress, heart.geometry.mesh, mech.quadrature_degree, "active_stress"
        )
        self.snapshot_cells = {"lambda_f": self.lambda_f, "active_stress": self.active_stress}
        if heart.tissue is not None:
            self.snapshot_cells["region"] = heart.tissue.region
        # 0 LV free wall, 1 RV free wall, 2 septum (the rule-based label, SPEC 2)
        self.snapshot_cells["ventricle_wall"] = heart.microstructure.region
        self.writers: dict[int, list[FieldWriter]] = {}

    def _series(self, k: int) -> list[FieldWriter]:
        if k not in self.writers:
            rd, comm, u = self.run.rundir, self.run.comm, self.run.heart.mechanics.u
            self.writers[k] = [
                FieldWriter(comm, rd.field_series(k, "displacement"), [u]),
                FieldWriter(comm, rd.field_series(k, "cellwise"), [self.lambda_f, self.active_stress]),
            ]
        return self.writers[k]

    def step(self, k: int, t: float) -> None:
        """After a step of cycle ``k`` to time ``t``: write the fields if ``t`` is an output time of the cycle."""
        run = self.run
        T = run.T
        tm = t - k * T
        for f in run.cfg.heartbeat.output_times:
            if abs(tm - f * T) < 1e-9 or (f == 0.0 and abs(tm - T) < 1e-9):
                writers = self._series(k)
                self._update_lambda_f()
                self._update_active_stress()
                for w in writers:
                    w.write(tm)
                write_snapshot_vtu(
                    run.rundir.snapshot(k, f),
                    run.heart.geometry.mesh,
                    {"displacement": run.heart.mechanics.u},
                    self.snapshot_cells,
                    run.comm,
                )

    def cycle_done(self, k: int) -> None:
        """Cycle ``k`` finished: close and remove the fields of cycle ``k - 1`` (the last cycle's are kept)."""
        for w in self.writers.pop(k - 1, []):
            w.close()
        if self.run.comm.rank == 0:
            self.run.rundir.clear_cycle_fields(k - 1)
            self.run.rundir.write_last_cycle_series(k, self.run.T)

    def close(self) -> None:
        for writers in self.writers.values():
            for w in writers:
                w.close()


def beat(run: RunState, progress: Callable[[int, float, str], None] | None = None) -> None:
    """Beat until periodic (``heartbeat.periodicity_tol``) or ``heartbeat.max_cycles`` (SPEC 7).

    A progress bar on rank 0 (and ``progress(k, t, phase)`` after every step), the 3D fields at the output times
    (:class:`CycleFields`), a checkpoint at the end of every cycle. A :class:`SolverError` leaves the failure
    files (:func:`record_failure`) and is raised with where the run can go on from.
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    hbc, hb, mech, T, console = run.cfg.heartbeat, run.heartbeat, run.heart.mechanics, run.T, run.console
    fields = CycleFields(run)
    with Progress(
        TextColumn("[bold blue]cycle {task.fields[cycle]}"),
        BarColumn(),
        TextColumn("{task.fields[phase]}"),
        TextColumn("{task.fields[state]}"),
        TimeElapsedColumn(),
        console=console,
    ) as bar:
        task = bar.add_task("beat", total=T, cycle=1, phase="", state="")
        plain = PlainProgress(console, run.cfg.name)  # plain lines when the console is not a terminal

        def on_step(k, t, phase):
            p, V = mech.pressures(), mech.cavity_volumes()
            state = f"LV {p['LV'] * KPA_TO_MMHG:6.1f} mmHg {V['LV'] * MM3_TO_ML:6.1f} mL"
            bar.update(task, completed=t - k * T, cycle=k + 1, phase=phase, state=state)
            where = f"t = {t:.3f} s ({(t - k * T) / T:.2f} T)"
            plain.step(f"cycle {k + 1}/{hbc.max_cycles}", where, phase, " ".join(state.split()))
            if progress is not None:
                progress(k, t, phase)
            fields.step(k, t)

        def on_cycle(k):
            fields.cycle_done(k)
            run.save_checkpoint(run.rundir.checkpoint, cycle_end=True)
            err = hb.result.periodicity_errors[-1]
            console.print(f"cycle {k + 1}: {hb.result.cycle_seconds[-1]:.1f} s, periodicity error {err:.2e}")

        if hbc.prefit and hbc.mode == "quasistatic" and hb.at_rest and not hb.result.cycle_start_index:
            plain.note("fitting the 0D circulation to quasi-static PV tests of the 3D heart before the first beat")
        try:
            hb.run(
                max_cycles=hbc.max_cycles,
                tol=hbc.periodicity_tol,
                min_cycles=hbc.min_cycles,
                progress=on_step,
                on_cycle=on_cycle,
                prefit=hbc.prefit,
                accelerate=hbc.accelerate,
            )
        except SolverError as exc:
            fields.close()
            raise record_failure(run, exc) from exc
    fields.close()


def record_failure(run: RunState, exc: SolverError) -> SolverError:
    """Save what a failed heartbeat leaves for diagnosis and restart; return the error to raise.

    Writes ``failed_state.npz`` (the last converged state, within the cycle: the heartbeat restores it before
    it gives up), ``failed_traces.csv`` (every step up to it) and ``failure.json`` (where it failed: cycle,
    time, phase; the message; provenance). ``checkpoint.npz``, the end of the last finished cycle, is kept:
    the run resumes from it (e.g. after lowering ``heartbeat.dt_min``, which does not change the case hash).
    """
    hb, rd, cfg = run.heartbeat, run.rundir, run.cfg
    r = hb.result
    where = {"cycle": len(r.cycle_start_index), "t": hb.t, "phase": hb.phase(hb.t)}
    run.save_checkpoint(rd.failed_state, cycle_end=False, failure=str(exc))
    done = rd.checkpoint_state().get("cycles_done")
    if run.comm.rank == 0:
        rd.write_traces(heartbeat_traces(hb), failed=True)
        rd.write_failure(
            {
                "name": cfg.name,
                "status": "failed",
                "error": str(exc),
                "error_type": type(exc).__name__,
                "last_good_state": where,
                "step_cuts": r.step_cuts,
                "checkpoint": {"file": rd.checkpoint.name, "cycles_done": done} if done is not None else None,
                "provenance": provenance(cfg, run.heart.geometry.mesh_hash, run.comm),
            }
        )
    resume = (
        f"; resume from {rd.checkpoint} (after cycle {done}) e.g. with a smaller heartbeat.dt_min"
        if done
        else "; no cycle finished, so a re-run starts from the beginning"
    )
    return type(exc)(
        f"{exc}. Last good state (cycle {where['cycle']}, t = {where['t']:.4f} s, {where['phase']}) saved to "
        f"{rd.failed_state}{resume}"
    )


@dataclass
class RunResult:
    """What a finished run reports: every trace (solver units), the samples of the last cycle, the summary."""

    traces: dict[str, np.ndarray]
    last_cycle: slice
    summary: dict


def collect(run: RunState) -> RunResult:
    """The traces of the run and the summary of its last cycle: SPEC 9 metrics, those of the cycle before
    (``metrics_previous_cycle``, None with one cycle), the periodicity part of their uncertainty (``uncertainty``:
    that change and the surrogate's predicted distance to the periodic state, :func:`heartpatch.metrics.uncertainty_record`),
    periodicity, cost, provenance."""
    hbc, r = run.cfg.heartbeat, run.heartbeat.result
    traces = heartbeat_traces(run.heartbeat)
    i0 = r.cycle_start_index[-1]
    sl = slice(i0, len(traces["t"]))
    last = cycle_metrics(traces, sl)
    previous, why = previous_cycle_metrics(traces, r.cycle_start_index)
    predicted, why_not = run.heartbeat.predicted_distance()
    summary = {
        "name": run.cfg.name,
        "metrics": last,
        "metrics_previous_cycle": previous,
        "uncertainty": uncertainty_record(last, previous, why, predicted, why_not),
        "cycles": len(r.cycle_start_index),
        "periodicity_errors": r.periodicity_errors,
        "periodic": bool(r.periodicity_errors and r.periodicity_errors[-1] < hbc.periodicity_tol),
        "seconds_per_cycle": r.cycle_seconds,
        "steps_last_cycle": len(traces["t"]) - 1 - i0,
        "newton_iterations_per_step_last_cycle": float(np.mean(r.newton_iterations[i0 + 1 :])),
        "step_cuts": r.step_cuts,
        "valve_landings": r.landings,
        "dofs": run.dofs,
        "activation": run.activation.source,
        "solver": run.heart.solver.stats.as_dict(),
        "provenance": provenance(run.cfg, run.heart.geometry.mesh_hash, run.comm),
    }
    return RunResult(traces, sl, summary)


def write(run: RunState, result: RunResult) -> None:
    """``traces.csv``, ``pv_loops.png`` and ``metrics.json`` (rank 0); an earlier attempt's failure files go."""
    rd = run.rundir
    if run.comm.rank == 0:
        rd.write_traces(result.traces)
        rd.write_pv_loops(result.traces, result.last_cycle, title=run.cfg.name)
        rd.write_metrics(result.summary)
        rd.clear_failure()  # an earlier attempt's failure, now superseded
    run.comm.barrier()  # every rank returns once the files exist (callers read traces.csv on every rank)
    for c in ("LV", "RV"):
        m = result.summary["metrics"][c]
        run.console.print(
            f"{c}: EDV {m['edv_ml']:.1f} mL  ESV {m['esv_ml']:.1f} mL  SV {m['sv_ml']:.1f} mL  EF {m['ef']:.3f}  "
            f"SW {m['sw_j']:.3f} J  peak {m['p_peak_mmhg']:.1f} mmHg"
        )
