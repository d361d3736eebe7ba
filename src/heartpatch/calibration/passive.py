"""The passive fit of the healthy heart to the Klotz EDPVR (SPEC 8).

The heart's passive law is fitted to the Klotz EDPVR (:mod:`heartpatch.calibration.klotz`) by quasi-static
inflation with three unknowns (SPEC 8): a linear multiplier per ventricle on every ``b_ab`` and ``a``
(``material.linear_scale`` in the LV and septum, ``material.rv_scale`` in the RV free wall - in
:func:`heartpatch.heart.build_heart` the RV wall carries ``rv_scale`` itself, not ``linear_scale * rv_scale``) and
one exponential multiplier on ``b1`` and ``b2`` shared by both (``material.exponential_scale``).

The fit uses the structure of the law. ``S_v`` and ``S_e`` are *linear* in the linear multipliers ``k_LV``,
``k_RV`` (only the volumetric ``S_p`` is not scaled), so the residual of the solid is linear in them and they can
be Lagrange multipliers of the end-diastolic volume constraints, exactly as the cavity pressures are in volume
control: with the ED pressures prescribed, one bordered Newton solve returns the ``k_LV``, ``k_RV`` that put both
ventricles through their ED points (the stiffness is the unknown conjugate to the ED volume). What remains is a
one-dimensional least-squares problem in ``ln k_e`` for the *shape* of the LV curve below ED, solved by a secant
Gauss-Newton iteration; each evaluation continues the converged ED state to the new ``k_e`` and deflates it
through a few pressures of the target curve. The first ED state comes from a volume-driven inflation with the
initial multipliers, rescaled by ``k <- k EDP / p`` (exact if the wall were incompressible and the ventricles
uncoupled).

The LV curve is compared with the target at pressures ``lambda_j EDP`` with the RV pressure ramped
proportionally (simultaneous filling), only above ``min(curve_fractions) * EDP``: the model's unloaded volume is
the mesh's (the paper's reference is the systolic frame), while Klotz's V_0 is an extrapolated zero-pressure
volume, so the low-pressure end of the curve cannot (and should not) be matched - as in Klotz-curve fits
generally, e.g. klotzID, which discards the lower third of the volume range.

The heart of the fit is :func:`heartpatch.heart.build_heart` with ``klotz_multipliers=True`` (the multipliers as
constants, ``k_LV``, ``k_RV`` registered with the solver): the same heart as the ordinary one with the fitted
``[material]`` values. Units: solver units inside (mm, s, kPa, mm^3); user-facing inputs and files in mL, mmHg.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI

from heartpatch.calibration.figures import plot_passive_fit
from heartpatch.calibration.klotz import DEFAULT_ED, EDPoint, klotz_v0_v30, klotz_volume
from heartpatch.calibration.store import toml_dumps
from heartpatch.config import CaseConfig
from heartpatch.errors import ConfigError, SolverError
from heartpatch.heart import HeartModel, build_heart
from heartpatch.inflation import continuation, inflate_to_volume, restore_state, save_state
from heartpatch.output import atomic_write_json, atomic_write_text, provenance
from heartpatch.progress import rank_console
from heartpatch.units import KPA_TO_MMHG, ML_TO_MM3, MM3_TO_ML, MMHG_TO_KPA


@dataclass(frozen=True)
class PassiveTargets:
    """What the passive fit matches (SPEC 8).

    Attributes
    ----------
    ed : dict
        ``{"LV": EDPoint, "RV": EDPoint}``: each ventricle's ED point (matched exactly).
    lv_edpvr : callable
        The LV target EDPVR, pressure [mmHg] -> volume [mL] (Klotz: :func:`klotz_volume`).
    description : str
        Where the curve comes from (for the records).
    """

    ed: dict
    lv_edpvr: Callable[[np.ndarray], np.ndarray]
    description: str

    @classmethod
    def klotz(cls, lv: EDPoint = DEFAULT_ED["LV"], rv: EDPoint | None = DEFAULT_ED["RV"]) -> PassiveTargets:
        """The Klotz EDPVR through the LV ED point, plus the RV ED point (omit it for an LV-only heart)."""
        ed = {"LV": lv} if rv is None else {"LV": lv, "RV": rv}

        def curve(p_mmhg):
            return klotz_volume(p_mmhg, lv.edv_ml, lv.edp_mmhg)

        V0, V30 = klotz_v0_v30(lv.edv_ml, lv.edp_mmhg)
        return cls(
            ed,
            curve,
            f"Klotz EDPVR through {lv.edv_ml} mL at {lv.edp_mmhg} mmHg (V0 = {V0:.2f} mL, V30 = {V30:.2f} mL)",
        )

    @classmethod
    def from_samples(cls, p_mmhg, V_ml, ed: dict, description: str = "sampled curve") -> PassiveTargets:
        """A target LV EDPVR given by samples (linear interpolation), with the ED points ``ed``."""
        p = np.asarray(p_mmhg, dtype=float)
        V = np.asarray(V_ml, dtype=float)
        order = np.argsort(p)
        return cls(ed, lambda q: np.interp(q, p[order], V[order]), description)

    def as_dict(self) -> dict:
        return {
            "ed": {c: dataclasses.asdict(e) for c, e in self.ed.items()},
            "lv_curve": self.description,
        }


@dataclass(frozen=True)
class PassiveParameters:
    """The three Klotz multipliers (SPEC 8) as ``[material]`` keys.

    ``linear_scale``: LV (and septum) multiplier of every b_ab and a; ``rv_scale``: the RV free wall's multiplier of
    the same (replaces, does not multiply, ``linear_scale`` there); ``exponential_scale``: multiplier of b1 and b2
    in both ventricles.
    """

    linear_scale: float
    rv_scale: float
    exponential_scale: float

    def material_overrides(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def of(cls, heart: HeartModel) -> PassiveParameters:
        """The current values of a heart's Klotz multipliers (:func:`klotz_scales`)."""
        k = klotz_scales(heart)
        return cls(float(k["LV"].value), float(k["RV"].value), float(k["exponential"].value))


def klotz_scales(heart: HeartModel) -> dict:
    """The Klotz multipliers of a heart built with ``build_heart(..., klotz_multipliers=True)``:
    ``{"LV": k_LV, "RV": k_RV, "exponential": k_e}`` (``dolfinx.fem.Constant``)."""
    if not heart.passive_scales:
        raise ConfigError("the passive fit needs the heart built with build_heart(..., klotz_multipliers=True)")
    return heart.passive_scales


def reference_volumes(mech) -> dict[str, float]:
    """Cavity volumes of the unloaded reference configuration u = 0 (mm^3); the current state is kept."""
    u = mech.u.x.array.copy()
    mech.u.x.array[:] = 0.0
    mech.u.x.scatter_forward()
    V = mech.cavity_volumes()
    mech.u.x.array[:] = u
    mech.u.x.scatter_forward()
    return V


@dataclass(frozen=True)
class PassiveFitOptions:
    """Settings of :func:`fit_passive`.

    Attributes
    ----------
    curve_fractions : fractions of the ED pressures at which the LV curve is compared with the target.
    output_fractions : fractions of the ED pressures at which the fitted curves are reported.
    ramp_steps : increments of the first (volume-driven) inflation to the ED volumes.
    xtol : convergence of the secant iteration: |step in ln k_e| below this.
    max_evaluations : budget of curve evaluations (one continuation + deflation each).
    first_step, max_step : first and largest steps in ln k_e.
    max_substep : largest change of ln k_e per continuation solve at ED.
    """

    curve_fractions: tuple[float, ...] = (0.25, 0.375, 0.5, 0.625, 0.75, 0.875)
    output_fractions: tuple[float, ...] = tuple(np.round(np.linspace(0.0, 1.0, 11), 6))
    ramp_steps: int = 10
    xtol: float = 2e-3
    max_evaluations: int = 10
    first_step: float = 0.3
    max_step: float = 0.7
    max_substep: float = 0.35

    def __post_init__(self):
        if not self.curve_fractions or any(not 0 < f < 1 for f in self.curve_fractions):
            raise ConfigError(f"curve fractions must lie in (0, 1) (got {self.curve_fractions})")
        if self.max_evaluations < 2:
            raise ConfigError("the passive fit needs at least 2 curve evaluations (max_evaluations >= 2)")


@dataclass
class PassiveFit:
    """Result of :func:`fit_passive` (solver units unless a name says otherwise).

    Attributes
    ----------
    parameters : the fitted multipliers.
    curve : fitted PV curves from the unloaded state to ED: ``fraction``, ``p_<c>`` [kPa], ``V_<c>`` [mm^3].
    curve_points : the comparison at ``curve_fractions``: ``p_LV`` [kPa], ``V_model``, ``V_target`` [mm^3].
    ed_residual : ``V - EDV`` per ventricle at the ED pressures [mm^3].
    history : one entry per curve evaluation (multipliers and the curve's RMS mismatch in mL).
    converged : whether the secant step fell below ``xtol`` within the budget.
    """

    parameters: PassiveParameters
    targets: PassiveTargets
    curve: dict
    curve_points: dict
    ed_residual: dict
    history: list
    converged: bool
    solves: int
    seconds: float

    def residuals(self) -> dict:
        d = (self.curve_points["V_model"] - self.curve_points["V_target"]) * MM3_TO_ML
        return {
            "ed_volume_mismatch_ml": {c: v * MM3_TO_ML for c, v in self.ed_residual.items()},
            "lv_curve_rms_ml": float(np.sqrt(np.mean(d**2))),
            "lv_curve_max_ml": float(np.max(np.abs(d))),
            "lv_curve_points": [
                {"p_mmhg": p * KPA_TO_MMHG, "V_model_ml": vm * MM3_TO_ML, "V_target_ml": vt * MM3_TO_ML}
                for p, vm, vt in zip(
                    self.curve_points["p_LV"], self.curve_points["V_model"], self.curve_points["V_target"], strict=True
                )
            ],
        }


class _EDState:
    """The heart held at its end-diastolic point during the fit, and the operations the fit needs (SPEC 8).

    At ED the pressures are prescribed and ``k_LV``, ``k_RV`` are the Lagrange multipliers of the ED volumes; the
    converged ED state is kept and every deflation starts from it.
    """

    def __init__(self, heart: HeartModel, EDP: dict, EDV: dict, max_substep: float):
        self.heart, self.EDP, self.EDV = heart, EDP, EDV
        self.mech, self.solver = heart.mechanics, heart.solver
        self.cav = list(self.mech.cavities)
        self.k = klotz_scales(heart)
        self.max_substep = max_substep
        self.saved = None

    def _solve_ed(self) -> int:
        W = np.array([self.EDV[c] for c in self.cav])
        zero = np.zeros((len(self.cav), len(self.cav)))
        return self.solver.solve(self.cav, lambda k: (W, zero), multipliers=[f"k_{c}" for c in self.cav])

    def _check_positive(self) -> None:
        bad = {c: float(self.k[c].value) for c in self.cav if self.k[c].value <= 0}
        if bad:
            k_e = float(self.k["exponential"].value)
            raise SolverError(
                f"the ED targets need a non-positive linear stiffness {bad} at k_e = {k_e:.4g}: "
                "the targets do not fit this heart"
            )

    def reach(self, p_start: dict) -> None:
        """From a state at the ED volumes with pressures ``p_start``, continue the pressures to EDP (k multipliers)."""

        def apply(s):
            self.mech.set_pressures({c: p_start[c] + s * (self.EDP[c] - p_start[c]) for c in self.cav})

        continuation(
            self.mech, self.solver, apply, self._solve_ed, steps=1, what="the ED solve for the linear multipliers"
        )
        self._check_positive()
        self.saved = save_state(self.mech)

    def move_exponential(self, x_new: float) -> None:
        """Continue the ED state to ``k_e = exp(x_new)`` (ED points held, k_LV and k_RV follow)."""
        x_old = math.log(float(self.k["exponential"].value))
        if abs(x_new - x_old) < 1e-14:
            return
        n = max(1, math.ceil(abs(x_new - x_old) / self.max_substep))

        def apply(s):
            self.k["exponential"].value = math.exp(x_old + s * (x_new - x_old))
            self.mech.set_pressures(self.EDP)
            self.solver.invalidate_jacobian()

        continuation(
            self.mech, self.solver, apply, self._solve_ed, steps=n, what=f"the ED solve at k_e = {math.exp(x_new):.4g}"
        )
        self._check_positive()
        self.saved = save_state(self.mech)

    def deflate(self, fractions) -> dict[str, np.ndarray]:
        """Cavity volumes at the pressures ``f * EDP`` (fractions descending), by pressure-controlled deflation of
        the ED state with the multipliers fixed; the ED state is restored afterwards."""
        mech, cav = self.mech, self.cav
        out = {c: [] for c in cav}
        for f in fractions:
            p_from, p_to = mech.pressures(), {c: f * self.EDP[c] for c in cav}

            def apply(s, p_from=p_from, p_to=p_to):
                mech.set_pressures({c: p_from[c] + s * (p_to[c] - p_from[c]) for c in cav})

            continuation(mech, self.solver, apply, self.solver.solve, steps=1, what=f"deflation to {f:.3g} x EDP")
            V = mech.cavity_volumes()
            for c in cav:
                out[c].append(V[c])
        restore_state(mech, self.solver, self.saved)
        return {c: np.asarray(v) for c, v in out.items()}


def fit_passive(
    heart: HeartModel,
    targets: PassiveTargets,
    options: PassiveFitOptions = PassiveFitOptions(),
    progress: Callable[[str], None] | None = None,
) -> PassiveFit:
    """Fit ``k_LV``, ``k_RV``, ``k_e`` to the targets by quasi-static inflation (SPEC 8; module docstring).

    1. Volume-driven inflation to the ED volumes with the current multipliers, then ``k <- k EDP / p`` and one ED
       solve with the pressures at EDP and ``k_LV``, ``k_RV`` as the multipliers of the ED volumes.
    2. Secant Gauss-Newton in ``x = ln k_e`` on ``r_j = (V_LV(lambda_j EDP) - V_target(lambda_j EDP)) / EDV_LV``;
       each evaluation continues the ED state to the new ``k_e`` (ED points held) and deflates it.
    3. The fitted curves from ED down to the unloaded state.

    ``heart`` is built with ``build_heart(case, active=False, klotz_multipliers=True)``. It starts from its current
    multipliers (the case's ``[material]``) in the unloaded state; on return it holds the fitted multipliers and
    the ED state.

    Raises
    ------
    ConfigError
        A target volume at or below the unloaded cavity volume, or a missing ED point for a cavity.
    SolverError
        A solve failed even after step cuts, or the targets need a non-positive linear stiffness.
    """
    t0 = time.perf_counter()
    mech, solver = heart.mechanics, heart.solver
    k = klotz_scales(heart)
    solves0 = solver.stats.solves
    cav = list(mech.cavities)
    say = progress or (lambda msg: None)
    missing = [c for c in cav if c not in targets.ed]
    if missing:
        raise ConfigError(f"passive targets need an ED point for {missing} (cavities of this heart: {cav})")
    V_ref = reference_volumes(mech)
    EDP = {c: targets.ed[c].edp_mmhg * MMHG_TO_KPA for c in cav}
    EDV = {c: targets.ed[c].edv_ml * ML_TO_MM3 for c in cav}
    for c in cav:
        if EDV[c] <= V_ref[c]:
            raise ConfigError(
                f"target EDV of the {c} ({targets.ed[c].edv_ml} mL) must exceed its unloaded volume "
                f"({V_ref[c] * MM3_TO_ML:.1f} mL)"
            )

    # 1. first ED state: inflate to the ED volumes, rescale the linear multipliers (S_v, S_e are linear in k) ----
    say(f"volume-driven inflation to {', '.join(f'{c} {EDV[c] * MM3_TO_ML:.1f} mL' for c in cav)}")
    mech.set_pressures({c: 0.0 for c in cav})
    res = inflate_to_volume(mech, solver, EDV, steps=options.ramp_steps)
    p_A = {c: res.pressure[c][-1] for c in cav}
    for c in cav:
        if p_A[c] <= 0:
            raise SolverError(f"inflating the {c} to its target volume gave a non-positive pressure {p_A[c]} kPa")
        k[c].value = float(k[c].value) * EDP[c] / p_A[c]
    solver.invalidate_jacobian()
    ed = _EDState(heart, EDP, EDV, options.max_substep)
    ed.reach(p_A)

    # 2. secant Gauss-Newton in x = ln k_e on the LV curve below ED ---------------------------------------------
    lam = np.sort(np.asarray(options.curve_fractions, dtype=float))[::-1]
    p_curve = lam * EDP["LV"]
    V_goal = np.asarray(targets.lv_edpvr(p_curve * KPA_TO_MMHG), dtype=float) * ML_TO_MM3
    history = []
    latest = {}

    def evaluate(x: float) -> np.ndarray:
        ed.move_exponential(x)
        V_model = ed.deflate(lam)["LV"]
        prm = PassiveParameters.of(heart)
        rms = float(np.sqrt(np.mean(((V_model - V_goal) * MM3_TO_ML) ** 2)))
        history.append({**prm.material_overrides(), "lv_curve_rms_ml": rms})
        say(
            f"k_e = {prm.exponential_scale:.4f}  k_LV = {prm.linear_scale:.4f}  k_RV = {prm.rv_scale:.4f}  "
            f"LV curve RMS {rms:.3f} mL"
        )
        latest["V_model"] = V_model
        return (V_model - V_goal) / EDV["LV"]

    x = math.log(float(k["exponential"].value))
    r = evaluate(x)
    # a larger k_e with the ED points held puts more volume at low pressure: step up if the model is below target
    x_prev, r_prev = x, r
    x = x + (options.first_step if np.mean(r) < 0 else -options.first_step)
    r = evaluate(x)
    converged = False
    while True:
        J = (r - r_prev) / (x - x_prev)
        JJ = float(J @ J)
        dx = float(np.clip(-(J @ r) / JJ, -options.max_step, options.max_step)) if JJ > 1e-30 else 0.0
        if abs(dx) < options.xtol:
            converged = JJ > 1e-30
            break
        if len(history) >= options.max_evaluations:
            break
        x_prev, r_prev = x, r
        x = x + dx
        r = evaluate(x)

    # 3. the fitted curves, from ED down to the unloaded state -------------------------------------------------
    say("fitted curves")
    fr = np.sort(np.unique(np.append(np.asarray(options.output_fractions, dtype=float), 1.0)))[::-1]
    V_ed = mech.cavity_volumes()
    below = ed.deflate([f for f in fr if f < 1.0])
    curve = {"fraction": fr[::-1]}
    for c in cav:
        curve[f"p_{c}"] = fr[::-1] * EDP[c]
        curve[f"V_{c}"] = np.append(V_ed[c], below[c])[::-1]
    return PassiveFit(
        parameters=PassiveParameters.of(heart),
        targets=targets,
        curve=curve,
        curve_points={"p_LV": p_curve[::-1], "V_model": latest["V_model"][::-1], "V_target": V_goal[::-1]},
        ed_residual={c: V_ed[c] - EDV[c] for c in cav},
        history=history,
        converged=converged,
        solves=solver.stats.solves - solves0,
        seconds=time.perf_counter() - t0,
    )


def run_passive_calibration(
    cfg: CaseConfig,
    targets: PassiveTargets,
    out: str | Path,
    options: PassiveFitOptions = PassiveFitOptions(),
    comm=MPI.COMM_WORLD,
    command: str = "",
) -> dict:
    """Fit the Klotz multipliers of ``cfg``'s heart; write ``material.toml``, ``passive.json``, ``klotz_fit.csv``
    and ``klotz_fit.png`` in ``out``; return the JSON record."""
    out = Path(out)
    console = rank_console(comm)
    with console.status("building heart: mesh, fibers, material"):
        # the healthy heart of the case: the fit ignores its [infarct] and [patch]
        healthy = cfg.model_copy(update={"infarct": None, "patch": None})
        heart = build_heart(healthy, comm, active=False, klotz_multipliers=True)
    mech = heart.mechanics
    targets = dataclasses.replace(targets, ed={c: e for c, e in targets.ed.items() if c in mech.cavities})
    ndofs = mech.V.dofmap.index_map.size_global * mech.V.dofmap.index_map_bs
    console.print(
        f"[bold]passive calibration[/]: {cfg.geometry.kind} ({cfg.geometry.resolution}), {ndofs} dofs "
        f"(P{mech.degree}); target: {targets.description}"
    )
    with console.status("fitting") as status:

        def say(msg):
            console.print(f"  {msg}")
            status.update(msg)

        fit = fit_passive(heart, targets, options, progress=say)
    res = fit.residuals()
    record = {
        "what": "passive (Klotz) calibration, SPEC 8",
        "command": command,
        "material": fit.parameters.material_overrides(),
        "targets": targets.as_dict(),
        "residuals": res,
        "converged": fit.converged,
        "history": fit.history,
        "solves": fit.solves,
        "seconds": fit.seconds,
        "reference_volumes_ml": {c: v * MM3_TO_ML for c, v in reference_volumes(heart.mechanics).items()},
        "provenance": provenance(cfg, heart.geometry.mesh_hash, comm),
    }
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(
            out / "material.toml",
            toml_dumps(
                {"material": fit.parameters.material_overrides()},
                header=f"Klotz calibration (SPEC 8) of the {cfg.geometry.kind} heart ({cfg.geometry.resolution}, "
                f"P{cfg.numerics.degree})\n{targets.description}; see passive.json",
            ),
        )
        atomic_write_json(out / "passive.json", record)
        cols = list(fit.curve)
        lines = [
            "fraction,"
            + ",".join(f"{k}_{'mmHg' if k.startswith('p_') else 'mL'}" for k in cols[1:])
            + ",V_LV_target_mL"
        ]
        target_V = fit.targets.lv_edpvr(fit.curve["p_LV"] * KPA_TO_MMHG)
        for i in range(fit.curve["fraction"].size):
            vals = [fit.curve["fraction"][i]] + [
                fit.curve[k][i] * (KPA_TO_MMHG if k.startswith("p_") else MM3_TO_ML) for k in cols[1:]
            ]
            lines.append(",".join(f"{v:.8g}" for v in vals + [target_V[i]]))
        atomic_write_text(out / "klotz_fit.csv", "\n".join(lines) + "\n")
        plot_passive_fit(fit, out / "klotz_fit.png")
    # every rank returns once the files exist: `calibrate paper` reads passive.json next on every rank (without
    # this barrier rank 1 read it before rank 0 had written it and left rank 0 waiting in the next collective)
    comm.Barrier()
    prm = fit.parameters
    console.print(
        f"linear_scale = {prm.linear_scale:.5g}, rv_scale = {prm.rv_scale:.5g}, exponential_scale = "
        f"{prm.exponential_scale:.5g}; LV curve RMS {res['lv_curve_rms_ml']:.2f} mL "
        f"(max {res['lv_curve_max_ml']:.2f} mL); {fit.solves} solves, {fit.seconds:.0f} s"
    )
    console.print(f"wrote {out}/material.toml, passive.json, klotz_fit.csv, klotz_fit.png")
    return record
