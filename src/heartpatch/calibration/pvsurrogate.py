"""The 0D surrogate of the 3D ventricles used by the paper calibration (SPEC 8, 10), and its optimisation.

The paper's healthy heart (its Table 3, SPEC 8) is the target of the healthy LV over a periodic coupled beat:
SV 66.82 mL, EF 0.3119 (EDV = SV / EF = 214.2 mL), peak pressure 126.2 mmHg, stroke work 0.8948 J; the RV has
the same SV at the periodic state (the closed loop conserves blood) and a peak of 25-35 mmHg.

Quasi-static 3D ventricles have, at every instant, a pressure that is a function of the cavity volumes and the
activations only. The surrogate approximates it per ventricle c by

    p_c(V, alpha) = A_c (exp(B_c (V - V0_c)) - 1) + alpha (a_c + b_c (V - Vm_c))

(an exponential passive curve, fitted to the beat's samples with alpha = 0 and, for the LV, to the passive
calibration's inflation points; and an active pressure per kPa of alpha linear in V, fitted to the samples with
alpha > 0). With alpha from :class:`heartpatch.activation.SystolicTwitch`, the surrogate ventricles close the
syspul loop (SPEC 7, :class:`SurrogateHeart`), and its periodic beat costs about a second instead of minutes.

Unknowns of the calibration (:data:`UNKNOWNS`): the peak activations of both ventricles (they set the ejection),
the systemic arterial resistance and compliance (afterload: mean and pulse pressure, hence peak pressure and stroke
work) and the blood volume, as the initial systemic venous pressure ``p_ven_sys_0`` of a run from the unloaded
heart (it sets the filling pressure and so EDV on the passive curve). Five unknowns for five targets (LV EDV, SV,
peak pressure and SW, RV peak pressure at the middle of its range). :func:`solve_surrogate` solves
``m_s(theta) + d = target`` by least squares, where ``d`` is the defect of the surrogate against the last 3D beat
(output space mapping; the 3D driver is :mod:`heartpatch.calibration.paper`).

Units: solver units (mm^3, kPa, s) inside; metrics in mL, mmHg, J as in :mod:`heartpatch.metrics`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from heartpatch.activation import SystolicTwitch
from heartpatch.circulation import (
    IDX,
    P_VEN_SYS,
    V_V_L,
    V_V_R,
    SysPulModel,
    SysPulParameters,
    ValveLaw,
    integrate,
)
from heartpatch.errors import SolverError
from heartpatch.metrics import cycle_metrics
from heartpatch.units import MMHG_TO_KPA

PAPER_HEALTHY = {"sv_ml": 66.82, "ef": 0.3119, "p_peak_mmhg": 126.2, "sw_j": 0.8948}
"""The paper's healthy LV (its Table 3; SPEC 8 and 10): SV [mL], EF [-], peak systolic pressure [mmHg], SW [J]."""


@dataclass(frozen=True)
class PaperTargets:
    """Targets of the healthy heart over a periodic beat and their tolerances (SPEC 8).

    LV: ``sv_ml``, ``ef``, ``p_peak_mmhg``, ``sw_j`` (the paper's Table 3), met within ``rel_tol`` (relative) and
    EF within ``ef_tol`` (absolute). RV: peak pressure in ``rv_peak_mmhg``; its SV equals the LV's at the periodic
    state (checked within ``rel_tol``). ``rv_edv_ml`` is not the paper's (it gives no RV values): a range of the RV
    end-diastolic volume around the passive fit's 160 mL at 5 mmHg (a normal adult RV). It bounds the systemic
    venous filling (the right heart's preload), which the LV targets leave free: without it, more blood and a
    weaker RV meet them as well, with the RV filled to 30 mmHg. It is a goal of the solve, not a checked target.
    """

    sv_ml: float = PAPER_HEALTHY["sv_ml"]
    ef: float = PAPER_HEALTHY["ef"]
    p_peak_mmhg: float = PAPER_HEALTHY["p_peak_mmhg"]
    sw_j: float = PAPER_HEALTHY["sw_j"]
    rv_peak_mmhg: tuple[float, float] = (25.0, 35.0)
    rv_edv_ml: tuple[float, float] = (150.0, 200.0)
    rel_tol: float = 0.03
    ef_tol: float = 0.01

    @property
    def edv_ml(self) -> float:
        return self.sv_ml / self.ef

    @property
    def esv_ml(self) -> float:
        return self.edv_ml - self.sv_ml

    @property
    def rv_peak_target_mmhg(self) -> float:
        return 0.5 * (self.rv_peak_mmhg[0] + self.rv_peak_mmhg[1])

    def as_dict(self) -> dict:
        d = asdict(self)
        d.update(edv_ml=self.edv_ml, esv_ml=self.esv_ml, source="the paper's Table 3, healthy row (SPEC 8, 10)")
        return d

    def vector(self) -> np.ndarray:
        """The quantities the unknowns are solved for: LV EDV, SV, peak, SW, the RV EDV and the RV peak (the last
        two the middles of their ranges)."""
        rv_edv = 0.5 * (self.rv_edv_ml[0] + self.rv_edv_ml[1])
        return np.array([self.edv_ml, self.sv_ml, self.p_peak_mmhg, self.sw_j, rv_edv, self.rv_peak_target_mmhg])

    def errors(self, metrics: dict) -> dict:
        """Errors of a beat's metrics (``cycle_metrics``: ``{"LV": {...}, "RV": {...}}``) against the targets, and
        whether each is within its tolerance (``within``) and all are (``met``)."""
        lv, rv = metrics["LV"], metrics["RV"]
        rel = {k: (lv[k] - getattr(self, k)) / getattr(self, k) for k in ("sv_ml", "p_peak_mmhg", "sw_j")}
        rel["edv_ml"] = (lv["edv_ml"] - self.edv_ml) / self.edv_ml
        ef_abs = lv["ef"] - self.ef
        rv_sv = (rv["sv_ml"] - lv["sv_ml"]) / lv["sv_ml"]
        lo, hi = self.rv_peak_mmhg
        within = {
            **{k: bool(abs(rel[k]) <= self.rel_tol) for k in ("sv_ml", "p_peak_mmhg", "sw_j")},
            "ef": bool(abs(ef_abs) <= self.ef_tol),
            "rv_sv_equals_lv_sv": bool(abs(rv_sv) <= self.rel_tol),
            "rv_p_peak_mmhg": bool(lo <= rv["p_peak_mmhg"] <= hi),
        }
        return {
            "LV_relative": rel,
            "LV_ef_absolute": ef_abs,
            "RV_sv_relative_to_LV": rv_sv,
            "RV_p_peak_mmhg": rv["p_peak_mmhg"],
            "within": within,
            "met": bool(all(within.values())),
        }


METRIC_NAMES = ("LV_edv_ml", "LV_sv_ml", "LV_p_peak_mmhg", "LV_sw_j", "RV_edv_ml", "RV_p_peak_mmhg")


def metric_vector(metrics: dict) -> np.ndarray:
    """The quantities of :data:`METRIC_NAMES` from ``cycle_metrics`` output (the order of
    :meth:`PaperTargets.vector`)."""
    return np.array([metrics[n[:2]][n[3:]] for n in METRIC_NAMES])


# ==============================================================================================================
# The pressure-volume law of the surrogate ventricles
# ==============================================================================================================
@dataclass(frozen=True)
class VentricleLaw:
    """``p(V, alpha) = A (exp(B (V - V0)) - 1) + alpha (a + b (V - Vm))`` [kPa; V in mm^3, alpha in kPa]."""

    A: float
    B: float
    V0: float
    a: float
    b: float
    Vm: float

    def passive(self, V):
        return self.A * (np.exp(self.B * (np.asarray(V) - self.V0)) - 1.0)

    def pressure(self, V, alpha):
        V = np.asarray(V, dtype=float)
        return self.passive(V) + alpha * (self.a + self.b * (V - self.Vm))

    def dp_dV(self, V, alpha):
        return self.A * self.B * np.exp(self.B * (np.asarray(V) - self.V0)) + alpha * self.b


def fit_ventricle_law(V, p, alpha, extra_passive: tuple | None = None, active_fraction: float = 0.02) -> tuple:
    """Fit a :class:`VentricleLaw` to quasi-static samples of one ventricle (solver units).

    The passive part is fitted (least squares in p) to the samples with ``alpha == 0`` and the optional extra
    passive points ``(V, p)`` (e.g. the passive calibration's inflation curve); the active part ``a + b (V - Vm)``
    (linear least squares) to ``(p - passive(V)) / alpha`` weighted by alpha on the samples with alpha above
    ``active_fraction`` of its maximum. Returns the law and its RMS pressure residual on all samples [kPa].
    """
    from scipy.optimize import least_squares

    V, p, alpha = (np.asarray(x, dtype=float) for x in (V, p, alpha))
    passive = alpha <= 0.0
    Vp, pp = V[passive], p[passive]
    if extra_passive is not None:
        Vp, pp = np.concatenate([Vp, extra_passive[0]]), np.concatenate([pp, extra_passive[1]])
    if Vp.size < 3:
        raise SolverError("the surrogate fit needs at least 3 passive (alpha = 0) pressure-volume samples")
    scale = max(float(np.ptp(Vp)), 1.0)

    def r(x):
        return np.exp(x[0]) * (np.exp(np.exp(x[1]) / scale * (Vp - x[2])) - 1.0) - pp

    x0 = [np.log(max(float(np.median(np.abs(pp))), 1e-2)), 0.0, float(Vp.min()) - 0.1 * scale]
    sol = least_squares(r, x0, x_scale=[1.0, 1.0, scale])
    A, B, V0 = float(np.exp(sol.x[0])), float(np.exp(sol.x[1]) / scale), float(sol.x[2])
    active = alpha > active_fraction * max(float(alpha.max()), 1e-12)
    if active.sum() < 3:
        raise SolverError("the surrogate fit needs at least 3 active (alpha > 0) pressure-volume samples")
    Vm = float(np.mean(V[active]))
    rhs = p[active] - A * (np.exp(B * (V[active] - V0)) - 1.0)
    M = np.column_stack([alpha[active], alpha[active] * (V[active] - Vm)])
    (a, b), *_ = np.linalg.lstsq(M, rhs, rcond=None)
    law = VentricleLaw(A, B, float(V0), float(a), float(b), Vm)
    rms = float(np.sqrt(np.mean((law.pressure(V, alpha) - p) ** 2)))
    return law, rms


def fit_surrogate(traces: list[dict], extra_passive: dict | None = None) -> tuple[dict, dict]:
    """Fit the LV and RV :class:`VentricleLaw` to the samples of one or more coupled 3D runs' traces (solver units,
    keys ``V_LV``, ``p_LV``, ``alpha_LV``, ...). Returns ``({"LV": law, "RV": law}, {"LV": rms_kpa, ...})``."""
    laws, rms = {}, {}
    for c in ("LV", "RV"):
        V = np.concatenate([np.asarray(tr[f"V_{c}"]) for tr in traces])
        p = np.concatenate([np.asarray(tr[f"p_{c}"]) for tr in traces])
        a = np.concatenate([np.asarray(tr[f"alpha_{c}"]) for tr in traces])
        extra = None if extra_passive is None else extra_passive.get(c)
        laws[c], rms[c] = fit_ventricle_law(V, p, a, extra)
    return laws, rms


class SurrogateHeart(SysPulModel):
    """The syspul loop (SPEC 7) closed by surrogate ventricles ``p_c = law_c(V_c, alpha_c(t))`` (module docstring).

    It reuses the coupled-mode equations of :class:`SysPulModel` with the ventricular pressures computed from the
    state, and adds their volume derivative to the Jacobian (the valve rows' dr/dp_v times dp_v/dV).
    """

    def __init__(
        self, params: SysPulParameters, laws: dict, twitch: SystolicTwitch, valve: ValveLaw | None = None
    ) -> None:
        super().__init__(params, valve, ventricles="elastance")
        self.laws, self.twitch = laws, twitch
        self._coupled = SysPulModel(params, self.valve, ventricles="coupled")

    def _law(self, x, t):
        p, dp = np.empty(2), np.empty(2)
        for i, (c, k) in enumerate((("LV", V_V_L), ("RV", V_V_R))):
            law, V, a = self.laws[c], float(x[k]), self.twitch(t, c)
            e = law.A * math.exp(law.B * (V - law.V0))
            p[i] = e - law.A + a * (law.a + law.b * (V - law.Vm))
            dp[i] = law.B * e + a * law.b
        return p, dp

    def _f(self, x, t, p_v, jacobian: bool = True):
        pv, dp = self._law(x, t)
        f, F, B = self._coupled._f(x, t, pv, jacobian)
        if F is not None:
            F[:, V_V_L] += B[:, 0] * dp[0]
            F[:, V_V_R] += B[:, 1] * dp[1]
            B = np.zeros_like(B)
        return f, F, B

    def ventricular_pressures(self, x, t) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        t = np.asarray(t, dtype=float)
        aL, aR = self.twitch(t, "LV"), self.twitch(t, "RV")
        return np.stack(
            [self.laws["LV"].pressure(x[..., V_V_L], aL), self.laws["RV"].pressure(x[..., V_V_R], aR)], axis=-1
        )


# ==============================================================================================================
# Unknowns and the surrogate's periodic beat
# ==============================================================================================================
UNKNOWNS = ("alpha_peak_LV", "alpha_peak_RV", "R_ar_sys", "C_ar_sys", "p_ven_sys_0", "R_ar_pul")
"""The calibration's unknowns: peak activations [kPa], systemic arterial resistance [kPa s/mm^3] and compliance
[mm^3/kPa], initial systemic venous pressure [kPa] of a run from the unloaded heart (the blood volume), pulmonary
arterial resistance [kPa s/mm^3] (with the LV's filling pressure it sets the pulmonary artery pressure, hence the
RV peak: the SPEC 7 value, ~1.9 Wood units plus as much in the pulmonary veins, gives an RV peak above 35 mmHg at
the paper's LV filling)."""


@dataclass(frozen=True)
class Design:
    """A value of the unknowns (:data:`UNKNOWNS`) with the fixed parts of the healthy heart they act on.

    Attributes
    ----------
    theta : ``{name: value}`` for every name in :data:`UNKNOWNS`.
    params : the circulation's other parameters (case overrides applied; the unknowns override them).
    twitch : the activation's timing (its peaks are the alpha unknowns).
    """

    theta: dict
    params: SysPulParameters
    twitch: SystolicTwitch

    def vector(self) -> np.ndarray:
        return np.array([self.theta[k] for k in UNKNOWNS], dtype=float)

    def with_vector(self, x) -> Design:
        return replace(self, theta={k: float(v) for k, v in zip(UNKNOWNS, x, strict=True)})

    def circulation(self) -> SysPulParameters:
        return replace(self.params, **{k: self.theta[k] for k in UNKNOWNS if not k.startswith("alpha")})

    def activation(self) -> SystolicTwitch:
        return replace(self.twitch, peak={"LV": self.theta["alpha_peak_LV"], "RV": self.theta["alpha_peak_RV"]})

    def circulation_overrides(self) -> dict:
        """The ``[circulation.parameters]`` of a case with this design (the unknowns plus ``params``' initial
        pressures)."""
        P = self.circulation()
        keys = [k for k in UNKNOWNS if not k.startswith("alpha")]
        keys += ["p_at_l_0", "p_ar_sys_0", "p_at_r_0", "p_ar_pul_0", "p_ven_pul_0"]
        return {k: float(getattr(P, k)) for k in keys}


def blood_volume(params: SysPulParameters, V_ref: dict) -> float:
    """Total blood volume [mm^3] of a run that starts from the unloaded 3D heart (ventricles at ``V_ref``)."""
    model = SysPulModel(params, ventricles="coupled")
    return float(model.total_blood_volume(model.initial_state(V_v=(V_ref["LV"], V_ref["RV"]))))


def periodic_beat(model: SysPulModel, x0, dt: float = 1e-2, tol: float = 1e-5, max_cycles: int = 80, depth: int = 3):
    """The periodic beat of a 0D model from ``x0``: cycles of :func:`heartpatch.circulation.integrate` with
    Anderson acceleration of the cycle map x -> G(x) (``depth`` earlier cycles; the SPEC 7 periodicity error
    below ``tol`` stops it).

    The cycle map's slow mode (the blood moving between the large venous compliance and the heart, time constant
    R_ven C_ven ~ 6 s) needs ~40 plain cycles from a cold start; the acceleration needs ~10. Affine combinations
    of states of equal blood volume keep it, so the blood volume of ``x0`` is kept. Returns the
    :class:`CirculationResult` of the last (periodic) cycle.
    """
    x = np.asarray(x0, dtype=float)
    X, F = [], []
    res = None
    for _ in range(max_cycles):
        res = integrate(model, x, dt=dt, n_cycles=1)
        g = res.states[-1]
        if model.periodicity_error(g, x, model.params.T) < tol:
            return res
        X.append(x.copy())
        F.append(g - x)
        X, F = X[-(depth + 1) :], F[-(depth + 1) :]
        if len(F) > 1:
            dF = np.column_stack([F[i + 1] - F[i] for i in range(len(F) - 1)])
            dX = np.column_stack([X[i + 1] - X[i] for i in range(len(X) - 1)])
            w = 1.0 / np.maximum(np.abs(g), 1.0)  # relative scaling of volumes, flows and pressures
            gamma, *_ = np.linalg.lstsq(dF * w[:, None], F[-1] * w, rcond=None)
            x = g - (dX + dF) @ gamma
        else:
            x = g
    raise SolverError(f"the surrogate heart did not become periodic to {tol} in {max_cycles} cycles")


def surrogate_beat(
    design: Design,
    laws: dict,
    V_ref: dict,
    valve: ValveLaw | None = None,
    dt: float = 1e-2,
    tol: float = 1e-5,
    start: np.ndarray | None = None,
):
    """The periodic beat of the surrogate heart for ``design`` (:func:`periodic_beat`).

    The blood volume is that of a run from the unloaded heart (``initial_state(V_v=V_ref)`` with the design's
    initial pressures), so the surrogate and the 3D run settle on beats with the same blood. ``start`` (a state of
    an earlier surrogate beat) warm-starts the integration; its systemic venous pressure is shifted to this blood
    volume. Returns ``(metrics, result)`` (``cycle_metrics`` of the periodic cycle and its result).
    """
    P = design.circulation()
    model = SurrogateHeart(P, laws, design.activation(), valve)
    x0 = model.initial_state(V_v=(V_ref["LV"], V_ref["RV"]))
    if start is not None:
        x = np.array(start, dtype=float)
        x[P_VEN_SYS] += (model.total_blood_volume(x0) - model.total_blood_volume(x)) / P.C_ven_sys
        x0 = x
    res = periodic_beat(model, x0, dt=dt, tol=tol)
    return beat_metrics(res), res


def beat_metrics(res) -> dict:
    """``cycle_metrics`` (valve-event ED/ES, SPEC 9) of the last cycle of a 0D result."""
    p = res.pressures()
    traces = {"t": res.t, "p_LV": p["p_v_l"], "p_RV": p["p_v_r"], "V_LV": res.states[:, V_V_L]}
    traces["V_RV"] = res.states[:, V_V_R]
    for q in ("q_mv", "q_av", "q_tv", "q_pv"):
        traces[q] = res.states[:, IDX[q]]
    return cycle_metrics(traces, res.cycle_slice(-1))


class _Budget(Exception):
    """The surrogate solve spent its budget of beats (it returns the best design found)."""


def solve_surrogate(
    design: Design,
    laws: dict,
    V_ref: dict,
    targets: PaperTargets,
    defect: np.ndarray | None = None,
    valve: ValveLaw | None = None,
    tol: float = 3e-3,
    max_evaluations: int = 40,
) -> tuple[Design, dict]:
    """Solve ``m_s(theta) + defect = targets.vector()`` for the unknowns, relative residuals below ``tol``.

    The RV EDV and peak are intervals (the residual is the distance to the range shrunk by 10 % at each end), so a
    design that meets the LV targets with the RV inside its ranges is a solution; the least-squares steps
    (minimum norm) then change the unknowns the LV targets leave free as little as possible. ``defect`` is ``m_3D(theta_k) - m_s(theta_k)`` at the last 3D beat (output space mapping; zero for a
    surrogate-only solve). Six equations (one an interval) in five unknowns, solved in the least-squares sense in
    the logarithms of the unknowns (all positive) by Gauss-Newton with a forward-difference Jacobian (step 1 %),
    Broyden updates between its
    refreshes and a backtracking line search on the residual norm; every surrogate beat is warm-started from the
    last. Returns the solution (the best design found if ``max_evaluations`` beats do not reach ``tol``) and a
    record (residuals, surrogate beats, the surrogate metrics at the solution, success).
    """
    goal = targets.vector()
    d = np.zeros(goal.size) if defect is None else np.asarray(defect, dtype=float)
    state = {"start": None, "n": 0}

    ranges = {4: targets.rv_edv_ml, 5: targets.rv_peak_mmhg}

    def residual(y):
        if state["n"] >= max_evaluations:
            raise _Budget
        state["n"] += 1
        m, res = surrogate_beat(design.with_vector(np.exp(y)), laws, V_ref, valve, start=state["start"])
        state["start"] = res.states[-1]
        r = (metric_vector(m) + d - goal) / goal
        # the RV EDV and peak are ranges: no residual inside (with a margin), the distance to them outside
        for i, (lo, hi) in ranges.items():
            v, margin = metric_vector(m)[i] + d[i], 0.1 * (hi - lo)
            r[i] = (v - np.clip(v, lo + margin, hi - margin)) / goal[i]
        if state.get("best") is None or np.linalg.norm(r) < state["best"][0]:
            state["best"] = (float(np.linalg.norm(r)), y.copy(), r, m)
        return r, m

    def jacobian(y, r):
        h = 1e-2
        J = np.empty((r.size, y.size))
        for i in range(y.size):
            e = np.zeros(y.size)
            e[i] = h
            J[:, i] = (residual(y + e)[0] - r) / h
        return J

    try:
        y = np.log(design.vector())
        r, m = residual(y)
        J = jacobian(y, r)
        fresh = True
        while np.max(np.abs(r)) > tol:
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
            step *= min(1.0, 0.5 / max(np.max(np.abs(step)), 1e-300))  # at most a factor e^0.5 per unknown
            lam = 1.0
            while True:
                r_new, m_new = residual(y + lam * step)
                if np.linalg.norm(r_new) < np.linalg.norm(r) or lam < 0.1:
                    break
                lam *= 0.5
            if np.linalg.norm(r_new) >= np.linalg.norm(r):
                if fresh:
                    break  # no decrease along a fresh Newton direction: the best the surrogate can do
                J, fresh = jacobian(y, r), True
                continue
            s_, dr = lam * step, r_new - r
            J = J + np.outer(dr - J @ s_, s_) / (s_ @ s_)  # Broyden's update
            y, r, m, fresh = y + s_, r_new, m_new, False
    except _Budget:
        _, y, r, m = state["best"]
    best = design.with_vector(np.exp(y))
    return best, {
        "relative_residuals": r,
        "surrogate_beats": int(state["n"]),
        "surrogate_metrics": m,
        "success": bool(np.max(np.abs(r)) <= tol),
    }


FILLING_ALPHA_THRESHOLD = 0.01
"""The filling criterion of the paper calibration (SPEC 8 "alpha is zero outside systole"; validity issue 14):
alpha below this fraction of its peak whenever the inflow valve is open."""


def alpha_during_filling(traces: dict, sl: slice, twitch: SystolicTwitch | None = None) -> dict:
    """Active tension during diastolic filling of each ventricle over the cycle ``sl`` of a run's traces.

    Filling is the inflow valve open (mitral / tricuspid flow > 0). Reports the largest alpha there relative to
    the ventricle's peak over the cycle, alpha at the cycle's start (t mod T = 0, late filling), the share of the
    filling time with alpha exactly 0, the criterion (``max_alpha_over_peak`` below
    :data:`FILLING_ALPHA_THRESHOLD`), alpha at the first open sample, and (with ``twitch``) the time from the
    inflow valve's opening to the end of that ventricle's twitch.

    With the pressures (``p_LV``, ``p_at_l``, ...) it also reports ``isovolumic_bound``: a quasi-static ventricle
    at its end-systolic volume has ``p = p_es + k alpha`` (both valves closed), measured from the last two closed
    samples before the opening; its inflow valve opens when p falls to the atrial pressure, i.e. at
    ``alpha = (p_at - p_es) / k``, whatever the shape or timing of alpha's decay (a continuous alpha can reach 0
    only after that). ``alpha_over_peak`` of that bound above the threshold means that no timing of the
    relaxation meets the criterion at this beat's end-systolic volume and atrial pressure.
    """
    t = np.asarray(traces["t"])[sl]
    out = {}
    for c, q, q_out, p_at in (("LV", "q_mv", "q_av", "p_at_l"), ("RV", "q_tv", "q_pv", "p_at_r")):
        a = np.asarray(traces[f"alpha_{c}"])[sl]
        filling = np.asarray(traces[q])[sl] > 0.0
        peak = float(a.max()) if a.size else 0.0
        dt = np.gradient(t)
        worst = float(a[filling].max() / peak) if filling.any() and peak > 0 else 0.0
        rec = {
            "max_alpha_over_peak": worst,
            "filling_time_s": float(dt[filling].sum()),
            "filling_time_with_alpha_zero_share": float(dt[filling & (a <= 0.0)].sum() / dt[filling].sum())
            if filling.any()
            else 1.0,
            "filling_time_with_alpha_above_1pct_s": float(dt[filling & (a > FILLING_ALPHA_THRESHOLD * peak)].sum()),
            "alpha_at_cycle_start_kpa": float(a[0]),
            "peak_kpa": peak,
            "criterion": f"max alpha / peak < {FILLING_ALPHA_THRESHOLD} while the inflow valve is open",
            "criterion_met": bool(worst < FILLING_ALPHA_THRESHOLD),
        }
        opens = np.flatnonzero(filling[1:] & ~filling[:-1]) + 1
        if opens.size:
            i = int(opens[0])
            rec["alpha_over_peak_at_opening"] = float(a[i] / peak) if peak > 0 else 0.0
            if twitch is not None:
                rec["inflow_valve_opens_s"] = float(np.mod(t[i], twitch.T))
                rec["twitch_ends_after_opening_s"] = float(twitch.end(c) - rec["inflow_valve_opens_s"])
            keys = (f"p_{c}", p_at, q_out)
            if i >= 2 and all(k in traces for k in keys):
                rec["isovolumic_bound"] = _isovolumic_bound(
                    *(np.asarray(traces[k])[sl] for k in keys), a, filling, i, peak
                )
        out[c] = rec
    return out


def _isovolumic_bound(p, p_at, q_out, a, filling, i: int, peak: float) -> dict | None:
    """alpha at which the inflow valve of a quasi-static ventricle must open (:func:`alpha_during_filling`), from
    the two samples before the opening sample ``i`` (pressures in kPa)."""
    j, k = i - 2, i - 1
    if filling[j] or filling[k] or q_out[j] > 0.0 or q_out[k] > 0.0 or a[j] == a[k] or peak <= 0:
        return None  # not two isovolumic samples with different alpha before the opening
    gain = float((p[k] - p[j]) / (a[k] - a[j]))
    p_es = float(p[k] - gain * a[k])
    alpha_open = (float(p_at[k]) - p_es) / gain
    return {
        "pressure_per_kpa_alpha_mmhg": gain / MMHG_TO_KPA,
        "p_at_zero_alpha_mmhg": p_es / MMHG_TO_KPA,
        "p_atrium_mmhg": float(p_at[k]) / MMHG_TO_KPA,
        "alpha_over_peak": alpha_open / peak,
        "timing_can_meet_criterion": bool(alpha_open / peak < FILLING_ALPHA_THRESHOLD),
    }
