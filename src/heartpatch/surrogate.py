"""The 0D surrogate of the 3D ventricles that brings a coupled run to its periodic state sooner (SPEC 7).

Two pieces of plain numerics, used by :class:`heartpatch.heartbeat.CoupledHeartbeat`: a time-varying elastance
fitted to a 3D ventricle's pressure-volume points (the PV prefit before the first beat), and the fixed point of
the defect-corrected surrogate cycle map between beats (output space mapping: a quasi-Newton step on the cycle
map with the surrogate's Jacobian and multi-secant corrections).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from heartpatch.circulation import SysPulModel, integrate, y_v
from heartpatch.metrics import REPORTED

#: what activates a surrogate's elastance ventricles (:func:`fitted_surrogate`)
SURROGATE_ACTIVATIONS = ("activation", "syspul")


def fit_elastance(t, p, V, y) -> tuple[float, float, float]:
    """Fit a time-varying elastance ``p = (E_min + (E_max - E_min) y(t)) (V - V_u)`` to a 3D ventricle's beat.

    Least squares in (E_min, E_max, V_u) [kPa/mm^3, kPa/mm^3, mm^3], started from the linear fit of
    ``p = E_min V + dE y V + c0 + c1 y``. Used to warm-start the circulation (SPEC 7 periodic state).
    """
    from scipy.optimize import least_squares

    t, p, V, y = (np.asarray(a, dtype=float) for a in (t, p, V, y))
    A = np.column_stack([V, y * V, np.ones_like(V), y])
    c, *_ = np.linalg.lstsq(A, p, rcond=None)
    E_min0 = max(c[0], 1e-9)
    E_max0 = max(c[0] + c[1], 2 * E_min0)
    V_u0 = -c[2] / E_min0 if abs(c[0]) > 1e-12 else float(V.min()) * 0.5
    V_u0 = float(np.clip(V_u0, 0.0, V.min()))

    def r(x):
        E_min, E_max, V_u = x
        return (E_min + (E_max - E_min) * y) * (V - V_u) - p

    sol = least_squares(r, [E_min0, E_max0, V_u0], bounds=([1e-10, 1e-10, 0.0], [np.inf, np.inf, V.min()]))
    return tuple(float(v) for v in sol.x)


def activation_shape(activation, chamber: str):
    """``t -> alpha(t) / max alpha`` of one ventricle of an :class:`~heartpatch.activation.ActivationTable`
    (periodic, vectorised): the 3D heart's own activation as an elastance's y(t) in [0, 1]."""
    t_tab, a = np.asarray(activation.t, dtype=float), np.asarray(activation.alpha[chamber], dtype=float)
    peak = float(a.max()) if a.max() > 0 else 1.0

    def y(t):
        return np.interp(np.mod(t, activation.T), t_tab, a, period=activation.T) / peak

    return y


def fitted_surrogate(circ, activation, result, fits=None, shape: str = "syspul") -> SysPulModel:
    """A 0D-only model of the closed loop ``circ`` whose ventricles are time-varying elastances of a 3D heart.

    ``fits``: ``{"LV": (E_min, E_max, V_u), "RV": ...}``, else fitted (:func:`fit_elastance`) to the last cycle of
    ``result`` (a :class:`~heartpatch.heartbeat.HeartbeatResult`). ``shape`` = "syspul" (default): SPEC 7's y_v(t)
    of the 0D heart, whose timing differs from a calibrated alpha(t) (the RV fit then comes out with V_u = 0);
    "activation": each ventricle's y(t) is the shape of the 3D heart's ``activation`` (:func:`activation_shape`), in
    the fit and in the model, so the elastance contracts when the 3D heart does (a fibrotic heart started from the
    healthy state then reaches 1e-3 one beat sooner, benchmarks/results/periodic_start_coarse.md).
    """
    if shape not in SURROGATE_ACTIVATIONS:
        raise ValueError(f"surrogate activation must be one of {SURROGATE_ACTIVATIONS}, got {shape!r}")
    P = circ.params
    y = {c: activation_shape(activation, c) for c in ("LV", "RV")} if shape == "activation" else None
    if fits is None:
        i0 = result.cycle_start_index[-1]
        t = np.asarray(result.t[i0:]) - result.t[i0]
        fits = {}
        for c in ("LV", "RV"):
            y_c = y_v(t, P.t_ed, P.t_es, P.T) if y is None else y[c](t)
            fits[c] = fit_elastance(t, result.p[c][i0:], result.V3d[c][i0:], y_c)
    params = dataclasses.replace(
        P,
        E_v_min_l=fits["LV"][0],
        E_v_max_l=fits["LV"][1],
        V_v_l_u=fits["LV"][2],
        E_v_min_r=fits["RV"][0],
        E_v_max_r=fits["RV"][1],
        V_v_r_u=fits["RV"][2],
    )
    shape_of = None if y is None else (lambda t: (y["LV"](t), y["RV"](t)))
    model = SysPulModel(params=params, valve=circ.valve, ventricles="elastance", ventricle_activation=shape_of)
    model.fits = fits
    return model


def corrected_fixed_point(S, y_k, z_k, history=(), change=None, tol: float = 1e-9, max_cycles: int = 200):
    """Fixed point of the defect-corrected surrogate cycle map ``y -> S(y) + d_k + B (y - y_k)``.

    ``d_k = z_k - S(y_k)`` is the defect of the surrogate ``S`` at the last cycle (``z_k = F(y_k)``, the
    expensive map); ``B`` is the least-squares multi-secant fit, in components scaled by ``|z_k|``, of the
    defect changes ``(z_j - S(y_j)) - d_k`` over ``y_j - y_k`` for the earlier cycles ``history`` (pairs
    ``(y_j, z_j)``; none: ``B = 0``). Solved by fixed-point iteration from ``z_k`` until ``change(y_new, y)``
    (default: max relative change) is below ``tol``, at most ``max_cycles`` surrogate cycles.

    Returns ``(y, surrogate_cycles, last_change)``.
    """
    y_k, z_k = np.asarray(y_k, dtype=float), np.asarray(z_k, dtype=float)
    scale = np.maximum(np.abs(z_k), 1e-3 * np.max(np.abs(z_k)))
    if change is None:

        def change(a, b):
            return float(np.max(np.abs(a - b) / scale))

    d_k = z_k - S(y_k)
    B = None
    if len(history):
        dY = np.column_stack([(np.asarray(y_j) - y_k) / scale for y_j, _ in history])
        dD = np.column_stack([(np.asarray(z_j) - S(y_j) - d_k) / scale for y_j, z_j in history])
        B = dD @ np.linalg.pinv(dY, rcond=1e-10)
    y, err, n = z_k.copy(), np.inf, 0
    while err > tol and n < max_cycles:
        d = d_k if B is None else d_k + scale * (B @ ((y - y_k) / scale))
        y_new = S(y) + d
        err = change(y_new, y)
        y, n = y_new, n + 1
    return y, n, float(err)


#: a between-cycle correction may move a ventricle's volume by at most this fraction of its current volume
MAX_CORRECTION = 0.5


def implausible_start(y: np.ndarray, z: np.ndarray, volumes: dict[str, int]) -> str:
    """Why a corrected start ``y`` of the next cycle cannot be used from the cycle end ``z`` ('' if it can): a
    non-finite state, or a volume (``volumes``: name -> index in the state) that is not positive or moves by more
    than :data:`MAX_CORRECTION` of itself."""
    if not np.all(np.isfinite(y)):
        return "the corrected 0D state is not finite"
    for c, i in volumes.items():
        if y[i] <= 0 or abs(y[i] - z[i]) > MAX_CORRECTION * abs(z[i]):
            return f"it would move the {c} volume from {z[i] / 1e3:.4g} to {y[i] / 1e3:.4g} mL"
    return ""


def plausible_fixed_point(S, y_k, z_k, history, change, volumes: dict[str, int], **kw):
    """:func:`corrected_fixed_point`, checked (:func:`implausible_start`): a start the secants' fit extrapolated
    wildly is retried without them; returns (y, cycles, error, why), ``why`` non-empty if still implausible (once
    seen: the RV at -1.5e44 mm^3 on the default heart)."""
    y, n, err = corrected_fixed_point(S, y_k, z_k, history, change, **kw)
    why = implausible_start(y, z_k, volumes)
    if why and history:
        y, n, err = corrected_fixed_point(S, y_k, z_k, (), change, **kw)
        again = implausible_start(y, z_k, volumes)
        why = again and f"{why}; without the secants: {again}"
    return y, n, err, why


def predicted_distance(surrogate: SysPulModel, y_k, z_k, change, volumes: dict[str, int], dt: float = 1e-3, **kw):
    """How far the metrics of the 3D cycle that began at ``y_k`` (and ended at ``z_k``) are from those of the
    periodic state, as the defect-corrected ``surrogate`` predicts it.

    The periodic state of the coupled map ``F`` is predicted by the fixed point ``y*`` of the defect-corrected
    surrogate cycle map (:func:`plausible_fixed_point`, no secants, so a resumed run predicts alike): to first
    order ``y* - y_k = (I - J)^{-1} (F(y_k) - y_k)`` with the surrogate's Jacobian ``J`` of the cycle map. The
    metrics then move by what they move in the surrogate between a cycle from ``y_k`` and one from ``y*``
    (SPEC 9, valve events). Unlike the last cycle's change this sees the factor ``1 / (1 - rho)`` of a slowly
    contracting mode (the systemic veins, rho ~ 0.85 per beat: 6.7x the last change for the plain iteration).

    Returns ``({"LV": {metric: |change|}, "RV": ...}, "")``, or ``(None, why)`` if the fixed point is implausible.
    """

    def cycle(y):
        return integrate(surrogate, y, t0=0.0, dt=dt, n_cycles=1)

    def S(y):
        return cycle(y).cycle_end_states[-1]

    y_star, _, _, why = plausible_fixed_point(S, y_k, z_k, (), change, volumes, **kw)
    if why:
        return None, f"no predicted periodic state: {why}"
    now, then = (cycle(y).ventricle_metrics(definition="valves") for y in (y_k, y_star))
    out = {}
    for c in ("LV", "RV"):
        a, b = now[c].as_dict(), then[c].as_dict()
        out[c] = {k: abs(float(b[k]) - float(a[k])) for k in REPORTED}
    return out, ""
