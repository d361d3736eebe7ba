"""Closed-loop 0D circulation "syspul" (SPEC section 7; Hirschvogel et al. 2017, Int J Numer Meth Biomed Eng 33:e2842).

The systemic and the pulmonary circulation are each a chain of lumped compartments (compliance C, resistance R,
inertance L) between the four heart chambers; the atria are time-varying elastances, the valves are pressure
dependent resistances, and the ventricles are either time-varying elastances (the 0D-only heart) or the cavities of
the 3D solid whose pressures are the Lagrange multipliers of the volume constraint V_3D(u) = V_0D.

Model state ``x`` (18 entries, this order; units mm^3, kPa, mm^3/s)::

     0 V_at_l     left atrial volume              9 q_ven_sys  systemic venous flow (into the RA)
     1 q_mv       mitral valve flow (q_v,in^l)    10 V_at_r     right atrial volume
     2 V_v_l      LV volume                       11 q_tv       tricuspid valve flow (q_v,in^r)
     3 q_av       aortic valve flow (q_v,out^l)   12 V_v_r      RV volume
     4 p_ar_sys   aortic root pressure            13 q_pv       pulmonary valve flow (q_v,out^r)
     5 q_arp_sys  flow through the root impedance 14 p_ar_pul   pulmonary arterial pressure
     6 p_ard_sys  systemic arterial pressure      15 q_ar_pul   pulmonary arterial flow
     7 q_ar_sys   systemic arterial flow          16 p_ven_pul  pulmonary venous pressure
     8 p_ven_sys  systemic venous pressure        17 q_ven_pul  pulmonary venous flow (into the LA)

This is Hirschvogel's variable order with the four chamber *volumes* as unknowns (a 0D elastance chamber has
p = E(t) (V - V_u)). Every equation is written as

    d/dt g_i(x) + f_i(x, t) = 0,     g_i(x) = m_i x_i,

with m_i = 1 for a chamber volume, m_i = C for a vessel pressure (g = C p = stressed vessel volume), m_i = L for a
flow through an inertance, and m_i = 0 for the algebraic rows (valve laws q = (p_up - p_down) / R(dp), the
zero-volume aortic root node q_av = q_arp, momentum balances without inertance). What is time-differentiated is
therefore always a compartment volume (or a momentum), and the discrete scheme conserves blood volume exactly:
summed over all compartments the flows cancel, so the total volume of a converged step equals the previous one to
round-off (the volume balances are linear and Newton's last update is a full step). Flows are positive in the
forward direction; a chamber's SPEC flux is Q = -dV/dt = q_out - q_in.

One-step-theta time integration (SPEC 7; ``theta = 0.5``, the very first step backward Euler, ``theta = 1``):

    m_i (x_i^{n+1} - x_i^n) / dt + theta f_i(x^{n+1}, t_{n+1}) + (1 - theta) f_i(x^n, t_n) = 0   (m_i > 0)
    f_i(x^{n+1}, t_{n+1}) = 0                                                                    (m_i = 0)

solved by Newton's method with the exact analytic Jacobian. Enforcing the algebraic rows at t_{n+1} (rather than
theta-averaging them) keeps them exact at every step, so the valve flows never oscillate about their constraint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
import math
from typing import Literal

import numpy as np
from scipy.special import expit

from heartpatch.errors import ConfigError, ConvergenceError, SolverError
from heartpatch.units import MMHG_TO_KPA

# --------------------------------------------------------------------------------------------------------------------
# state layout
# --------------------------------------------------------------------------------------------------------------------

STATE_NAMES: tuple[str, ...] = (
    "V_at_l",
    "q_mv",
    "V_v_l",
    "q_av",
    "p_ar_sys",
    "q_arp_sys",
    "p_ard_sys",
    "q_ar_sys",
    "p_ven_sys",
    "q_ven_sys",
    "V_at_r",
    "q_tv",
    "V_v_r",
    "q_pv",
    "p_ar_pul",
    "q_ar_pul",
    "p_ven_pul",
    "q_ven_pul",
)
"""Names of the 18 state entries, in order (see the module docstring)."""

IDX: dict[str, int] = {name: i for i, name in enumerate(STATE_NAMES)}
N_STATE = len(STATE_NAMES)

(
    V_AT_L,
    Q_MV,
    V_V_L,
    Q_AV,
    P_AR_SYS,
    Q_ARP_SYS,
    P_ARD_SYS,
    Q_AR_SYS,
    P_VEN_SYS,
    Q_VEN_SYS,
    V_AT_R,
    Q_TV,
    V_V_R,
    Q_PV,
    P_AR_PUL,
    Q_AR_PUL,
    P_VEN_PUL,
    Q_VEN_PUL,
) = range(N_STATE)

PRESSURE_NAMES: tuple[str, ...] = (
    "p_at_l",
    "p_v_l",
    "p_ar_sys",
    "p_ard_sys",
    "p_ven_sys",
    "p_at_r",
    "p_v_r",
    "p_ar_pul",
    "p_ven_pul",
)
"""Compartment pressures reported by :meth:`SysPulModel.pressures` (kPa)."""

VOLUME_NAMES: tuple[str, ...] = (
    "V_at_l",
    "V_v_l",
    "V_ar_sys",
    "V_ven_sys",
    "V_at_r",
    "V_v_r",
    "V_ar_pul",
    "V_ven_pul",
)
"""Compartment volumes reported by :meth:`SysPulModel.volumes` (mm^3, including the unstressed volumes)."""

FLOW_NAMES: tuple[str, ...] = (
    "q_mv",
    "q_av",
    "q_arp_sys",
    "q_ar_sys",
    "q_ven_sys",
    "q_tv",
    "q_pv",
    "q_ar_pul",
    "q_ven_pul",
)
"""Flows reported by :meth:`SysPulModel.flows` (mm^3/s, positive in the forward direction)."""

VentricleMode = Literal["elastance", "coupled"]


# --------------------------------------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------------------------------------

_R_AR_SYS = 120.0e-6  # kPa s / mm^3
_R_AR_PUL = _R_AR_SYS / 8.0
_C_AR_SYS = 1.0311433159 / _R_AR_SYS  # tau_ar,sys / R_ar,sys   [mm^3 / kPa]
_C_AR_PUL = 0.3 / _R_AR_PUL  # tau_ar,pul / R_ar,pul


@dataclass(frozen=True)
class SysPulParameters:
    """Parameters of the syspul model, SPEC section 7 defaults (Hirschvogel's published demos).

    Units (kg-mm-s): pressure kPa, volume mm^3, flow mm^3/s, resistance R and impedance Z kPa s/mm^3, compliance C
    mm^3/kPa, inertance L kPa s^2/mm^3, elastance E kPa/mm^3, time s.
    """

    # systemic circulation: root impedance Z (with optional root inertance I), arterial C-R-L, venous C-R-L
    R_ar_sys: float = _R_AR_SYS
    C_ar_sys: float = _C_AR_SYS
    Z_ar_sys: float = _R_AR_SYS / 20.0
    I_ar_sys: float = 0.0
    L_ar_sys: float = 0.667e-6
    R_ven_sys: float = _R_AR_SYS / 5.0
    C_ven_sys: float = 30.0 * _C_AR_SYS
    L_ven_sys: float = 0.0
    # pulmonary circulation: arterial and venous C-R-L (no root node)
    R_ar_pul: float = _R_AR_PUL
    C_ar_pul: float = _C_AR_PUL
    L_ar_pul: float = 0.0
    R_ven_pul: float = _R_AR_PUL
    C_ven_pul: float = 2.5 * _C_AR_PUL
    L_ven_pul: float = 0.0
    # atrial elastances [kPa/mm^3]
    E_at_max_l: float = 2.9e-5
    E_at_min_l: float = 9.0e-6
    E_at_max_r: float = 1.8e-5
    E_at_min_r: float = 8.0e-6
    # 0D-ventricle elastances (only for ventricles="elastance")
    E_v_max_l: float = 30.0e-5
    E_v_min_l: float = 12.0e-6
    E_v_max_r: float = 20.0e-5
    E_v_min_r: float = 10.0e-6
    # valve resistances (all four valves): open R_min, closed R_max
    R_valve_min: float = 1.0e-6
    R_valve_max: float = 10.0
    # timing [s]: end of diastole, end of systole, cycle length
    t_ed: float = 0.2
    t_es: float = 0.53
    T: float = 1.0
    # unstressed volumes [mm^3]
    V_at_l_u: float = 5.0e3
    V_at_r_u: float = 4.0e3
    V_v_l_u: float = 10.0e3
    V_v_r_u: float = 8.0e3
    V_ar_sys_u: float = 611.0e3
    V_ar_pul_u: float = 123.0e3
    V_ven_sys_u: float = 2596.0e3
    V_ven_pul_u: float = 120.0e3
    # initial pressures [kPa] (flows start at 0)
    p_at_l_0: float = 0.59995
    p_v_l_0: float = 0.59995
    p_ar_sys_0: float = 9.68378
    p_ven_sys_0: float = 2.13316
    p_at_r_0: float = 0.093326
    p_v_r_0: float = 0.093326
    p_ar_pul_0: float = 3.22793
    p_ven_pul_0: float = 1.59987

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
                raise ConfigError(f"circulation parameter '{f.name}' must be a finite number, got {v!r}")
        positive = (
            "R_ar_sys",
            "C_ar_sys",
            "Z_ar_sys",
            "R_ven_sys",
            "C_ven_sys",
            "R_ar_pul",
            "C_ar_pul",
            "R_ven_pul",
            "C_ven_pul",
            "E_at_min_l",
            "E_at_min_r",
            "E_v_min_l",
            "E_v_min_r",
            "R_valve_min",
            "R_valve_max",
            "t_ed",
            "T",
        )
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"circulation parameter '{name}' must be > 0, got {getattr(self, name)!r}")
        for name in (
            "I_ar_sys",
            "L_ar_sys",
            "L_ven_sys",
            "L_ar_pul",
            "L_ven_pul",
            "V_at_l_u",
            "V_at_r_u",
            "V_v_l_u",
            "V_v_r_u",
            "V_ar_sys_u",
            "V_ar_pul_u",
            "V_ven_sys_u",
            "V_ven_pul_u",
        ):
            if getattr(self, name) < 0.0:
                raise ConfigError(f"circulation parameter '{name}' must be >= 0, got {getattr(self, name)!r}")
        for ch in ("at_max_l", "at_max_r", "v_max_l", "v_max_r"):
            hi, lo = f"E_{ch}", f"E_{ch}".replace("max", "min")
            if getattr(self, hi) < getattr(self, lo):
                raise ConfigError(
                    f"circulation parameter '{hi}' ({getattr(self, hi)}) must be >= '{lo}' ({getattr(self, lo)})"
                )
        if self.R_valve_max <= self.R_valve_min:
            raise ConfigError(
                f"circulation parameter 'R_valve_max' ({self.R_valve_max}) must be > 'R_valve_min' ({self.R_valve_min})"
            )
        if not (self.t_ed < self.t_es < self.T):
            raise ConfigError(
                f"circulation parameters 't_ed', 't_es', 'T' must satisfy 0 < t_ed < t_es < T, "
                f"got t_ed={self.t_ed}, t_es={self.t_es}, T={self.T}"
            )
        if 2.0 * self.t_ed > self.T:
            raise ConfigError(f"circulation parameter 't_ed' ({self.t_ed}): the atrial twitch [0, 2 t_ed] exceeds T")
        if self.t_ed + 1.8 * (self.t_es - self.t_ed) > self.T * (1.0 + 1e-12):
            raise ConfigError(
                f"circulation parameter 't_es' ({self.t_es}): the ventricular twitch [t_ed, t_ed + 1.8 (t_es - t_ed)]"
                f" exceeds T={self.T}"
            )

    @classmethod
    def from_dict(cls, values: dict) -> SysPulParameters:
        """Defaults overridden by ``values``; an unknown key raises :class:`ConfigError` listing the allowed ones."""
        allowed = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - allowed)
        if unknown:
            raise ConfigError(
                f"unknown circulation parameter(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}"
            )
        return cls(**{k: float(v) for k, v in values.items()})

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


# --------------------------------------------------------------------------------------------------------------------
# activation and valves
# --------------------------------------------------------------------------------------------------------------------


def y_at(t, t_ed: float, T: float):
    """Atrial activation, SPEC 7: y = 0.5 (1 - cos(2 pi t_m / (2 t_ed))) on [0, 2 t_ed], else 0; t_m = t mod T."""
    t_m = np.mod(t, T)
    y = 0.5 * (1.0 - np.cos(2.0 * np.pi * t_m / (2.0 * t_ed)))
    return np.where(t_m <= 2.0 * t_ed, y, 0.0)


def y_v(t, t_ed: float, t_es: float, T: float):
    """0D-ventricle activation, SPEC 7: y = 0.5 (1 - cos(2 pi (t_m - t_ed) / (1.8 (t_es - t_ed)))) on
    [t_ed, t_ed + 1.8 (t_es - t_ed)], else 0; t_m = t mod T."""
    t_m = np.mod(t, T)
    duration = 1.8 * (t_es - t_ed)
    y = 0.5 * (1.0 - np.cos(2.0 * np.pi * (t_m - t_ed) / duration))
    return np.where((t_m >= t_ed) & (t_m <= t_ed + duration), y, 0.0)


def elastance(y, E_min: float, E_max: float):
    """Time-varying elastance E = (E_max - E_min) y + E_min [kPa/mm^3] for an activation y in [0, 1] (SPEC 7)."""
    return (E_max - E_min) * y + E_min


@dataclass(frozen=True)
class ValveLaw:
    """Pressure-dependent valve resistance, SPEC 7: q = dp / R(dp), dp = p_up - p_down.

    ``kind="diode"``: R = R_min if dp > 0 (open) else R_max (closed, also at dp = 0) - piecewise linear; Newton
    with the exact Jacobian converges in a few iterations, but can chatter when a valve sits at its switching point.
    ``kind="smooth"``: R(dp) = R_min + (R_max - R_min) (1 - tanh(dp / eps)) / 2, a tanh blend of the two
    resistances (eps in kPa). q(dp) stays monotone; R reaches R_max for dp < -2 eps and R_min only for
    dp > 0.5 ln(R_max / R_min) eps (about 8 eps for the default resistances), so eps should be small compared to
    the transvalvular pressure drops of interest (default 1e-3 kPa = 0.0075 mmHg).
    """

    kind: Literal["diode", "smooth"] = "diode"
    eps: float = 1.0e-3

    def __post_init__(self):
        if self.kind not in ("diode", "smooth"):
            raise ConfigError(f"valve law '{self.kind}' is unknown; allowed: diode, smooth")
        if not (np.isfinite(self.eps) and self.eps > 0.0):
            raise ConfigError(f"valve law 'eps' must be > 0 (kPa), got {self.eps!r}")

    def flow(self, dp: float, R_min: float, R_max: float) -> tuple[float, float]:
        """Valve flow q = dp / R(dp) [mm^3/s] and its derivative dq/d(dp) for a pressure drop dp [kPa]."""
        if self.kind == "diode":
            R = R_min if dp > 0.0 else R_max
            return dp / R, 1.0 / R
        s = _one_minus_tanh(dp / self.eps)
        R = R_min + 0.5 * (R_max - R_min) * s
        dR = -0.5 * (R_max - R_min) * s * (2.0 - s) / self.eps  # 1 - tanh^2 = s (2 - s)
        return dp / R, (R - dp * dR) / (R * R)

    def resistance(self, dp, R_min: float, R_max: float):
        """R(dp) [kPa s/mm^3] for pressure drops dp [kPa] (vectorized)."""
        dp = np.asarray(dp, dtype=float)
        if self.kind == "diode":
            return np.where(dp > 0.0, R_min, R_max)
        return R_min + 0.5 * (R_max - R_min) * (2.0 * expit(-2.0 * dp / self.eps))


def _one_minus_tanh(x: float) -> float:
    """1 - tanh(x) = 2 / (1 + e^{2x}) without the cancellation of 1 - tanh(x) for large x (the open valve)."""
    if x >= 0.0:
        e = math.exp(-2.0 * x)
        return 2.0 * e / (1.0 + e)
    return 2.0 / (1.0 + math.exp(2.0 * x))


# --------------------------------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CoupledStepResult:
    """One 0D step with prescribed ventricular pressures (the 3D solid's Lagrange multipliers).

    Attributes
    ----------
    state_np1 : (18,) 0D state at t_{n+1}.
    V_v : (2,) 0D ventricular volumes [V_v_l, V_v_r] at t_{n+1} [mm^3], from the theta-weighted flux balance.
    dV_dp : (2, 2) exact sensitivities dV_v[i] / dp_v[j] [mm^3/kPa] of the converged 0D step.
    newton_iterations : Newton iterations the 0D solve used.
    """

    state_np1: np.ndarray
    V_v: np.ndarray
    dV_dp: np.ndarray
    newton_iterations: int


class SysPulModel:
    """The closed-loop syspul circulation (SPEC 7) with one-step-theta time stepping.

    Parameters
    ----------
    params : SysPulParameters, defaults to the SPEC values.
    valve : ValveLaw for all four valves (default: diode).
    ventricles : ``"elastance"`` - 0D ventricles p_v = E_v(t) (V_v - V_v,u) (the 0D-only heart);
        ``"coupled"`` - the ventricular pressures p_v = (p_v_l, p_v_r) [kPa] are given at every step (they are the
        Lagrange multipliers of the 3D solid) and the 0D ventricular volumes follow from the flux balance.
    newton_tol : Newton stops when every increment satisfies |dx_i| <= newton_tol (|x_i| + s_i), with the scales
        s = 1e3 mm^3 (volumes), 0.1 kPa (pressures), 1e3 mm^3/s (flows).
    newton_max_iter : iteration budget; exceeding it raises :class:`ConvergenceError`.
    """

    def __init__(
        self,
        params: SysPulParameters | None = None,
        valve: ValveLaw | None = None,
        ventricles: VentricleMode = "elastance",
        newton_tol: float = 1e-9,
        newton_max_iter: int = 30,
        ventricle_activation=None,
    ):
        if ventricles not in ("elastance", "coupled"):
            raise ConfigError(f"circulation 'ventricles' mode '{ventricles}' is unknown; allowed: elastance, coupled")
        self.params = params if params is not None else SysPulParameters()
        self.valve = valve if valve is not None else ValveLaw()
        self.ventricles = ventricles
        self.newton_tol = float(newton_tol)
        self.newton_max_iter = int(newton_max_iter)
        #: elastance ventricles: ``t -> (y_LV, y_RV)`` in [0, 1] instead of the SPEC 7 y_v(t) (e.g. the shape of a
        #: 3D heart's own activation, for a surrogate of it: :func:`heartpatch.surrogate.fitted_surrogate`)
        self.ventricle_activation = ventricle_activation
        P = self.params
        # m_i of g_i = m_i x_i: what is time-differentiated in row i (0 marks an algebraic row)
        m = np.zeros(N_STATE)
        m[[V_AT_L, V_V_L, V_AT_R, V_V_R]] = 1.0
        m[Q_ARP_SYS], m[P_ARD_SYS], m[Q_AR_SYS] = P.I_ar_sys, P.C_ar_sys, P.L_ar_sys
        m[P_VEN_SYS], m[Q_VEN_SYS] = P.C_ven_sys, P.L_ven_sys
        m[P_AR_PUL], m[Q_AR_PUL], m[P_VEN_PUL], m[Q_VEN_PUL] = P.C_ar_pul, P.L_ar_pul, P.C_ven_pul, P.L_ven_pul
        self.m = m
        self.differential = m > 0.0
        # Newton increment scales
        s = np.full(N_STATE, 1.0e3)
        s[[P_AR_SYS, P_ARD_SYS, P_VEN_SYS, P_AR_PUL, P_VEN_PUL]] = 0.1
        self._scale = s
        # row scaling of the line-search merit: momentum rows (kPa) divided by their resistance -> mm^3/s
        D = np.ones(N_STATE)
        D[Q_ARP_SYS], D[Q_AR_SYS], D[Q_VEN_SYS] = 1.0 / P.Z_ar_sys, 1.0 / P.R_ar_sys, 1.0 / P.R_ven_sys
        D[Q_AR_PUL], D[Q_VEN_PUL] = 1.0 / P.R_ar_pul, 1.0 / P.R_ven_pul
        self._merit_scale = D

    @property
    def coupled(self) -> bool:
        return self.ventricles == "coupled"

    def valve_event(self, x_prev, x_n, x_np1, dt_prev: float, dt: float) -> tuple[bool, float | None]:
        """Whether a valve opened or closed in the step t_n -> t_n + dt, and, for an opening, where, as a fraction
        of dt.

        A valve is open while its flow is positive (either valve law). An opening makes the valve flow jump (the
        ventricle joins its outflow or inflow compartment), a closure at the onset of contraction stops an inflow
        within a fraction of a step; a step across either integrates a kink to first order only. The opening time
        is found by extrapolating the valve's closed-side pressure drop ``dp = q R_max`` linearly from ``t_{n-1}``,
        ``t_n`` (states ``x_prev``, ``x_n``, ``dt_prev`` apart) to zero, at most 1; None where it says nothing
        (the drop not rising) and for a closure (its open side, ``dp = q R_min``, is flat).
        """
        R, found, event, closure = self.params.R_valve_max, [], False, False
        for i in (Q_MV, Q_AV, Q_TV, Q_PV):
            was_open, is_open = x_n[i] > 0.0, x_np1[i] > 0.0
            if was_open == is_open:
                continue
            event, closure = True, closure or was_open
            if is_open and x_prev is not None and (rate := R * (x_n[i] - x_prev[i]) / dt_prev) > 0.0:
                found.append(min(-R * x_n[i] / rate / dt, 1.0))
        return event, (min(found) if found and not closure else None)

    # ---------------------------------------------------------------- chambers
    def elastances(self, t):
        """(E_at_l, E_at_r, E_v_l, E_v_r)(t) [kPa/mm^3], SPEC 7 (E_v only meaningful in elastance mode)."""
        P = self.params
        ya = y_at(t, P.t_ed, P.T)
        if self.ventricle_activation is None:
            y_l = y_r = y_v(t, P.t_ed, P.t_es, P.T)
        else:
            y_l, y_r = self.ventricle_activation(t)
        return (
            elastance(ya, P.E_at_min_l, P.E_at_max_l),
            elastance(ya, P.E_at_min_r, P.E_at_max_r),
            elastance(y_l, P.E_v_min_l, P.E_v_max_l),
            elastance(y_r, P.E_v_min_r, P.E_v_max_r),
        )

    def _check_p_v(self, p_v):
        if self.coupled:
            if p_v is None:
                raise ValueError("ventricles='coupled' needs the ventricular pressures p_v = (p_v_l, p_v_r) [kPa]")
            p_v = np.asarray(p_v, dtype=float)
            if p_v.shape[-1] != 2:
                raise ValueError(f"p_v must have 2 entries (LV, RV), got shape {p_v.shape}")
            return p_v
        if p_v is not None:
            raise ValueError("p_v is given, but ventricles='elastance' computes the ventricular pressures itself")
        return None

    def initial_state(self, V_v=None) -> np.ndarray:
        """The SPEC initial state at t = 0: the given initial pressures, all flows 0.

        Chamber volumes are V = p_0 / E_min + V_u (at t = 0 every activation is 0). ``V_v`` = (V_v_l, V_v_r) [mm^3]
        overrides the ventricular volumes (in coupled mode: the 3D cavity volumes of the reference configuration).
        """
        P = self.params
        x = np.zeros(N_STATE)
        x[V_AT_L] = P.p_at_l_0 / P.E_at_min_l + P.V_at_l_u
        x[V_AT_R] = P.p_at_r_0 / P.E_at_min_r + P.V_at_r_u
        x[V_V_L] = P.p_v_l_0 / P.E_v_min_l + P.V_v_l_u
        x[V_V_R] = P.p_v_r_0 / P.E_v_min_r + P.V_v_r_u
        if V_v is not None:
            x[V_V_L], x[V_V_R] = np.asarray(V_v, dtype=float)
        x[P_AR_SYS] = x[P_ARD_SYS] = P.p_ar_sys_0
        x[P_VEN_SYS] = P.p_ven_sys_0
        x[P_AR_PUL] = P.p_ar_pul_0
        x[P_VEN_PUL] = P.p_ven_pul_0
        return x

    # ---------------------------------------------------------------- equations
    def _f(self, x: np.ndarray, t: float, p_v, jacobian: bool = True):
        """f(x, t) of d/dt g(x) + f(x, t) = 0 (rows as in the module docstring), df/dx and df/dp_v.

        Returns (f, F, B) with F = df/dx (18, 18) and B = df/dp_v (18, 2) (zeros in elastance mode); F, B are None
        if ``jacobian`` is False.
        """
        P, valve = self.params, self.valve
        R_lo, R_hi = P.R_valve_min, P.R_valve_max
        (
            V_at_l,
            q_mv,
            V_v_l,
            q_av,
            p_ar_sys,
            q_arp,
            p_ard,
            q_ar_sys,
            p_ven_sys,
            q_ven_sys,
            V_at_r,
            q_tv,
            V_v_r,
            q_pv,
            p_ar_pul,
            q_ar_pul,
            p_ven_pul,
            q_ven_pul,
        ) = x.tolist()
        E_at_l, E_at_r, E_v_l, E_v_r = (float(e) for e in self.elastances(t))

        # chamber pressures p = E (V - V_u); in coupled mode the ventricular ones are given
        p_at_l = E_at_l * (V_at_l - P.V_at_l_u)
        p_at_r = E_at_r * (V_at_r - P.V_at_r_u)
        if self.coupled:
            p_v_l, p_v_r = float(p_v[0]), float(p_v[1])
            dpvl_dV = dpvr_dV = 0.0
        else:
            p_v_l, dpvl_dV = E_v_l * (V_v_l - P.V_v_l_u), E_v_l
            p_v_r, dpvr_dV = E_v_r * (V_v_r - P.V_v_r_u), E_v_r

        # valve laws q = dp / R(dp)
        Q_mv, dQ_mv = valve.flow(p_at_l - p_v_l, R_lo, R_hi)
        Q_av, dQ_av = valve.flow(p_v_l - p_ar_sys, R_lo, R_hi)
        Q_tv, dQ_tv = valve.flow(p_at_r - p_v_r, R_lo, R_hi)
        Q_pv, dQ_pv = valve.flow(p_v_r - p_ar_pul, R_lo, R_hi)

        f = np.array(
            [
                q_mv - q_ven_pul,  # 0  LA:          dV_at_l/dt = q_ven_pul - q_mv
                q_mv - Q_mv,  # 1  mitral:      q_mv = Q(p_at_l - p_v_l)
                q_av - q_mv,  # 2  LV:          dV_v_l/dt = q_mv - q_av
                q_av - Q_av,  # 3  aortic:      q_av = Q(p_v_l - p_ar_sys)
                q_arp - q_av,  # 4  root node (no volume): q_arp = q_av
                P.Z_ar_sys * q_arp - (p_ar_sys - p_ard),  # 5  I_ar dq_arp/dt + Z_ar q_arp = p_ar - p_ard
                q_ar_sys - q_arp,  # 6  C_ar dp_ard/dt = q_arp - q_ar
                P.R_ar_sys * q_ar_sys - (p_ard - p_ven_sys),  # 7  L_ar dq_ar/dt + R_ar q_ar = p_ard - p_ven
                q_ven_sys - q_ar_sys,  # 8  C_ven dp_ven/dt = q_ar - q_ven
                P.R_ven_sys * q_ven_sys - (p_ven_sys - p_at_r),  # 9  L_ven dq_ven/dt + R_ven q_ven = p_ven - p_at_r
                q_tv - q_ven_sys,  # 10 RA:          dV_at_r/dt = q_ven_sys - q_tv
                q_tv - Q_tv,  # 11 tricuspid:   q_tv = Q(p_at_r - p_v_r)
                q_pv - q_tv,  # 12 RV:          dV_v_r/dt = q_tv - q_pv
                q_pv - Q_pv,  # 13 pulmonary:   q_pv = Q(p_v_r - p_ar_pul)
                q_ar_pul - q_pv,  # 14 C_ar,pul dp_ar,pul/dt = q_pv - q_ar,pul
                P.R_ar_pul * q_ar_pul - (p_ar_pul - p_ven_pul),  # 15 L dq/dt + R_ar,pul q_ar,pul = p_ar,pul - p_ven,pul
                q_ven_pul - q_ar_pul,  # 16 C_ven,pul dp_ven,pul/dt = q_ar,pul - q_ven,pul
                P.R_ven_pul * q_ven_pul - (p_ven_pul - p_at_l),  # 17 L dq/dt + R_ven,pul q_ven,pul = p_ven,pul - p_at_l
            ]
        )
        if not jacobian:
            return f, None, None

        F = np.zeros((N_STATE, N_STATE))
        F[0, Q_MV], F[0, Q_VEN_PUL] = 1.0, -1.0
        F[1, Q_MV], F[1, V_AT_L], F[1, V_V_L] = 1.0, -dQ_mv * E_at_l, dQ_mv * dpvl_dV
        F[2, Q_AV], F[2, Q_MV] = 1.0, -1.0
        F[3, Q_AV], F[3, V_V_L], F[3, P_AR_SYS] = 1.0, -dQ_av * dpvl_dV, dQ_av
        F[4, Q_ARP_SYS], F[4, Q_AV] = 1.0, -1.0
        F[5, Q_ARP_SYS], F[5, P_AR_SYS], F[5, P_ARD_SYS] = P.Z_ar_sys, -1.0, 1.0
        F[6, Q_AR_SYS], F[6, Q_ARP_SYS] = 1.0, -1.0
        F[7, Q_AR_SYS], F[7, P_ARD_SYS], F[7, P_VEN_SYS] = P.R_ar_sys, -1.0, 1.0
        F[8, Q_VEN_SYS], F[8, Q_AR_SYS] = 1.0, -1.0
        F[9, Q_VEN_SYS], F[9, P_VEN_SYS], F[9, V_AT_R] = P.R_ven_sys, -1.0, E_at_r
        F[10, Q_TV], F[10, Q_VEN_SYS] = 1.0, -1.0
        F[11, Q_TV], F[11, V_AT_R], F[11, V_V_R] = 1.0, -dQ_tv * E_at_r, dQ_tv * dpvr_dV
        F[12, Q_PV], F[12, Q_TV] = 1.0, -1.0
        F[13, Q_PV], F[13, V_V_R], F[13, P_AR_PUL] = 1.0, -dQ_pv * dpvr_dV, dQ_pv
        F[14, Q_AR_PUL], F[14, Q_PV] = 1.0, -1.0
        F[15, Q_AR_PUL], F[15, P_AR_PUL], F[15, P_VEN_PUL] = P.R_ar_pul, -1.0, 1.0
        F[16, Q_VEN_PUL], F[16, Q_AR_PUL] = 1.0, -1.0
        F[17, Q_VEN_PUL], F[17, P_VEN_PUL], F[17, V_AT_L] = P.R_ven_pul, -1.0, E_at_l

        B = np.zeros((N_STATE, 2))
        if self.coupled:
            B[1, 0], B[3, 0] = dQ_mv, -dQ_av
            B[11, 1], B[13, 1] = dQ_tv, -dQ_pv
        return f, F, B

    def _weights(self, theta: float):
        """Row weights of f at t_{n+1} and at t_n: (theta, 1 - theta) on differential rows, (1, 0) on algebraic ones."""
        if not 0.0 < theta <= 1.0:
            raise ConfigError(f"time-integration 'theta' must be in (0, 1], got {theta!r}")
        w1 = np.where(self.differential, theta, 1.0)
        return w1, 1.0 - w1

    def residual(self, x_np1, x_n, t_n: float, dt: float, theta: float = 0.5, p_v=None) -> np.ndarray:
        """One-step-theta residual r(x_{n+1}) of the step t_n -> t_n + dt (module docstring).

        ``p_v`` (coupled mode) is the pair of ventricular pressures at t_{n+1} [kPa]; no equation needs them at t_n
        (the valve laws are algebraic and enforced at t_{n+1}).
        """
        p_v = self._check_p_v(p_v)
        w1, w0 = self._weights(theta)
        f1, _, _ = self._f(np.asarray(x_np1, dtype=float), t_n + dt, p_v, jacobian=False)
        f0 = self._f_old(np.asarray(x_n, dtype=float), t_n)
        return self.m * (np.asarray(x_np1) - np.asarray(x_n)) / dt + w1 * f1 + w0 * f0

    def jacobian(self, x_np1, x_n, t_n: float, dt: float, theta: float = 0.5, p_v=None) -> np.ndarray:
        """Exact dr/dx_{n+1} of :meth:`residual`: diag(m) / dt + diag(w) df/dx."""
        p_v = self._check_p_v(p_v)
        w1, _ = self._weights(theta)
        _, F, _ = self._f(np.asarray(x_np1, dtype=float), t_n + dt, p_v)
        return np.diag(self.m / dt) + w1[:, None] * F

    def residual_p_v_derivative(self, x_np1, x_n, t_n: float, dt: float, theta: float = 0.5, p_v=None) -> np.ndarray:
        """Exact dr/dp_v (18, 2) of :meth:`residual` in coupled mode (only the four valve rows depend on p_v)."""
        if not self.coupled:
            raise ValueError("dr/dp_v exists only for ventricles='coupled'")
        p_v = self._check_p_v(p_v)
        w1, _ = self._weights(theta)
        _, _, B = self._f(np.asarray(x_np1, dtype=float), t_n + dt, p_v)
        return w1[:, None] * B

    def _f_old(self, x_n: np.ndarray, t_n: float) -> np.ndarray:
        """f(x_n, t_n) of the differential rows (the algebraic rows get weight 0 at t_n, so p_v(t_n) is not needed)."""
        if self.coupled:
            # the ventricular pressures enter only the (algebraic) valve rows, whose weight at t_n is 0
            f0, _, _ = self._f(x_n, t_n, (0.0, 0.0), jacobian=False)
            return np.where(self.differential, f0, 0.0)
        f0, _, _ = self._f(x_n, t_n, None, jacobian=False)
        return f0

    # ---------------------------------------------------------------- solvers
    def _solve_step(self, x_n, t_n, dt, theta, p_v, guess):
        """Newton's method with the exact Jacobian and a backtracking line search.

        The line search minimises the residual with the momentum rows divided by their resistance (all rows then
        measure flows, mm^3/s); it only damps the steps that would increase that norm, which happens when a smooth
        valve crosses the knee of its tanh blend. Convergence is judged on the full Newton increment, and the last
        step is always a full one, so the linear rows (the volume balances) hold to round-off at exit.
        """
        x_n = np.asarray(x_n, dtype=float)
        if x_n.shape != (N_STATE,):
            raise ValueError(f"state must have shape ({N_STATE},), got {x_n.shape}")
        if not dt > 0.0:
            raise ConfigError(f"time step 'dt' must be > 0, got {dt!r}")
        w1, w0 = self._weights(theta)
        t1 = t_n + dt
        rhs_old = -self.m * x_n / dt + w0 * self._f_old(x_n, t_n)  # the t_n part of the residual, fixed in Newton
        M_dt = np.diag(self.m / dt)
        D = self._merit_scale

        def res(x, jacobian):
            f1, F, _ = self._f(x, t1, p_v, jacobian)
            r = self.m * x / dt + w1 * f1 + rhs_old
            return r, (M_dt + w1[:, None] * F) if jacobian else None

        x = np.array(guess if guess is not None else x_n, dtype=float)
        r, J = res(x, True)
        for it in range(1, self.newton_max_iter + 1):
            try:
                dx = np.linalg.solve(J, -r)
            except np.linalg.LinAlgError as exc:
                raise SolverError(f"0D circulation: singular Jacobian at t = {t1:.6g} s") from exc
            if not np.all(np.isfinite(dx)):
                raise SolverError(f"0D circulation: NaN/Inf in the Newton increment at t = {t1:.6g} s")
            if np.all(np.abs(dx) <= self.newton_tol * (np.abs(x + dx) + self._scale)):
                return x + dx, it, w1
            phi0 = np.linalg.norm(D * r)
            lam = 1.0
            while lam >= 1.0e-3:
                r_try, _ = res(x + lam * dx, False)
                if np.linalg.norm(D * r_try) <= (1.0 - 1.0e-4 * lam) * phi0:
                    break
                lam *= 0.5
            else:  # no decrease along dx (round-off level): take the full Newton step
                lam = 1.0
            x = x + lam * dx
            r, J = res(x, True)
        hint = " (try the smooth valve law, --valve smooth)" if self.valve.kind == "diode" else ""
        raise ConvergenceError(
            f"0D circulation: Newton did not converge in {self.newton_max_iter} iterations at t = {t1:.6g} s{hint}"
        )

    def step(self, x_n, t_n: float, dt: float, theta: float = 0.5, p_v=None, guess=None) -> tuple[np.ndarray, int]:
        """Advance the state from t_n to t_n + dt; returns (x_{n+1}, Newton iterations).

        ``theta = 1`` (backward Euler) should be used for the very first step from an initial state, 0.5 afterwards.
        ``p_v`` are the ventricular pressures at t_{n+1} in coupled mode (use :meth:`coupled_step` to also get the
        volume sensitivities).
        """
        p_v = self._check_p_v(p_v)
        x, it, _ = self._solve_step(x_n, t_n, dt, theta, p_v, guess)
        return x, it

    def coupled_step(self, state_n, t_n: float, dt: float, p_v, theta: float = 0.5, guess=None) -> CoupledStepResult:
        """0D step for the monolithic 3D-0D coupling with the ventricular pressures p_v(t_{n+1}) given [kPa].

        The 0D unknowns are solved to convergence; the ventricular volumes at t_{n+1} then satisfy the flux balance
        V_v^{n+1} = V_v^n + dt [theta (q_in - q_out)^{n+1} + (1 - theta) (q_in - q_out)^n], and their sensitivity
        follows by implicit differentiation of the converged step system r(x, p_v) = 0:
        dx/dp_v = -(dr/dx)^{-1} dr/dp_v, dV_v/dp_v = its (V_v_l, V_v_r) rows. The 3D solver imposes V_3D(u) = V_v(p_v)
        with this 2x2 block in its bordered tangent. Use ``theta=1`` on the very first step.
        """
        if not self.coupled:
            raise ValueError("coupled_step needs a model built with ventricles='coupled'")
        p_v = self._check_p_v(p_v)
        x, it, w1 = self._solve_step(state_n, t_n, dt, theta, p_v, guess)
        _, F, B = self._f(x, t_n + dt, p_v)
        J = np.diag(self.m / dt) + w1[:, None] * F
        dx_dp = -np.linalg.solve(J, w1[:, None] * B)
        rows = [V_V_L, V_V_R]
        return CoupledStepResult(state_np1=x, V_v=x[rows].copy(), dV_dp=dx_dp[rows, :].copy(), newton_iterations=it)

    # ---------------------------------------------------------------- derived quantities
    def ventricular_pressures(self, x, t) -> np.ndarray:
        """(..., 2) ventricular pressures p_v = E_v(t) (V_v - V_v,u) [kPa] of the 0D elastance ventricles."""
        if self.coupled:
            raise ValueError("in coupled mode the ventricular pressures are inputs, not functions of the state")
        x = np.asarray(x, dtype=float)
        P = self.params
        _, _, E_v_l, E_v_r = self.elastances(np.asarray(t, dtype=float))
        return np.stack([E_v_l * (x[..., V_V_L] - P.V_v_l_u), E_v_r * (x[..., V_V_R] - P.V_v_r_u)], axis=-1)

    def pressures(self, x, t, p_v=None) -> dict[str, np.ndarray]:
        """Compartment pressures [kPa] (names :data:`PRESSURE_NAMES`) for states x (..., 18) at times t (...)."""
        x = np.asarray(x, dtype=float)
        P = self.params
        t = np.asarray(t, dtype=float)
        E_at_l, E_at_r, _, _ = self.elastances(t)
        if self.coupled:
            p_v = self._check_p_v(p_v)
        else:
            p_v = self.ventricular_pressures(x, t)
        return {
            "p_at_l": E_at_l * (x[..., V_AT_L] - P.V_at_l_u),
            "p_v_l": np.broadcast_to(p_v[..., 0], x.shape[:-1]).copy(),
            "p_ar_sys": x[..., P_AR_SYS],
            "p_ard_sys": x[..., P_ARD_SYS],
            "p_ven_sys": x[..., P_VEN_SYS],
            "p_at_r": E_at_r * (x[..., V_AT_R] - P.V_at_r_u),
            "p_v_r": np.broadcast_to(p_v[..., 1], x.shape[:-1]).copy(),
            "p_ar_pul": x[..., P_AR_PUL],
            "p_ven_pul": x[..., P_VEN_PUL],
        }

    def volumes(self, x) -> dict[str, np.ndarray]:
        """Compartment volumes V = C p + V_u (vessels) and the chamber volumes [mm^3] (names :data:`VOLUME_NAMES`)."""
        x = np.asarray(x, dtype=float)
        P = self.params
        return {
            "V_at_l": x[..., V_AT_L],
            "V_v_l": x[..., V_V_L],
            "V_ar_sys": P.C_ar_sys * x[..., P_ARD_SYS] + P.V_ar_sys_u,
            "V_ven_sys": P.C_ven_sys * x[..., P_VEN_SYS] + P.V_ven_sys_u,
            "V_at_r": x[..., V_AT_R],
            "V_v_r": x[..., V_V_R],
            "V_ar_pul": P.C_ar_pul * x[..., P_AR_PUL] + P.V_ar_pul_u,
            "V_ven_pul": P.C_ven_pul * x[..., P_VEN_PUL] + P.V_ven_pul_u,
        }

    def flows(self, x) -> dict[str, np.ndarray]:
        """Flows [mm^3/s] (names :data:`FLOW_NAMES`); valve flows are positive forward (Q = -dV/dt of the source)."""
        x = np.asarray(x, dtype=float)
        return {name: x[..., IDX[name]] for name in FLOW_NAMES}

    def total_blood_volume(self, x, t=None):
        """Total blood volume [mm^3]: the sum of all compartment volumes, V = C p + V_u for vessels.

        The chamber volumes are state entries, so the result does not depend on t (accepted for symmetry with
        pressure-based formulations). The aortic root node carries no volume.
        """
        return sum(self.volumes(x).values())

    def periodicity_error(self, x_end, x_prev_end, t_end: float, p_v_end=None, p_v_prev=None) -> float:
        """SPEC 7 periodicity error between two consecutive cycle-end states.

        The maximum over the compartment pressures (:data:`PRESSURE_NAMES`) and the four chamber volumes of
        |a - b| / max(|b|, s), with floors s = 1 mmHg for pressures and 1 mL for volumes (vessel volumes
        C p + V_u are not listed separately: their changes are those of the pressures, diluted by V_u).
        """
        a = self.pressures(x_end, t_end, p_v_end)
        b = self.pressures(x_prev_end, t_end, p_v_prev)
        err = max(abs(float(a[k]) - float(b[k])) / max(abs(float(b[k])), MMHG_TO_KPA) for k in PRESSURE_NAMES)
        for i in (V_AT_L, V_V_L, V_AT_R, V_V_R):
            err = max(err, abs(x_end[i] - x_prev_end[i]) / max(abs(x_prev_end[i]), 1.0e3))
        return float(err)


# --------------------------------------------------------------------------------------------------------------------
# integration over cycles
# --------------------------------------------------------------------------------------------------------------------


@dataclass
class CirculationResult:
    """Traces of a 0D run (solver units: s, kPa, mm^3, mm^3/s).

    Attributes
    ----------
    model : the model that produced them.
    t : (n,) times.
    states : (n, 18) states (order :data:`STATE_NAMES`).
    p_v : (n, 2) ventricular pressures (computed in elastance mode, prescribed in coupled mode).
    cycle_end_states : (n_cycles + 1, 18), the initial state first, then the state at the end of every cycle.
    periodicity_errors : (n_cycles,) error of each cycle end against the previous one (SPEC 7).
    n_cycles : number of cycles integrated.
    periodic : whether the last periodicity error is below ``tol``.
    tol : the periodicity tolerance used.
    steps_per_cycle : time steps per cycle.
    max_newton_iterations : the largest number of Newton iterations of any step.
    """

    model: SysPulModel
    t: np.ndarray
    states: np.ndarray
    p_v: np.ndarray
    cycle_end_states: np.ndarray
    periodicity_errors: np.ndarray
    n_cycles: int
    periodic: bool
    tol: float
    steps_per_cycle: int
    max_newton_iterations: int = 0
    _cache: dict = field(default_factory=dict, repr=False)

    def pressures(self) -> dict[str, np.ndarray]:
        """Pressure traces [kPa]."""
        if "p" not in self._cache:
            self._cache["p"] = self.model.pressures(self.states, self.t, self.p_v if self.model.coupled else None)
        return self._cache["p"]

    def volumes(self) -> dict[str, np.ndarray]:
        """Compartment volume traces [mm^3]."""
        return self.model.volumes(self.states)

    def flows(self) -> dict[str, np.ndarray]:
        """Flow traces [mm^3/s]."""
        return self.model.flows(self.states)

    def total_blood_volume(self) -> np.ndarray:
        """Total blood volume trace [mm^3]."""
        return self.model.total_blood_volume(self.states)

    def ventricle_metrics(self, k: int = -1, definition: str = "extrema") -> dict:
        """SPEC 9 metrics {"LV": VentricleMetrics, "RV": ...} over cycle k (default: the last one)."""
        from heartpatch.metrics import ventricle_metrics

        sl = self.cycle_slice(k)
        p, V, q = self.pressures(), self.volumes(), self.flows()
        t = self.t[sl]
        return {
            "LV": ventricle_metrics(t, p["p_v_l"][sl], V["V_v_l"][sl], q["q_mv"][sl], q["q_av"][sl], definition),
            "RV": ventricle_metrics(t, p["p_v_r"][sl], V["V_v_r"][sl], q["q_tv"][sl], q["q_pv"][sl], definition),
        }

    def cycle_slice(self, k: int = -1) -> slice:
        """Sample range of cycle k (0-based; negative counts from the end), both end points included."""
        k = k % self.n_cycles
        return slice(k * self.steps_per_cycle, (k + 1) * self.steps_per_cycle + 1)


def integrate(
    model: SysPulModel,
    state0,
    t0: float = 0.0,
    dt: float = 1.0e-3,
    n_cycles: int | None = None,
    until_periodic: bool = False,
    tol: float = 1.0e-3,
    max_cycles: int = 100,
    p_v: Callable[[float], np.ndarray] | None = None,
    on_cycle: Callable[[int, float], None] | None = None,
) -> CirculationResult:
    """Integrate whole cardiac cycles with the one-step-theta scheme (theta = 1 for the first step, then 0.5).

    Parameters
    ----------
    model : the syspul model.
    state0 : (18,) state at t0 (e.g. ``model.initial_state()``).
    t0 : start time [s]; cycles end at t0 + k T.
    dt : time step [s]; T / dt must be an integer.
    n_cycles : number of cycles to run (without ``until_periodic``), or ``None``.
    until_periodic : run until the periodicity error (SPEC 7) drops below ``tol``, at most ``max_cycles``
        (or ``n_cycles`` if given) cycles. Not reaching it is not an error: check ``result.periodic``.
    tol : periodicity tolerance (relative, default 1e-3).
    p_v : coupled mode only: t -> (p_v_l, p_v_r) [kPa], the prescribed ventricular pressures.
    on_cycle : called as on_cycle(cycle_number, periodicity_error) after every cycle (progress output).
    """
    P = model.params
    if not dt > 0.0:
        raise ConfigError(f"time step 'dt' must be > 0, got {dt!r}")
    steps = int(round(P.T / dt))
    if steps < 1 or abs(steps * dt - P.T) > 1e-9 * P.T:
        raise ConfigError(f"time step 'dt' = {dt} must divide the cycle length T = {P.T} s into whole steps")
    if until_periodic:
        limit = int(n_cycles) if n_cycles is not None else int(max_cycles)
    elif n_cycles is None:
        raise ConfigError("give 'n_cycles' or set 'until_periodic'")
    else:
        limit = int(n_cycles)
    if limit < 1:
        raise ConfigError(f"number of cycles must be >= 1, got {limit}")
    if not tol > 0.0:
        raise ConfigError(f"periodicity tolerance 'tol' must be > 0, got {tol!r}")
    if model.coupled and p_v is None:
        raise ConfigError("coupled-mode integration needs the prescribed ventricular pressures p_v(t)")
    if not model.coupled and p_v is not None:
        raise ConfigError("p_v(t) is only used with ventricles='coupled'")

    x = np.array(state0, dtype=float)
    pv_of = (lambda t: np.asarray(p_v(t), dtype=float)) if model.coupled else (model.ventricular_pressures)
    pv_now = pv_of(t0) if model.coupled else pv_of(x, t0)
    t_list, x_list, pv_list = [t0], [x.copy()], [np.asarray(pv_now, dtype=float)]
    ends, errors = [x.copy()], []
    max_it = 0
    periodic = False
    n_done = 0
    for cycle in range(1, limit + 1):
        for k in range(steps):
            n = (cycle - 1) * steps + k
            t_n = t0 + n * dt
            t_np1 = t0 + (n + 1) * dt
            theta = 1.0 if n == 0 else 0.5
            if model.coupled:
                pv_np1 = pv_of(t_np1)
                x, it = model.step(x, t_n, dt, theta, p_v=pv_np1, guess=x)
            else:
                x, it = model.step(x, t_n, dt, theta, guess=x)
                pv_np1 = pv_of(x, t_np1)
            max_it = max(max_it, it)
            t_list.append(t_np1)
            x_list.append(x.copy())
            pv_list.append(np.asarray(pv_np1, dtype=float))
        t_end = t0 + cycle * steps * dt
        pv_prev = pv_list[-1 - steps] if model.coupled else None
        err = model.periodicity_error(x, ends[-1], t_end, pv_list[-1] if model.coupled else None, pv_prev)
        ends.append(x.copy())
        errors.append(err)
        n_done = cycle
        periodic = err < tol
        if on_cycle is not None:
            on_cycle(cycle, err)
        if until_periodic and periodic:
            break

    return CirculationResult(
        model=model,
        t=np.asarray(t_list),
        states=np.asarray(x_list),
        p_v=np.asarray(pv_list),
        cycle_end_states=np.asarray(ends),
        periodicity_errors=np.asarray(errors),
        n_cycles=n_done,
        periodic=bool(periodic),
        tol=float(tol),
        steps_per_cycle=steps,
        max_newton_iterations=max_it,
    )
