"""The activation inverse of the healthy heart (SPEC 8): alpha_LV(t), alpha_RV(t) from target traces.

For target LV and RV pressure and volume traces over one cycle, ``alpha_LV(t)``, ``alpha_RV(t)`` are found at every
sample: the target pressures are prescribed and the activations are the Lagrange multipliers of the target volumes
(SPEC 8: "the activation is the unknown conjugate to a volume constraint"). Where an activation would be negative
(the passive heart is softer than the target, e.g. a diastolic point above the heart's EDPVR) it is clamped at 0,
the ventricle is pressure-controlled and the volume mismatch is recorded (a KKT active set: a clamped ventricle is
released again when its passive volume exceeds the target, i.e. when contraction is needed).

The default targets come from the 0D-only heart (SPEC 7, elastance ventricles) at its periodic state, rescaled to
the 3D heart by a constant volume shift per ventricle: at ``t = t_ed`` (the onset of 0D ventricular activation,
where both 0D ventricles are purely passive) the 3D heart is inflated passively to the 0D pressures, and each 0D
volume trace is shifted so that it passes through the 3D volume there. The 0D flows depend on pressures only, so the
shifted traces are an exact solution of the closed loop with the 3D volumes (the blood volume grows by the shifts);
at ``t_ed`` the targets are exactly passive (alpha = 0), before it (filling, where the 0D compliance is larger than
the 3D heart's at low volume) and after it (systole) they need alpha >= 0. The calibration also returns the 0D
initial pressures that give a coupled run started from the unloaded 3D heart the blood volume of these targets
(SPEC 7: "the calibration adapts them to the geometry"), and the periodic state at ``t = 0`` as a restart
checkpoint.

Units: solver units inside (mm, s, kPa, mm^3); user-facing inputs and files in mL, mmHg, s.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI

from heartpatch.activation import ActivationTable
from heartpatch.calibration.figures import plot_activation_fit
from heartpatch.calibration.passive import reference_volumes
from heartpatch.calibration.store import toml_dumps, write_initial_state
from heartpatch.circulation import IDX, V_V_L, V_V_R, integrate
from heartpatch.config import CaseConfig, with_overrides
from heartpatch.errors import ConfigError, SolverError
from heartpatch.heart import build_circulation, build_heart, circulation_parameters
from heartpatch.inflation import continuation, inflate
from heartpatch.output import atomic_write_json, atomic_write_text, provenance
from heartpatch.progress import rank_console
from heartpatch.rundir import RunDirectory
from heartpatch.run import run_case
from heartpatch.units import KPA_TO_MMHG, ML_TO_MM3, MM3_TO_ML, MMHG_TO_KPA


@dataclass
class CycleTargets:
    """Target pressure and volume traces of each ventricle over one cycle (solver units: s, kPa, mm^3).

    Attributes
    ----------
    t : times in [0, T), increasing.
    p, V : ``{"LV": array, "RV": array}``.
    T : cycle length (s).
    source : how the targets were obtained.
    reference_index : a sample where the heart is (nearly) passive; the inverse starts there.
    states : (n, 18) 0D states with the 3D ventricular volumes (0D targets only), for restarts.
    volume_shift : the shift added to each 0D volume trace (mm^3; 0D targets only).
    model : the 0D model that produced the targets (0D targets only).
    """

    t: np.ndarray
    p: dict
    V: dict
    T: float
    source: str
    reference_index: int = 0
    states: np.ndarray | None = None
    volume_shift: dict | None = None
    model: object = None

    @property
    def cavities(self) -> list[str]:
        return list(self.p)

    def at(self, t) -> tuple[dict, dict]:
        """Targets at times ``t`` by periodic linear interpolation."""
        tm = np.mod(np.asarray(t, dtype=float), self.T)
        return (
            {c: np.interp(tm, self.t, self.p[c], period=self.T) for c in self.p},
            {c: np.interp(tm, self.t, self.V[c], period=self.T) for c in self.V},
        )

    def write_csv(self, path: str | Path) -> Path:
        """The targets in the data-file format of :func:`read_cycle_targets` (s, mmHg, mL)."""
        cols = ["t_s"] + [f"{q}_{c}_{u}" for c in self.p for q, u in (("p", "mmHg"), ("V", "mL"))]
        rows = [",".join(cols)]
        for i, ti in enumerate(self.t):
            vals = [ti]
            for c in self.p:
                vals += [self.p[c][i] * KPA_TO_MMHG, self.V[c][i] * MM3_TO_ML]
            rows.append(",".join(f"{v:.10g}" for v in vals))
        return atomic_write_text(path, "\n".join(rows) + "\n")


def read_cycle_targets(path: str | Path, T: float) -> CycleTargets:
    """Read target traces from a CSV file: columns ``t, p_LV, V_LV[, p_RV, V_RV]`` in s, mmHg, mL.

    Column names may carry unit suffixes (``t_s``, ``p_LV_mmHg``, ``V_LV_mL``). The times must be increasing and
    lie in [0, T]; a last sample at t = T (a repeat of t = 0 of a periodic trace) is dropped. The inverse starts at
    the LV's largest volume (end-diastole, where the heart is closest to passive).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"target traces not found: {path}")
    with open(path) as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    if len(rows) < 3:
        raise ConfigError(f"{path}: needs a header and at least 2 rows (t, p_LV, V_LV, p_RV, V_RV)")

    def key(name: str) -> str:
        n = name.strip()
        for suffix in ("_mmHg", "_mmhg", "_mL", "_ml", "_s"):
            n = n.removesuffix(suffix)
        return n.lower()

    header = [key(h) for h in rows[0]]
    try:
        data = np.array(rows[1:], dtype=float)
    except ValueError as exc:
        raise ConfigError(f"{path}: non-numeric value in the target traces ({exc})") from None
    col = {h: j for j, h in enumerate(header)}
    needed = {"t": "t", "p_lv": "p_LV", "v_lv": "V_LV"}
    missing = [name for k, name in needed.items() if k not in col]
    if missing:
        raise ConfigError(
            f"{path}: missing column(s) {missing}; expected t, p_LV, V_LV, p_RV, V_RV (s, mmHg, mL), got {rows[0]}"
        )
    cav = ["LV"] + (["RV"] if "p_rv" in col and "v_rv" in col else [])
    t = data[:, col["t"]]
    if not np.all(np.isfinite(data)):
        raise ConfigError(f"{path}: the target traces contain NaN or Inf")
    if np.any(np.diff(t) <= 0) or t[0] < 0 or t[-1] > T + 1e-9:
        raise ConfigError(f"{path}: times must increase strictly and lie in [0, T = {T}] s")
    keep = slice(None)
    if t.size > 2 and abs(t[-1] - T) < 1e-9 and abs(t[0]) < 1e-9:
        keep = slice(0, -1)
    p = {c: data[keep, col[f"p_{c.lower()}"]] * MMHG_TO_KPA for c in cav}
    V = {c: data[keep, col[f"v_{c.lower()}"]] * ML_TO_MM3 for c in cav}
    if any(np.any(v <= 0) for v in V.values()):
        raise ConfigError(f"{path}: target volumes must be positive (mL)")
    return CycleTargets(t[keep].copy(), p, V, T, f"data file {path.name}", int(np.argmax(V["LV"])))


def zero_d_cycle_targets(
    case: CaseConfig,
    heart,
    dt: float | None = None,
    periodicity_tol: float = 1e-4,
    max_cycles: int = 200,
    passive_steps: int = 10,
) -> CycleTargets:
    """Default targets: the 0D-only heart (elastance ventricles, SPEC 7) at its periodic state, volume-shifted to the
    3D heart (module docstring).

    Parameters
    ----------
    case : the case whose ``[circulation]`` defines the 0D model (valve law, parameters).
    heart : :class:`heartpatch.heart.HeartModel` (BiV); it is inflated passively (alpha = 0) to the 0D pressures
        at ``t_ed`` and left in that state.
    dt : time step of the 0D integration and of the targets (default ``heartbeat.dt_active``).
    """
    mech = heart.mechanics
    if sorted(mech.cavities) != ["LV", "RV"]:
        raise ConfigError(
            f"0D target traces need a biventricular heart (this one has {mech.cavities}); "
            "give target traces from a data file instead"
        )
    dt = float(dt if dt is not None else case.heartbeat.dt_active)
    model = build_circulation(case, ventricles="elastance")
    params = model.params
    res = integrate(
        model, model.initial_state(), dt=dt, until_periodic=True, tol=periodicity_tol, max_cycles=max_cycles
    )
    if not res.periodic:
        raise SolverError(
            f"the 0D-only heart did not become periodic to {periodicity_tol} in {max_cycles} cycles "
            f"(last error {res.periodicity_errors[-1]:.2e})"
        )
    sl = res.cycle_slice(-1)
    t = res.t[sl] - res.t[sl][0]
    states = res.states[sl].copy()
    p0d = res.pressures()
    p = {"LV": p0d["p_v_l"][sl].copy(), "RV": p0d["p_v_r"][sl].copy()}
    # drop the closing sample t = T (it is the next cycle's t = 0)
    t, states = t[:-1], states[:-1]
    p = {c: v[:-1] for c, v in p.items()}
    k_ed = int(np.argmin(np.abs(t - params.t_ed)))
    for c in ("LV", "RV"):
        heart.alpha[c].value = 0.0
    inflate(mech, heart.solver, {c: float(p[c][k_ed]) for c in ("LV", "RV")}, steps=passive_steps)
    V_ed = mech.cavity_volumes()
    idx = {"LV": V_V_L, "RV": V_V_R}
    shift = {c: V_ed[c] - states[k_ed, idx[c]] for c in ("LV", "RV")}
    for c in ("LV", "RV"):
        states[:, idx[c]] += shift[c]
    V = {c: states[:, idx[c]].copy() for c in ("LV", "RV")}
    source = (
        f"0D-only heart (syspul, elastance ventricles) periodic to {res.periodicity_errors[-1]:.1e} after "
        f"{res.n_cycles} cycles, dt = {dt} s; volumes shifted by LV {shift['LV'] * MM3_TO_ML:+.2f} mL, "
        f"RV {shift['RV'] * MM3_TO_ML:+.2f} mL to the 3D heart's passive volumes at t_ed = "
        f"{t[k_ed]:.3f} s"
    )
    return CycleTargets(t, p, V, params.T, source, k_ed, states, shift, model)


def coupled_initial_pressures(targets: CycleTargets, V_ref: dict) -> dict[str, float]:
    """Initial 0D pressures (SysPulParameters ``p_*_0``, kPa) for a coupled run from the unloaded 3D heart.

    The compartments start at the targets' state at t = 0 (atria at ``E_min`` since every activation is 0 there,
    the arterial node at its compliance pressure), and the systemic veins additionally hold the blood that the
    targets have in the ventricles beyond the unloaded volumes ``V_ref`` (mm^3): the coupled run then has the
    targets' total blood volume and settles on their periodic orbit.
    """
    if targets.states is None or targets.model is None:
        raise ConfigError("initial 0D pressures need 0D targets (zero_d_cycle_targets)")
    P = targets.model.params
    x = targets.states[0]
    deficit = sum(targets.V[c][0] - V_ref[c] for c in ("LV", "RV"))
    return {
        "p_at_l_0": P.E_at_min_l * (x[IDX["V_at_l"]] - P.V_at_l_u),
        "p_ar_sys_0": float(x[IDX["p_ard_sys"]]),
        "p_ven_sys_0": float(x[IDX["p_ven_sys"]] + deficit / P.C_ven_sys),
        "p_at_r_0": P.E_at_min_r * (x[IDX["V_at_r"]] - P.V_at_r_u),
        "p_ar_pul_0": float(x[IDX["p_ar_pul"]]),
        "p_ven_pul_0": float(x[IDX["p_ven_pul"]]),
    }


# ==============================================================================================================
# Activation inverse
# ==============================================================================================================
@dataclass
class ActivationFit:
    """Result of :func:`invert_activation` (solver units).

    Attributes
    ----------
    t : sample times [s]; ``alpha`` [kPa], ``p`` (achieved = target pressures) [kPa], ``V`` (achieved) [mm^3] per
        ventricle; ``clamped``: samples where the activation was clamped at 0 (volume not matched there).
    u0, p0 : displacement dofs and pressures of the state at the first sample (for a restart checkpoint).
    """

    targets: CycleTargets
    t: np.ndarray
    alpha: dict
    p: dict
    V: dict
    clamped: dict
    iterations: np.ndarray
    u0: np.ndarray
    p0: dict
    seconds: float

    def table(self, source: str = "calibrated activation") -> ActivationTable:
        return ActivationTable(
            self.t.copy(), {c: np.maximum(a, 0.0) for c, a in self.alpha.items()}, self.targets.T, source
        )

    def residuals(self) -> dict:
        """Volume mismatch (only where alpha is clamped) per ventricle, absolute and relative to max |V_target|."""
        out = {}
        for c in self.alpha:
            dV = self.V[c] - self.targets.V[c]
            out[c] = {
                "max_volume_mismatch_ml": float(np.max(np.abs(dV)) * MM3_TO_ML),
                "max_relative_volume_mismatch": float(np.max(np.abs(dV)) / np.max(np.abs(self.targets.V[c]))),
                "max_relative_pressure_mismatch": float(
                    np.max(np.abs(self.p[c] - self.targets.p[c])) / np.max(np.abs(self.targets.p[c]))
                ),
                "clamped_samples": int(np.sum(self.clamped[c])),
                "alpha_max_kpa": float(np.max(self.alpha[c])),
            }
        return out


def invert_activation(
    heart,
    targets: CycleTargets,
    progress: Callable[[int, int], None] | None = None,
    passive_steps: int = 10,
    max_cuts: int = 6,
) -> ActivationFit:
    """Find alpha_c(t) at every target sample so that the 3D heart has the target pressures and volumes (SPEC 8).

    At each sample the target pressures are prescribed and ``alpha_LV``, ``alpha_RV`` are the Lagrange multipliers
    of the target volumes (bordered Newton). An activation that comes out negative is clamped at 0 and its
    ventricle pressure-controlled (the volume mismatch is recorded); a clamped ventricle whose passive volume
    exceeds the target (it needs contraction) is released. The march starts at ``targets.reference_index`` from a
    passive inflation to the target pressures there, runs to the end of the cycle and wraps around to the start
    (the targets are periodic). Between samples, a failed solve is retried with the targets interpolated in
    halved sub-steps.

    Parameters
    ----------
    heart : :class:`heartpatch.heart.HeartModel` built with ``active=True``.
    progress : called as ``progress(done, total)`` after each sample.
    """
    t0 = time.perf_counter()
    mech, solver = heart.mechanics, heart.solver
    cav = list(mech.cavities)
    missing = [c for c in cav if c not in targets.p]
    if missing:
        raise ConfigError(f"target traces lack {missing} (this heart has cavities {cav})")
    n = targets.t.size
    for c in cav:
        heart.alpha[c].value = 0.0
    k0 = int(targets.reference_index)
    inflate(mech, solver, {c: float(targets.p[c][k0]) for c in cav}, steps=passive_steps)

    clamped = {c: False for c in cav}

    def solve_at(p: dict, V: dict) -> int:
        its = 0
        for _ in range(4):
            free = [c for c in cav if not clamped[c]]
            for c in cav:
                if clamped[c]:
                    heart.alpha[c].value = 0.0
            mech.set_pressures(p)
            if free:
                W = np.array([V[c] for c in free])
                zero = np.zeros((len(free), len(free)))
                its += solver.solve(free, lambda a, W=W, zero=zero: (W, zero), multipliers=[f"alpha_{c}" for c in free])
            else:
                its += solver.solve()
            changed = False
            Vnow = mech.cavity_volumes()
            for c in cav:
                if not clamped[c] and heart.alpha[c].value < 0.0:
                    clamped[c], changed = True, True
                elif clamped[c] and Vnow[c] > V[c]:
                    clamped[c], changed = False, True
            if not changed:
                break
        return its

    alpha = {c: np.zeros(n) for c in cav}
    p_out = {c: np.zeros(n) for c in cav}
    V_out = {c: np.zeros(n) for c in cav}
    clamp_out = {c: np.zeros(n, dtype=bool) for c in cav}
    iterations = np.zeros(n, dtype=int)
    u0, p0 = None, None
    p_prev = {c: float(targets.p[c][k0]) for c in cav}
    V_prev = mech.cavity_volumes()
    order = list(range(k0, n)) + list(range(0, k0))
    for done, k in enumerate(order, start=1):
        p_k = {c: float(targets.p[c][k]) for c in cav}
        V_k = {c: float(targets.V[c][k]) for c in cav}

        now = {}  # the targets of the current sub-step, between the previous sample and this one

        def apply(s, p_a=dict(p_prev), V_a=dict(V_prev), p_b=p_k, V_b=V_k, now=now):
            now["p"] = {c: p_a[c] + s * (p_b[c] - p_a[c]) for c in cav}
            now["V"] = {c: V_a[c] + s * (V_b[c] - V_a[c]) for c in cav}

        what = f"activation inverse at t = {targets.t[k]:.4f} s"
        res = continuation(
            mech, solver, apply, lambda now=now: solve_at(now["p"], now["V"]), steps=1, max_cuts=max_cuts, what=what
        )
        iterations[k] = sum(res.iterations)
        V_now, p_now = mech.cavity_volumes(), mech.pressures()
        for c in cav:
            alpha[c][k] = float(heart.alpha[c].value)
            p_out[c][k] = p_now[c]
            V_out[c][k] = V_now[c]
            clamp_out[c][k] = clamped[c]
        if k == 0:
            u0, p0 = mech.u.x.array.copy(), mech.pressures()
        p_prev, V_prev = p_k, V_k
        if progress is not None:
            progress(done, n)
    return ActivationFit(
        targets, targets.t.copy(), alpha, p_out, V_out, clamp_out, iterations, u0, p0, time.perf_counter() - t0
    )


def trace_errors(t, p: dict, V: dict, targets: CycleTargets) -> dict:
    """Reproduction error of traces against targets (SPEC 8 check), per ventricle.

    ``pressure = max_t |p(t) - p*(t)| / max_t |p*|`` and ``volume = max_t |V(t) - V*(t)| / max_t |V*|``, the targets
    interpolated periodically at the times ``t`` [s] of the traces (solver units).
    """
    p_t, V_t = targets.at(t)
    out = {}
    for c in p:
        out[c] = {
            "pressure": float(np.max(np.abs(np.asarray(p[c]) - p_t[c])) / np.max(np.abs(targets.p[c]))),
            "volume": float(np.max(np.abs(np.asarray(V[c]) - V_t[c])) / np.max(np.abs(targets.V[c]))),
        }
    return out


def run_activation_calibration(
    cfg: CaseConfig,
    out: str | Path,
    targets_csv: str | Path | None = None,
    dt: float | None = None,
    check: bool = False,
    comm=MPI.COMM_WORLD,
    command: str = "",
) -> dict:
    """Invert the activation of ``cfg``'s heart for the targets (a data file, or the default 0D targets).

    Writes in ``out``: ``activation.csv`` (the alpha table), ``targets.csv``, ``inverse.csv`` (achieved traces,
    clamping), ``activation.png``, ``activation.json`` (residuals, provenance) and, for 0D targets,
    ``initial_state.npz`` (restart checkpoint of the calibrated periodic state) and ``healthy.toml`` (a case with the
    material, the adapted 0D initial pressures and the table). ``check=True`` runs one coupled cycle from the
    checkpoint and records how well it reproduces the targets.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    out = Path(out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    console = rank_console(comm)
    with console.status("building heart: mesh, fibers, material"):
        heart = build_heart(cfg, comm, active=True)
    mech = heart.mechanics
    V_ref = reference_volumes(mech)
    ndofs = mech.V.dofmap.index_map.size_global * mech.V.dofmap.index_map_bs
    console.print(
        f"[bold]activation calibration[/]: {cfg.geometry.kind} ({cfg.geometry.resolution}), {ndofs} dofs "
        f"(P{mech.degree})"
    )
    T = circulation_parameters(cfg).T
    if targets_csv is not None:
        targets = read_cycle_targets(targets_csv, T)
    else:
        with console.status("0D-only heart to periodic state, passive 3D inflation to its pressures at t_ed"):
            targets = zero_d_cycle_targets(cfg, heart, dt=dt)
    console.print(f"targets: {targets.source} ({targets.t.size} samples)")
    with Progress(
        TextColumn("[bold blue]inverse"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    ) as prog:
        task = prog.add_task("inverse", total=targets.t.size)
        fit = invert_activation(heart, targets, progress=lambda d, n: prog.update(task, completed=d))
    table = fit.table(source=f"calibrated ({out.name}): {targets.source}")
    res = fit.residuals()
    record = {
        "what": "activation calibration, SPEC 8",
        "command": command,
        "targets": {
            "source": targets.source,
            "samples": int(targets.t.size),
            "T_s": targets.T,
            "volume_shift_ml": None
            if targets.volume_shift is None
            else {c: v * MM3_TO_ML for c, v in targets.volume_shift.items()},
        },
        "material": {k: getattr(cfg.material, k) for k in ("linear_scale", "rv_scale", "exponential_scale")},
        "reference_volumes_ml": {c: v * MM3_TO_ML for c, v in V_ref.items()},
        "residuals": res,
        "newton_iterations": {"total": int(fit.iterations.sum()), "max_per_sample": int(fit.iterations.max())},
        "seconds": fit.seconds,
        "provenance": provenance(cfg, heart.geometry.mesh_hash, comm),
    }
    case_snippet = None
    if targets.states is not None:
        circ = coupled_initial_pressures(targets, V_ref)
        record["circulation_initial_pressures_kpa"] = circ
        write_initial_state(fit, heart, out / "initial_state.npz")
        case_snippet = {
            "name": "healthy_calibrated",
            "geometry": cfg.geometry.model_dump(mode="json", exclude_none=True),
            "numerics": {"degree": cfg.numerics.degree},
            "material": {k: getattr(cfg.material, k) for k in ("linear_scale", "rv_scale", "exponential_scale")},
            "circulation": {"parameters": {**cfg.circulation.parameters, **circ}},
            "activation": {"table": "activation.csv"},
        }
    if comm.rank == 0:
        table.write_csv(out / "activation.csv")
        targets.write_csv(out / "targets.csv")
        lines = ["t_s," + ",".join(f"alpha_{c}_kPa,p_{c}_mmHg,V_{c}_mL,V_{c}_target_mL,clamped_{c}" for c in fit.alpha)]
        for i, ti in enumerate(fit.t):
            vals = [f"{ti:.8g}"]
            for c in fit.alpha:
                vals += [
                    f"{fit.alpha[c][i]:.8g}",
                    f"{fit.p[c][i] * KPA_TO_MMHG:.8g}",
                    f"{fit.V[c][i] * MM3_TO_ML:.8g}",
                    f"{targets.V[c][i] * MM3_TO_ML:.8g}",
                    str(int(fit.clamped[c][i])),
                ]
            lines.append(",".join(vals))
        atomic_write_text(out / "inverse.csv", "\n".join(lines) + "\n")
        if case_snippet is not None:
            atomic_write_text(
                out / "healthy.toml",
                toml_dumps(
                    case_snippet,
                    header=(
                        "Healthy heart calibrated by `heartpatch calibrate activation` (SPEC 8): run it with\n"
                        "  heartpatch run healthy.toml            (from the unloaded heart; settles on the calibrated cycle)\n"
                        "  heartpatch run healthy.toml --restart initial_state.npz   (starts on the calibrated cycle)"
                    ),
                ),
            )
    coupled = None
    if check and case_snippet is not None:
        console.print("check: one coupled cycle from the calibrated state with the table")
        errors, coupled = check_coupled_reproduction(
            cfg, out / "activation.csv", out / "initial_state.npz", targets, out / "check", comm
        )
        metrics = RunDirectory(out / "check").read_metrics()["metrics"]
        record["coupled_check"] = {
            "errors": errors,
            "norm": "max_t |x - x*| / max_t |x*| per ventricle",
            "metrics": metrics,
        }
        console.print(f"coupled reproduction errors: {errors}")
    if comm.rank == 0:
        atomic_write_json(out / "activation.json", record)
        plot_activation_fit(fit, out / "activation.png", coupled)
    for c, r in res.items():
        console.print(
            f"{c}: alpha max {r['alpha_max_kpa']:.2f} kPa, clamped at {r['clamped_samples']} samples, "
            f"max volume mismatch {r['max_volume_mismatch_ml']:.3f} mL"
        )
    console.print(
        f"wrote {out}/activation.csv, activation.json, activation.png, targets.csv, inverse.csv"
        + (", initial_state.npz, healthy.toml" if case_snippet is not None else "")
    )
    return record


PHYSIOLOGICAL_RANGES = {
    "LV": {
        "p_peak_mmhg": (90.0, 140.0),
        "edp_mmhg": (3.0, 15.0),
        "edv_ml": (100.0, 250.0),
        "sv_ml": (50.0, 100.0),
        "ef": (0.25, 0.70),
    },
    "RV": {
        "p_peak_mmhg": (15.0, 35.0),
        "edp_mmhg": (0.0, 8.0),
        "edv_ml": (100.0, 250.0),
        "sv_ml": (50.0, 100.0),
        "ef": (0.25, 0.70),
    },
}
"""Adult resting ranges a healthy beat of the default (dilated post-MI) heart is checked against (see
:data:`PHYSIOLOGICAL_RANGES_SOURCE`)."""

PHYSIOLOGICAL_RANGES_SOURCE = (
    "textbook adult resting values (e.g. Klabunde, Cardiovascular Physiology Concepts: LV 120/8 mmHg, RV 25/4 mmHg, "
    "SV ~70 mL, EDV ~120 mL, EF > 0.55), widened for the study's dilated post-MI heart towards the paper's healthy "
    "row (Table 3: SV 66.8 mL, EF 0.31, peak 126 mmHg, hence EDV ~214 mL): EF from 0.25, EDV up to 250 mL, "
    "EDP up to 15 mmHg (LV) / 8 mmHg (RV)"
)


def physiology_check(traces: dict, metrics: dict) -> dict:
    """Compare a cycle's metrics (``cycle_metrics`` of a coupled run) and end-diastolic pressures with
    :data:`PHYSIOLOGICAL_RANGES`; also the closed loop's SV balance (|SV_RV - SV_LV| < 5 % of SV_LV)."""
    out = {"ranges": PHYSIOLOGICAL_RANGES, "source": PHYSIOLOGICAL_RANGES_SOURCE, "values": {}, "within": {}}
    t = np.asarray(traces["t"])
    for c, ranges in PHYSIOLOGICAL_RANGES.items():
        m = dict(metrics[c])
        m["edp_mmhg"] = float(np.interp(m["t_ed"], t, traces[f"p_{c}"]) * KPA_TO_MMHG)
        out["values"][c] = {k: m[k] for k in ranges}
        out["within"][c] = {k: bool(lo <= m[k] <= hi) for k, (lo, hi) in ranges.items()}
    sv = {c: metrics[c]["sv_ml"] for c in ("LV", "RV")}
    out["sv_balance"] = abs(sv["RV"] - sv["LV"]) / sv["LV"]
    out["all_within"] = bool(all(all(w.values()) for w in out["within"].values()) and out["sv_balance"] < 0.05)
    return out


def check_coupled_reproduction(
    cfg: CaseConfig, table: Path, checkpoint: Path, targets: CycleTargets, out: Path, comm=MPI.COMM_WORLD
) -> tuple[dict, dict]:
    """One coupled cycle (``run_case``) from ``checkpoint`` with the alpha ``table``; its errors against ``targets``
    (:func:`trace_errors`) and its traces."""
    overrides = {"activation.table": str(table), "heartbeat.max_cycles": 1, "heartbeat.min_cycles": 1}
    run_case(with_overrides(cfg, overrides, "coupled check"), out, comm=comm, restart=checkpoint)
    tr = RunDirectory(out).read_traces()
    errors = trace_errors(
        tr["t"], {c: tr[f"p_{c}"] for c in ("LV", "RV")}, {c: tr[f"V_{c}"] for c in ("LV", "RV")}, targets
    )
    return errors, tr
