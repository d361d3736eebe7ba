"""Calibration of the healthy heart (SPEC 8): passive Klotz fit and activation inverse.

Passive (Klotz et al. 2006)
---------------------------
From one measured end-diastolic point (EDV_m, EDP_m) the Klotz end-diastolic pressure-volume relationship
(EDPVR) is

.. math::

    V_0 = V_m (0.6 - 0.006 P_m),\\qquad V_{30} = V_0 + \\frac{V_m - V_0}{(P_m / A_n)^{1/B_n}},\\qquad
    P(V) = A_n \\Big(\\frac{V - V_0}{V_{30} - V_0}\\Big)^{B_n}

with A_n = 27.78 mmHg, B_n = 2.76 (P in mmHg, V in mL). The heart's passive law is fitted to it by
quasi-static inflation with three unknowns (SPEC 8): a linear multiplier per ventricle on every ``b_ab`` and ``a``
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

Active
------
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
import dataclasses
import datetime as _dt
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import heartpatch  # noqa: F401
import dolfinx.fem as fem
import ufl
from mpi4py import MPI

from heartpatch.activation import ActivationTable
from heartpatch.config import CaseConfig
from heartpatch.errors import ConfigError, SolverError
from heartpatch.output import save_figure
from heartpatch.units import KPA_TO_MMHG, ML_TO_MM3, MM3_TO_ML, MMHG_TO_KPA

# ==============================================================================================================
# Klotz EDPVR (SPEC 8)
# ==============================================================================================================
KLOTZ_A_N = 27.78
"""Klotz et al. 2006 normalised-curve coefficient A_n [mmHg]."""
KLOTZ_B_N = 2.76
"""Klotz et al. 2006 normalised-curve exponent B_n [-]."""


def klotz_v0_v30(EDV_m: float, EDP_m: float) -> tuple[float, float]:
    """Klotz's V_0 and V_30 [mL] from one end-diastolic point (SPEC 8).

    ``V0 = V_m (0.6 - 0.006 P_m)``, ``V30 = V0 + (V_m - V0) / (P_m / A_n)^(1/B_n)``.

    Parameters
    ----------
    EDV_m : float
        Measured end-diastolic volume [mL].
    EDP_m : float
        Measured end-diastolic pressure [mmHg], > 0.
    """
    if not (EDV_m > 0 and EDP_m > 0):
        raise ConfigError(f"Klotz EDPVR needs EDV > 0 mL and EDP > 0 mmHg (got {EDV_m}, {EDP_m})")
    V0 = EDV_m * (0.6 - 0.006 * EDP_m)
    if V0 <= 0:
        raise ConfigError(f"Klotz EDPVR: EDP = {EDP_m} mmHg gives V0 <= 0 (needs EDP < 100 mmHg)")
    V30 = V0 + (EDV_m - V0) / (EDP_m / KLOTZ_A_N) ** (1.0 / KLOTZ_B_N)
    return V0, V30


def klotz_curve(V, EDV_m: float, EDP_m: float):
    """Klotz EDPVR ``P(V) = A_n ((V - V0) / (V30 - V0))^B_n`` [mmHg] for volumes ``V`` [mL] (SPEC 8).

    ``P(V_m) = P_m`` exactly and ``P(V30) = A_n`` (Klotz named V30 after 30 mmHg; the normalised fit gives
    27.78 mmHg there). Below V0 the pressure is 0.
    """
    V0, V30 = klotz_v0_v30(EDV_m, EDP_m)
    x = np.clip((np.asarray(V, dtype=float) - V0) / (V30 - V0), 0.0, None)
    return KLOTZ_A_N * x**KLOTZ_B_N


def klotz_volume(P, EDV_m: float, EDP_m: float):
    """Inverse of :func:`klotz_curve`: ``V(P) = V0 + (V30 - V0) (P / A_n)^(1/B_n)`` [mL] for ``P`` [mmHg] >= 0."""
    V0, V30 = klotz_v0_v30(EDV_m, EDP_m)
    P = np.clip(np.asarray(P, dtype=float), 0.0, None)
    return V0 + (V30 - V0) * (P / KLOTZ_A_N) ** (1.0 / KLOTZ_B_N)


# ==============================================================================================================
# Passive targets and parameters
# ==============================================================================================================
@dataclass(frozen=True)
class EDPoint:
    """An end-diastolic point: volume ``edv_ml`` [mL] at pressure ``edp_mmhg`` [mmHg]."""

    edv_ml: float
    edp_mmhg: float

    def __post_init__(self):
        if not (self.edv_ml > 0 and self.edp_mmhg > 0):
            raise ConfigError(f"an end-diastolic point needs EDV > 0 mL and EDP > 0 mmHg (got {self})")


DEFAULT_ED = {"LV": EDPoint(200.0, 12.0), "RV": EDPoint(160.0, 5.0)}
"""Default ED targets of the default (dilated post-MI) heart.

LV: 200 mL at 12 mmHg - a dilated LV (the paper's healthy row, SV 66.8 mL at EF 0.31, implies EDV = 214 mL) with a
mildly raised filling pressure, as after an infarct. RV: 160 mL at 5 mmHg - a normal adult RV (MRI reference
volumes of adult men are ~150-190 mL; normal RV end-diastolic pressure 2-8 mmHg), since the study's infarct is in
the LV. The geometry's unloaded cavities (133 / 119 mL on the coarse mesh) lie below both.
"""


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
        return cls(ed, curve, f"Klotz EDPVR through {lv.edv_ml} mL at {lv.edp_mmhg} mmHg (V0 = {V0:.2f} mL, "
                              f"V30 = {V30:.2f} mL)")  # fmt: skip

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


# ==============================================================================================================
# The heart with its passive multipliers as constants
# ==============================================================================================================
@dataclass
class ScalableHeart:
    """The passive heart of a case whose Klotz multipliers are ``dolfinx.fem.Constant``.

    Same geometry, fibers, law and composition of the multipliers as :func:`heartpatch.heart.build_heart`
    (``linear = k_LV (1 - chi_RV) + k_RV chi_RV`` on every b_ab and a, ``k_e`` on b1 and b2), so a fitted
    :class:`PassiveParameters` gives the same heart there. ``k_LV``, ``k_RV`` are registered as multipliers
    ``"k_LV"``, ``"k_RV"`` of the bordered Newton solver (the residual is linear in them).
    """

    case: CaseConfig
    geometry: object
    microstructure: object
    mechanics: object
    solver: object
    linear: dict
    exponential: fem.Constant

    @property
    def cavities(self) -> list[str]:
        return list(self.mechanics.cavities)

    def parameters(self) -> PassiveParameters:
        rv = float(self.linear["RV"].value) if "RV" in self.linear else self.case.material.rv_scale
        return PassiveParameters(float(self.linear["LV"].value), rv, float(self.exponential.value))

    def set_parameters(self, params: PassiveParameters) -> None:
        self.linear["LV"].value = params.linear_scale
        if "RV" in self.linear:
            self.linear["RV"].value = params.rv_scale
        self.exponential.value = params.exponential_scale
        self.solver.invalidate_jacobian()


def build_scalable_heart(case: CaseConfig, comm=MPI.COMM_WORLD, geometry=None, microstructure=None,
                         cache_dir=None) -> ScalableHeart:  # fmt: skip
    """Build the passive heart of ``case`` with the Klotz multipliers as constants (see :class:`ScalableHeart`)."""
    from heartpatch import constitutive
    from heartpatch.heart import build_geometry, build_microstructure, passive_law, rv_indicator
    from heartpatch.mechanics import CardiacMechanics
    from heartpatch.solver import BorderedNewton, NewtonOptions

    mat = case.material
    if mat.law != "nordsletten2021":
        raise ConfigError(f"the Klotz calibration fits the paper's law: material.law must be 'nordsletten2021' "
                          f"(got '{mat.law}')")  # fmt: skip
    geo = geometry if geometry is not None else build_geometry(case.geometry, comm, cache_dir=cache_dir)
    ms = microstructure if microstructure is not None else build_microstructure(
        geo, case.fibers, case.numerics.quadrature_degree)  # fmt: skip
    mesh = geo.mesh
    chi_rv = rv_indicator(geo, ms)
    k = {"LV": fem.Constant(mesh, float(mat.linear_scale)), "RV": fem.Constant(mesh, float(mat.rv_scale))}
    k_e = fem.Constant(mesh, float(mat.exponential_scale))
    region = {"LV": 1.0 - chi_rv, "RV": chi_rv}
    unit = passive_law(mat.model_copy(update={"exponential_scale": 1.0}), 1.0)  # Table-2 values, unscaled

    def law(linear):
        return unit.scaled(linear=linear, exponential=k_e)

    material = constitutive.Myocardium(passive=law(k["LV"] * region["LV"] + k["RV"] * region["RV"]))
    e_f, e_s, e_n = ms.e_f, ms.e_s, ms.e_n
    num = case.numerics
    mech = CardiacMechanics(geo, lambda F: material.S(F, e_f, e_s, e_n), degree=num.degree,
                            quadrature_degree=num.quadrature_degree)  # fmt: skip
    linear = {}
    for c in mech.cavities:
        # dR/dk_c: the S_v + S_e of the region of ventricle c at unit multiplier (S_p is not scaled)
        part = law(region[c])
        S_c = part.S_v(mech.F, e_f, e_s, e_n) + part.S_e(mech.F)
        mech.add_multiplier(f"k_{c}", k[c], ufl.inner(mech.F * S_c, ufl.grad(mech.v)) * mech.dx)
        linear[c] = k[c]
    options = NewtonOptions(rtol=num.rtol, atol=num.atol, max_iterations=num.max_iterations,
                            reuse_jacobian=num.reuse_jacobian, linear_solver=num.linear_solver)  # fmt: skip
    return ScalableHeart(case, geo, ms, mech, BorderedNewton(mech, options), linear, k_e)


# ==============================================================================================================
# Continuation with step halving (shared by the passive fit and the activation inverse)
# ==============================================================================================================
def _save_state(mech) -> tuple[np.ndarray, dict]:
    return mech.u.x.array.copy(), {m: float(c.value) for m, c in mech.multiplier.items()}


def _restore_state(mech, solver, state) -> None:
    u, values = state
    mech.u.x.array[:] = u
    mech.u.x.scatter_forward()
    for m, v in values.items():
        mech.multiplier[m].value = v
    solver.invalidate_jacobian()


def _continuation(mech, solver, apply: Callable[[float], None], solve: Callable[[], int], steps: int = 1,
                  max_cuts: int = 6, what: str = "continuation") -> int:  # fmt: skip
    """Go from the current converged state (s = 0) to s = 1 in ``steps`` increments of the load parameter s.

    ``apply(s)`` sets the loads / targets of s, ``solve()`` runs Newton and returns its iterations. A failed
    increment (Newton failure or an inverted element) is retried from the last converged state with half the
    increment, at most ``max_cuts`` times in a row. Returns the total Newton iterations.
    """
    good = _save_state(mech)
    s, ds, cuts, total = 0.0, 1.0 / steps, 0, 0
    while s < 1.0 - 1e-12:
        trial = min(1.0, s + ds)
        apply(trial)
        try:
            total += solve()
            if mech.min_jacobian() <= 0.0:
                raise SolverError("an element inverted (det F <= 0)")
        except SolverError as exc:
            _restore_state(mech, solver, good)
            cuts += 1
            if cuts > max_cuts:
                raise SolverError(f"{what} failed at s = {trial:.4g} after {max_cuts} step cuts: {exc}") from exc
            ds *= 0.5
            continue
        s, cuts = trial, 0
        good = _save_state(mech)
        ds = min(1.0 / steps, 2.0 * ds)
    return total


def reference_volumes(mech) -> dict[str, float]:
    """Cavity volumes of the unloaded reference configuration u = 0 (mm^3); the current state is kept."""
    u = mech.u.x.array.copy()
    mech.u.x.array[:] = 0.0
    mech.u.x.scatter_forward()
    V = mech.cavity_volumes()
    mech.u.x.array[:] = u
    mech.u.x.scatter_forward()
    return V


# ==============================================================================================================
# Passive fit
# ==============================================================================================================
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
                for p, vm, vt in zip(self.curve_points["p_LV"], self.curve_points["V_model"],
                                     self.curve_points["V_target"], strict=True)  # fmt: skip
            ],
        }


class _EDState:
    """The heart held at its end-diastolic point during the fit, and the operations the fit needs (SPEC 8).

    At ED the pressures are prescribed and ``k_LV``, ``k_RV`` are the Lagrange multipliers of the ED volumes; the
    converged ED state is kept and every deflation starts from it.
    """

    def __init__(self, heart: ScalableHeart, EDP: dict, EDV: dict, max_substep: float):
        self.heart, self.EDP, self.EDV = heart, EDP, EDV
        self.mech, self.solver = heart.mechanics, heart.solver
        self.cav = heart.cavities
        self.max_substep = max_substep
        self.saved = None

    def _solve_ed(self) -> int:
        W = np.array([self.EDV[c] for c in self.cav])
        zero = np.zeros((len(self.cav), len(self.cav)))
        return self.solver.solve(self.cav, lambda k: (W, zero), multipliers=[f"k_{c}" for c in self.cav])

    def _check_positive(self) -> None:
        bad = {c: float(self.heart.linear[c].value) for c in self.cav if self.heart.linear[c].value <= 0}
        if bad:
            k_e = float(self.heart.exponential.value)
            raise SolverError(f"the ED targets need a non-positive linear stiffness {bad} at k_e = {k_e:.4g}: "
                              "the targets do not fit this heart")

    def reach(self, p_start: dict) -> None:
        """From a state at the ED volumes with pressures ``p_start``, continue the pressures to EDP (k multipliers)."""
        def apply(s):
            self.mech.set_pressures({c: p_start[c] + s * (self.EDP[c] - p_start[c]) for c in self.cav})

        _continuation(self.mech, self.solver, apply, self._solve_ed, what="the ED solve for the linear multipliers")
        self._check_positive()
        self.saved = _save_state(self.mech)

    def move_exponential(self, x_new: float) -> None:
        """Continue the ED state to ``k_e = exp(x_new)`` (ED points held, k_LV and k_RV follow)."""
        x_old = math.log(float(self.heart.exponential.value))
        if abs(x_new - x_old) < 1e-14:
            return
        n = max(1, math.ceil(abs(x_new - x_old) / self.max_substep))

        def apply(s):
            self.heart.exponential.value = math.exp(x_old + s * (x_new - x_old))
            self.mech.set_pressures(self.EDP)
            self.solver.invalidate_jacobian()

        _continuation(self.mech, self.solver, apply, self._solve_ed, steps=n,
                      what=f"the ED solve at k_e = {math.exp(x_new):.4g}")  # fmt: skip
        self._check_positive()
        self.saved = _save_state(self.mech)

    def deflate(self, fractions) -> dict[str, np.ndarray]:
        """Cavity volumes at the pressures ``f * EDP`` (fractions descending), by pressure-controlled deflation of
        the ED state with the multipliers fixed; the ED state is restored afterwards."""
        mech, cav = self.mech, self.cav
        out = {c: [] for c in cav}
        for f in fractions:
            p_from, p_to = mech.pressures(), {c: f * self.EDP[c] for c in cav}

            def apply(s, p_from=p_from, p_to=p_to):
                mech.set_pressures({c: p_from[c] + s * (p_to[c] - p_from[c]) for c in cav})

            _continuation(mech, self.solver, apply, self.solver.solve, what=f"deflation to {f:.3g} x EDP")
            V = mech.cavity_volumes()
            for c in cav:
                out[c].append(V[c])
        _restore_state(mech, self.solver, self.saved)
        return {c: np.asarray(v) for c, v in out.items()}


def fit_passive(heart: ScalableHeart, targets: PassiveTargets, options: PassiveFitOptions = PassiveFitOptions(),
                progress: Callable[[str], None] | None = None) -> PassiveFit:  # fmt: skip
    """Fit ``k_LV``, ``k_RV``, ``k_e`` to the targets by quasi-static inflation (SPEC 8; module docstring).

    1. Volume-driven inflation to the ED volumes with the current multipliers, then ``k <- k EDP / p`` and one ED
       solve with the pressures at EDP and ``k_LV``, ``k_RV`` as the multipliers of the ED volumes.
    2. Secant Gauss-Newton in ``x = ln k_e`` on ``r_j = (V_LV(lambda_j EDP) - V_target(lambda_j EDP)) / EDV_LV``;
       each evaluation continues the ED state to the new ``k_e`` (ED points held) and deflates it.
    3. The fitted curves from ED down to the unloaded state.

    The heart starts from its current multipliers (the case's ``[material]``) in the unloaded state; on return it
    holds the fitted multipliers and the ED state.

    Raises
    ------
    ConfigError
        A target volume at or below the unloaded cavity volume, or a missing ED point for a cavity.
    SolverError
        A solve failed even after step cuts, or the targets need a non-positive linear stiffness.
    """
    from heartpatch.inflation import inflate_to_volume

    t0 = time.perf_counter()
    mech, solver = heart.mechanics, heart.solver
    solves0 = solver.stats.solves
    cav = heart.cavities
    say = progress or (lambda msg: None)
    missing = [c for c in cav if c not in targets.ed]
    if missing:
        raise ConfigError(f"passive targets need an ED point for {missing} (cavities of this heart: {cav})")
    V_ref = reference_volumes(mech)
    EDP = {c: targets.ed[c].edp_mmhg * MMHG_TO_KPA for c in cav}
    EDV = {c: targets.ed[c].edv_ml * ML_TO_MM3 for c in cav}
    for c in cav:
        if EDV[c] <= V_ref[c]:
            raise ConfigError(f"target EDV of the {c} ({targets.ed[c].edv_ml} mL) must exceed its unloaded volume "
                              f"({V_ref[c] * MM3_TO_ML:.1f} mL)")  # fmt: skip

    # 1. first ED state: inflate to the ED volumes, rescale the linear multipliers (S_v, S_e are linear in k) ----
    say(f"volume-driven inflation to {', '.join(f'{c} {EDV[c] * MM3_TO_ML:.1f} mL' for c in cav)}")
    mech.set_pressures({c: 0.0 for c in cav})
    res = inflate_to_volume(mech, solver, EDV, steps=options.ramp_steps)
    p_A = {c: res.pressure[c][-1] for c in cav}
    for c in cav:
        if p_A[c] <= 0:
            raise SolverError(f"inflating the {c} to its target volume gave a non-positive pressure {p_A[c]} kPa")
        heart.linear[c].value = float(heart.linear[c].value) * EDP[c] / p_A[c]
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
        prm = heart.parameters()
        rms = float(np.sqrt(np.mean(((V_model - V_goal) * MM3_TO_ML) ** 2)))
        history.append({**prm.material_overrides(), "lv_curve_rms_ml": rms})
        say(f"k_e = {prm.exponential_scale:.4f}  k_LV = {prm.linear_scale:.4f}  k_RV = {prm.rv_scale:.4f}  "
            f"LV curve RMS {rms:.3f} mL")  # fmt: skip
        latest["V_model"] = V_model
        return (V_model - V_goal) / EDV["LV"]

    x = math.log(float(heart.exponential.value))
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
        parameters=heart.parameters(),
        targets=targets,
        curve=curve,
        curve_points={"p_LV": p_curve[::-1], "V_model": latest["V_model"][::-1], "V_target": V_goal[::-1]},
        ed_residual={c: V_ed[c] - EDV[c] for c in cav},
        history=history,
        converged=converged,
        solves=solver.stats.solves - solves0,
        seconds=time.perf_counter() - t0,
    )


# ==============================================================================================================
# Cycle targets for the activation inverse
# ==============================================================================================================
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
        return ({c: np.interp(tm, self.t, self.p[c], period=self.T) for c in self.p},
                {c: np.interp(tm, self.t, self.V[c], period=self.T) for c in self.V})  # fmt: skip

    def write_csv(self, path: str | Path) -> Path:
        """The targets in the data-file format of :func:`read_cycle_targets` (s, mmHg, mL)."""
        from heartpatch.output import atomic_write_text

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
        raise ConfigError(f"{path}: missing column(s) {missing}; expected t, p_LV, V_LV, p_RV, V_RV "
                          f"(s, mmHg, mL), got {rows[0]}")  # fmt: skip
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


def zero_d_cycle_targets(case: CaseConfig, heart, dt: float | None = None, periodicity_tol: float = 1e-4,
                         max_cycles: int = 200, passive_steps: int = 10) -> CycleTargets:  # fmt: skip
    """Default targets: the 0D-only heart (elastance ventricles, SPEC 7) at its periodic state, volume-shifted to the
    3D heart (module docstring).

    Parameters
    ----------
    case : the case whose ``[circulation]`` defines the 0D model (valve law, parameters).
    heart : :class:`heartpatch.heart.HeartModel` (BiV); it is inflated passively (alpha = 0) to the 0D pressures
        at ``t_ed`` and left in that state.
    dt : time step of the 0D integration and of the targets (default ``heartbeat.dt_active``).
    """
    from heartpatch.circulation import V_V_L, V_V_R, SysPulModel, SysPulParameters, ValveLaw, integrate
    from heartpatch.inflation import inflate

    mech = heart.mechanics
    if sorted(mech.cavities) != ["LV", "RV"]:
        raise ConfigError(f"0D target traces need a biventricular heart (this one has {mech.cavities}); "
                          "give target traces from a data file instead")  # fmt: skip
    dt = float(dt if dt is not None else case.heartbeat.dt_active)
    params = SysPulParameters.from_dict(case.circulation.parameters)
    valve = ValveLaw(kind=case.circulation.valve, eps=case.circulation.valve_eps)
    model = SysPulModel(params=params, valve=valve, ventricles="elastance")
    res = integrate(model, model.initial_state(), dt=dt, until_periodic=True, tol=periodicity_tol,
                    max_cycles=max_cycles)  # fmt: skip
    if not res.periodic:
        raise SolverError(f"the 0D-only heart did not become periodic to {periodicity_tol} in {max_cycles} cycles "
                          f"(last error {res.periodicity_errors[-1]:.2e})")  # fmt: skip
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
    source = (f"0D-only heart (syspul, elastance ventricles) periodic to {res.periodicity_errors[-1]:.1e} after "
              f"{res.n_cycles} cycles, dt = {dt} s; volumes shifted by LV {shift['LV'] * MM3_TO_ML:+.2f} mL, "
              f"RV {shift['RV'] * MM3_TO_ML:+.2f} mL to the 3D heart's passive volumes at t_ed = "
              f"{t[k_ed]:.3f} s")
    return CycleTargets(t, p, V, params.T, source, k_ed, states, shift, model)


def coupled_initial_pressures(targets: CycleTargets, V_ref: dict) -> dict[str, float]:
    """Initial 0D pressures (SysPulParameters ``p_*_0``, kPa) for a coupled run from the unloaded 3D heart.

    The compartments start at the targets' state at t = 0 (atria at ``E_min`` since every activation is 0 there,
    the arterial node at its compliance pressure), and the systemic veins additionally hold the blood that the
    targets have in the ventricles beyond the unloaded volumes ``V_ref`` (mm^3): the coupled run then has the
    targets' total blood volume and settles on their periodic orbit.
    """
    from heartpatch.circulation import IDX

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
        return ActivationTable(self.t.copy(), {c: np.maximum(a, 0.0) for c, a in self.alpha.items()},
                               self.targets.T, source)  # fmt: skip

    def residuals(self) -> dict:
        """Volume mismatch (only where alpha is clamped) per ventricle, absolute and relative to max |V_target|."""
        out = {}
        for c in self.alpha:
            dV = self.V[c] - self.targets.V[c]
            out[c] = {
                "max_volume_mismatch_ml": float(np.max(np.abs(dV)) * MM3_TO_ML),
                "max_relative_volume_mismatch": float(np.max(np.abs(dV)) / np.max(np.abs(self.targets.V[c]))),
                "max_relative_pressure_mismatch": float(np.max(np.abs(self.p[c] - self.targets.p[c]))
                                                        / np.max(np.abs(self.targets.p[c]))),  # fmt: skip
                "clamped_samples": int(np.sum(self.clamped[c])),
                "alpha_max_kpa": float(np.max(self.alpha[c])),
            }
        return out


def invert_activation(heart, targets: CycleTargets, progress: Callable[[int, int], None] | None = None,
                      passive_steps: int = 10, max_cuts: int = 6) -> ActivationFit:  # fmt: skip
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
    from heartpatch.inflation import inflate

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
        iterations[k] = _continuation(mech, solver, apply, lambda now=now: solve_at(now["p"], now["V"]),
                                      max_cuts=max_cuts, what=what)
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
    return ActivationFit(targets, targets.t.copy(), alpha, p_out, V_out, clamp_out, iterations, u0, p0,
                         time.perf_counter() - t0)  # fmt: skip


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


def write_initial_state(fit: ActivationFit, heart, path: str | Path) -> Path:
    """Checkpoint of the calibrated periodic state at t = 0 (3D state, pressures, shifted 0D state) for
    ``heartpatch run --restart`` / ``run_case(..., restart=)``: a healthy run then starts on the target cycle."""
    from heartpatch.checkpoint import save_checkpoint

    if fit.targets.states is None:
        raise ConfigError("an initial-state checkpoint needs 0D targets (with a circulation state)")
    mech = heart.mechanics
    mech.u.x.array[:] = fit.u0
    mech.u.x.scatter_forward()
    mech.set_pressures(fit.p0)
    state = {"t": 0.0, "pressures": fit.p0, "x": np.asarray(fit.targets.states[0]), "cycles_done": 0,
             "first_step": False}  # fmt: skip
    save_checkpoint(path, {"u": mech.u}, state, mech.geometry.mesh.comm)
    return Path(path)


# ==============================================================================================================
# Files: TOML snippets, plots, the stored default
# ==============================================================================================================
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


def plot_passive_fit(fit: PassiveFit, path: Path) -> Path:
    """Target (Klotz) and fitted PV curves in mL, mmHg."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    colors = {"LV": "tab:red", "RV": "tab:blue"}
    p_max = max(e.edp_mmhg for e in fit.targets.ed.values()) * 1.15
    lv = fit.targets.ed["LV"]
    pp = np.linspace(0.0, p_max, 200)
    ax.plot(fit.targets.lv_edpvr(pp), pp, "k--", lw=1.2, label="LV target EDPVR")
    for c, e in fit.targets.ed.items():
        ax.plot(fit.curve[f"V_{c}"] * MM3_TO_ML, fit.curve[f"p_{c}"] * KPA_TO_MMHG, "o-", ms=3, color=colors[c],
                label=f"{c} fitted")  # fmt: skip
        ax.plot([e.edv_ml], [e.edp_mmhg], "*", ms=12, color=colors[c], mec="k", label=f"{c} ED target")
    cp = fit.curve_points
    ax.plot(cp["V_target"] * MM3_TO_ML, cp["p_LV"] * KPA_TO_MMHG, "kx", label="LV fit points")
    prm = fit.parameters
    ax.set_title(f"Klotz fit: k_LV {prm.linear_scale:.3g}, k_RV {prm.rv_scale:.3g}, k_e {prm.exponential_scale:.3g}",
                 fontsize=10)  # fmt: skip
    ax.set_xlabel("cavity volume [mL]")
    ax.set_ylabel("pressure [mmHg]")
    ax.set_ylim(0, p_max)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.text(0.02, 0.97, f"LV ED {lv.edv_ml:g} mL @ {lv.edp_mmhg:g} mmHg", transform=ax.transAxes, va="top",
            fontsize=8)  # fmt: skip
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def plot_activation_fit(fit: ActivationFit, path: Path, coupled: dict | None = None) -> Path:
    """alpha(t), and achieved vs target pressure and volume per ventricle (mmHg, mL); optionally a coupled run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tg = fit.targets
    cav = list(fit.alpha)
    fig, axes = plt.subplots(3, len(cav), figsize=(5 * len(cav), 8.5), sharex=True, squeeze=False)
    for j, c in enumerate(cav):
        ax = axes[0, j]
        ax.plot(fit.t, fit.alpha[c], "-", color="tab:green")
        cl = fit.clamped[c]
        if cl.any():
            ax.plot(fit.t[cl], fit.alpha[c][cl], "rx", ms=4, label="clamped at 0")
            ax.legend(fontsize=8)
        ax.set_ylabel(f"alpha_{c} [kPa]")
        ax.set_title(c)
        for i, (q, unit, conv) in enumerate((("p", "mmHg", KPA_TO_MMHG), ("V", "mL", MM3_TO_ML)), start=1):
            ax = axes[i, j]
            ax.plot(tg.t, getattr(tg, q)[c] * conv, "k-", lw=2.5, alpha=0.35, label="target")
            ax.plot(fit.t, getattr(fit, q)[c] * conv, "-", lw=1.2, label="inverse (3D)")
            if coupled is not None:
                ax.plot(coupled["t"], coupled[f"{q}_{c}"] * conv, "--", lw=1.2, label="coupled run")
            ax.set_ylabel(f"{q}_{c} [{unit}]")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        axes[-1, j].set_xlabel("t [s]")
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


# ==============================================================================================================
# Drivers (used by ``heartpatch calibrate``)
# ==============================================================================================================
def _console(comm):
    from rich.console import Console

    return Console(stderr=True, quiet=comm.rank != 0)


def run_passive_calibration(cfg: CaseConfig, targets: PassiveTargets, out: str | Path,
                            options: PassiveFitOptions = PassiveFitOptions(), comm=MPI.COMM_WORLD,
                            command: str = "") -> dict:  # fmt: skip
    """Fit the Klotz multipliers of ``cfg``'s heart; write ``material.toml``, ``passive.json``, ``klotz_fit.csv``
    and ``klotz_fit.png`` in ``out``; return the JSON record."""
    from heartpatch.output import atomic_write_json, atomic_write_text, provenance

    out = Path(out)
    console = _console(comm)
    with console.status("building heart: mesh, fibers, material"):
        heart = build_scalable_heart(cfg, comm)
    mech = heart.mechanics
    targets = dataclasses.replace(targets, ed={c: e for c, e in targets.ed.items() if c in mech.cavities})
    ndofs = mech.V.dofmap.index_map.size_global * mech.V.dofmap.index_map_bs
    console.print(f"[bold]passive calibration[/]: {cfg.geometry.kind} ({cfg.geometry.resolution}), {ndofs} dofs "
                  f"(P{mech.degree}); target: {targets.description}")  # fmt: skip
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
        "provenance": provenance(cfg, heart.geometry.mesh_hash, comm),
    }
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "material.toml", toml_dumps(
            {"material": fit.parameters.material_overrides()},
            header=f"Klotz calibration (SPEC 8) of the {cfg.geometry.kind} heart ({cfg.geometry.resolution}, "
                   f"P{cfg.numerics.degree})\n{targets.description}; see passive.json"))  # fmt: skip
        atomic_write_json(out / "passive.json", record)
        cols = list(fit.curve)
        lines = ["fraction," + ",".join(f"{k}_{'mmHg' if k.startswith('p_') else 'mL'}" for k in cols[1:])
                 + ",V_LV_target_mL"]  # fmt: skip
        target_V = fit.targets.lv_edpvr(fit.curve["p_LV"] * KPA_TO_MMHG)
        for i in range(fit.curve["fraction"].size):
            vals = [fit.curve["fraction"][i]] + [
                fit.curve[k][i] * (KPA_TO_MMHG if k.startswith("p_") else MM3_TO_ML) for k in cols[1:]]
            lines.append(",".join(f"{v:.8g}" for v in vals + [target_V[i]]))
        atomic_write_text(out / "klotz_fit.csv", "\n".join(lines) + "\n")
        plot_passive_fit(fit, out / "klotz_fit.png")
    prm = fit.parameters
    console.print(f"linear_scale = {prm.linear_scale:.5g}, rv_scale = {prm.rv_scale:.5g}, exponential_scale = "
                  f"{prm.exponential_scale:.5g}; LV curve RMS {res['lv_curve_rms_ml']:.2f} mL "
                  f"(max {res['lv_curve_max_ml']:.2f} mL); {fit.solves} solves, {fit.seconds:.0f} s")  # fmt: skip
    console.print(f"wrote {out}/material.toml, passive.json, klotz_fit.csv, klotz_fit.png")
    return record


def read_material_snippet(path: str | Path) -> dict:
    """The ``[material]`` table of a TOML file (e.g. ``material.toml`` written by the passive calibration)."""
    from heartpatch.config import read_toml

    data = read_toml(path)
    mat = data.get("material")
    if not isinstance(mat, dict):
        raise ConfigError(f"{path}: no [material] table")
    return mat


def run_activation_calibration(cfg: CaseConfig, out: str | Path, targets_csv: str | Path | None = None,
                               dt: float | None = None, check: bool = False, comm=MPI.COMM_WORLD,
                               command: str = "") -> dict:  # fmt: skip
    """Invert the activation of ``cfg``'s heart for the targets (a data file, or the default 0D targets).

    Writes in ``out``: ``activation.csv`` (the alpha table), ``targets.csv``, ``inverse.csv`` (achieved traces,
    clamping), ``activation.png``, ``activation.json`` (residuals, provenance) and, for 0D targets,
    ``initial_state.npz`` (restart checkpoint of the calibrated periodic state) and ``healthy.toml`` (a case with the
    material, the adapted 0D initial pressures and the table). ``check=True`` runs one coupled cycle from the
    checkpoint and records how well it reproduces the targets.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from heartpatch.heart import build_heart
    from heartpatch.output import atomic_write_json, atomic_write_text, provenance

    out = Path(out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    console = _console(comm)
    with console.status("building heart: mesh, fibers, material"):
        heart = build_heart(cfg, comm, active=True)
    mech = heart.mechanics
    V_ref = reference_volumes(mech)
    ndofs = mech.V.dofmap.index_map.size_global * mech.V.dofmap.index_map_bs
    console.print(f"[bold]activation calibration[/]: {cfg.geometry.kind} ({cfg.geometry.resolution}), {ndofs} dofs "
                  f"(P{mech.degree})")  # fmt: skip
    from heartpatch.circulation import SysPulParameters

    T = SysPulParameters.from_dict(cfg.circulation.parameters).T
    if targets_csv is not None:
        targets = read_cycle_targets(targets_csv, T)
    else:
        with console.status("0D-only heart to periodic state, passive 3D inflation to its pressures at t_ed"):
            targets = zero_d_cycle_targets(cfg, heart, dt=dt)
    console.print(f"targets: {targets.source} ({targets.t.size} samples)")
    with Progress(TextColumn("[bold blue]inverse"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as prog:  # fmt: skip
        task = prog.add_task("inverse", total=targets.t.size)
        fit = invert_activation(heart, targets, progress=lambda d, n: prog.update(task, completed=d))
    table = fit.table(source=f"calibrated ({out.name}): {targets.source}")
    res = fit.residuals()
    record = {
        "what": "activation calibration, SPEC 8",
        "command": command,
        "targets": {"source": targets.source, "samples": int(targets.t.size), "T_s": targets.T,
                    "volume_shift_ml": None if targets.volume_shift is None else
                    {c: v * MM3_TO_ML for c, v in targets.volume_shift.items()}},  # fmt: skip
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
        lines = ["t_s," + ",".join(f"alpha_{c}_kPa,p_{c}_mmHg,V_{c}_mL,V_{c}_target_mL,clamped_{c}"
                                   for c in fit.alpha)]  # fmt: skip
        for i, ti in enumerate(fit.t):
            vals = [f"{ti:.8g}"]
            for c in fit.alpha:
                vals += [f"{fit.alpha[c][i]:.8g}", f"{fit.p[c][i] * KPA_TO_MMHG:.8g}", f"{fit.V[c][i] * MM3_TO_ML:.8g}",
                         f"{targets.V[c][i] * MM3_TO_ML:.8g}", str(int(fit.clamped[c][i]))]  # fmt: skip
            lines.append(",".join(vals))
        atomic_write_text(out / "inverse.csv", "\n".join(lines) + "\n")
        if case_snippet is not None:
            atomic_write_text(out / "healthy.toml", toml_dumps(case_snippet, header=(
                "Healthy heart calibrated by `heartpatch calibrate activation` (SPEC 8): run it with\n"
                "  heartpatch run healthy.toml            (from the unloaded heart; settles on the calibrated cycle)\n"
                "  heartpatch run healthy.toml --restart initial_state.npz   (starts on the calibrated cycle)")))
    coupled = None
    if check and case_snippet is not None:
        console.print("check: one coupled cycle from the calibrated state with the table")
        errors, coupled = check_coupled_reproduction(cfg, out / "activation.csv", out / "initial_state.npz",
                                                     targets, out / "check", comm)  # fmt: skip
        metrics = json.loads((out / "check" / "metrics.json").read_text())["metrics"]
        record["coupled_check"] = {"errors": errors, "norm": "max_t |x - x*| / max_t |x*| per ventricle",
                                   "metrics": metrics}
        console.print(f"coupled reproduction errors: {errors}")
    if comm.rank == 0:
        atomic_write_json(out / "activation.json", record)
        plot_activation_fit(fit, out / "activation.png", coupled)
    for c, r in res.items():
        console.print(f"{c}: alpha max {r['alpha_max_kpa']:.2f} kPa, clamped at {r['clamped_samples']} samples, "
                      f"max volume mismatch {r['max_volume_mismatch_ml']:.3f} mL")  # fmt: skip
    console.print(f"wrote {out}/activation.csv, activation.json, activation.png, targets.csv, inverse.csv"
                  + (", initial_state.npz, healthy.toml" if case_snippet is not None else ""))  # fmt: skip
    return record


def read_traces(path: str | Path) -> dict:
    """Read ``traces.csv`` of a coupled run back into solver units (t, p_LV, V_LV, p_RV, V_RV)."""
    data = np.genfromtxt(path, delimiter=",", names=True)
    out = {"t": data["t_s"]}
    for c in ("LV", "RV"):
        out[f"p_{c}"] = data[f"p_{c}_mmHg"] * MMHG_TO_KPA
        out[f"V_{c}"] = data[f"V_{c}_mL"] * ML_TO_MM3
    return out


PHYSIOLOGICAL_RANGES = {
    "LV": {"p_peak_mmhg": (90.0, 140.0), "edp_mmhg": (3.0, 15.0), "edv_ml": (100.0, 250.0), "sv_ml": (50.0, 100.0),
           "ef": (0.25, 0.70)},
    "RV": {"p_peak_mmhg": (15.0, 35.0), "edp_mmhg": (0.0, 8.0), "edv_ml": (100.0, 250.0), "sv_ml": (50.0, 100.0),
           "ef": (0.25, 0.70)},
}  # fmt: skip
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


def check_coupled_reproduction(cfg: CaseConfig, table: Path, checkpoint: Path, targets: CycleTargets, out: Path,
                               comm=MPI.COMM_WORLD) -> tuple[dict, dict]:  # fmt: skip
    """One coupled cycle (``run_case``) from ``checkpoint`` with the alpha ``table``; its errors against ``targets``
    (:func:`trace_errors`) and its traces."""
    from heartpatch.config import with_overrides
    from heartpatch.run import run_case

    overrides = {"activation.table": str(table), "heartbeat.max_cycles": 1, "heartbeat.min_cycles": 1}
    run_case(with_overrides(cfg, overrides, "coupled check"), out, comm=comm, restart=checkpoint)
    tr = read_traces(Path(out) / "traces.csv")
    errors = trace_errors(tr["t"], {c: tr[f"p_{c}"] for c in ("LV", "RV")}, {c: tr[f"V_{c}"] for c in ("LV", "RV")},
                          targets)  # fmt: skip
    return errors, tr


# ==============================================================================================================
# The stored default calibration (src/heartpatch/data/calibration/)
# ==============================================================================================================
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
        return {"material": dict(self.material), "circulation": {"parameters": dict(self.circulation)},
                "activation": {"table": str(self.table_path)}}  # fmt: skip


def default_calibration_dir() -> Path:
    """Directory of the stored default calibration inside the package."""
    return Path(__file__).parent / "data" / "calibration"


def load_calibration(directory: str | Path) -> Calibration:
    """Read a calibration directory (``calibration.json`` + ``activation.csv``)."""
    d = Path(directory)
    rec_path = d / "calibration.json"
    if not rec_path.is_file():
        raise ConfigError(f"no calibration record {rec_path}")
    record = json.loads(rec_path.read_text())
    table_path = d / record.get("activation_table", "activation.csv")
    table = ActivationTable.read_csv(table_path, T=float(record["T_s"]), source=f"calibration {d.name}: "
                                     f"{record.get('summary', '')}".strip())  # fmt: skip
    return Calibration(dict(record["material"]), dict(record.get("circulation_initial_pressures_kpa", {})), table,
                       record, table_path)  # fmt: skip


def load_default_calibration() -> tuple[dict, ActivationTable]:
    """The healthy default (SPEC 8): ``[material]`` overrides and the alpha table of the stored calibration.

    The 0D initial pressures that go with it are in ``load_calibration(default_calibration_dir()).circulation``.
    """
    cal = load_calibration(default_calibration_dir())
    return cal.material, cal.activation


def store_calibration(passive_dir: str | Path, active_dir: str | Path, dest: str | Path,
                      commands: list[str] | None = None, physiology: dict | None = None,
                      coupled_check: dict | None = None) -> Path:  # fmt: skip
    """Assemble a calibration directory from the outputs of ``calibrate passive`` and ``calibrate activation``:
    ``calibration.json`` (how it was obtained), ``activation.csv``, ``material.toml`` and ``healthy.toml``."""
    import shutil

    from heartpatch.output import atomic_write_json, atomic_write_text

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
        "activation": {k: active[k] for k in ("targets", "residuals", "reference_volumes_ml", "newton_iterations",
                                              "seconds") if k in active},  # fmt: skip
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
    atomic_write_text(dest / "healthy.toml", toml_dumps({
        "name": "healthy",
        "geometry": {"kind": geo["kind"], "resolution": geo["resolution"]},
        "numerics": {"degree": prov["config"]["numerics"]["degree"]},
        "material": passive["material"],
        "circulation": {"parameters": record["circulation_initial_pressures_kpa"]},
        "activation": {"table": "activation.csv"},
    }, header="the stored default healthy heart (SPEC 8); see calibration.json"))  # fmt: skip
    return dest
