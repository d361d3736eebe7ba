"""Ventricular function metrics and fractional recovery (SPEC section 9).

Per ventricle, over one (the last, periodic) cycle: end-diastolic and end-systolic volume EDV, ESV, stroke volume
SV = EDV - ESV, ejection fraction EF = SV / EDV, stroke work SW = the work of the pressure-volume loop (J), and peak
systolic pressure (mmHg). Inputs are in solver units (s, kPa, mm^3, mm^3/s); results carry both the reported units
(mL, mmHg, J) and the raw solver-unit values.

EDV / ESV definitions (``definition=``):

``"extrema"`` (default): EDV = max V, ESV = min V over the cycle. Robust for any trace; with closed valves during the
    isovolumic phases it coincides with the volumes at valve closure.
``"valves"``: EDV = V at mitral (inflow) valve closure, ESV = V at aortic (outflow) valve closure; needs the valve
    flows. A valve counts as open while its forward flow exceeds ``open_fraction`` times its peak flow; the closure
    used for EDV is the last inflow-valve closure before the outflow valve opens (end of diastole), the one for ESV
    the last outflow-valve closure before the inflow valve opens (end of systole).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from heartpatch.errors import ConfigError
from heartpatch.units import KPA_MM3_TO_J, KPA_TO_MMHG, MM3_TO_ML


def stroke_work(p, V) -> float:
    """Stroke work W = -closed integral of p dV over the loop [kPa mm^3] (SPEC 9).

    The samples (p_i, V_i) are one cycle in time order; the loop is closed from the last sample back to the first and
    integrated with the trapezoidal rule (exact for polygons, = the shoelace area). W is the work the ventricle does
    on the blood, i.e. the enclosed area of the loop in the V-p plane (V abscissa, p ordinate): positive for the
    normal counter-clockwise loop (filling at low pressure, ejection at high pressure), negative if clockwise.
    """
    p = np.asarray(p, dtype=float)
    V = np.asarray(V, dtype=float)
    p_c = np.append(p, p[0])
    V_c = np.append(V, V[0])
    return float(-np.sum(0.5 * (p_c[1:] + p_c[:-1]) * np.diff(V_c)))


@dataclass(frozen=True)
class VentricleMetrics:
    """SPEC 9 metrics of one ventricle over one cycle.

    Reported units: ``edv_ml``, ``esv_ml``, ``sv_ml`` [mL], ``ef`` [-], ``sw_j`` [J], ``p_peak_mmhg`` [mmHg].
    Raw solver units: ``edv_mm3``, ``esv_mm3``, ``sv_mm3`` [mm^3], ``sw_kpa_mm3`` [kPa mm^3], ``p_peak_kpa`` [kPa].
    ``t_ed``, ``t_es``: times [s] at which EDV and ESV were taken; ``definition``: "extrema" or "valves".
    """

    edv_ml: float
    esv_ml: float
    sv_ml: float
    ef: float
    sw_j: float
    p_peak_mmhg: float
    edv_mm3: float
    esv_mm3: float
    sv_mm3: float
    sw_kpa_mm3: float
    p_peak_kpa: float
    t_ed: float
    t_es: float
    definition: str

    def as_dict(self) -> dict:
        return asdict(self)


def _closure_before(open_a: np.ndarray, open_b: np.ndarray) -> int | None:
    """Index of the last closure of valve a (open -> closed) before the (first) opening of valve b, cyclically.

    Returns the first sample at which a is closed, or None if a never closes or b never opens.
    """
    n = open_a.size
    prev_a = np.roll(open_a, 1)
    prev_b = np.roll(open_b, 1)
    closures = np.flatnonzero(prev_a & ~open_a)
    openings = np.flatnonzero(~prev_b & open_b)
    if closures.size == 0 or openings.size == 0:
        return None
    i_open = openings[0]
    # cyclic distance from each closure forward to the opening; the smallest is the last closure before it
    dist = (i_open - closures) % n
    return int(closures[np.argmin(dist)])


def ventricle_metrics(
    t,
    p,
    V,
    q_in=None,
    q_out=None,
    definition: Literal["extrema", "valves"] = "extrema",
    open_fraction: float = 1.0e-3,
) -> VentricleMetrics:
    """EDV, ESV, SV, EF, stroke work and peak systolic pressure of one ventricle over ONE cycle (SPEC 9).

    Parameters
    ----------
    t : (n,) times of one cycle [s] (increasing; see :func:`last_cycle`).
    p : (n,) ventricular pressure [kPa].
    V : (n,) ventricular volume [mm^3].
    q_in, q_out : (n,) inflow (mitral/tricuspid) and outflow (aortic/pulmonary) valve flows [mm^3/s], forward
        positive; needed for ``definition="valves"``.
    definition : how EDV and ESV are picked (module docstring): "extrema" (max/min V) or "valves" (V at valve
        closure).
    open_fraction : "valves" only: a valve is open while its flow exceeds this fraction of its peak flow.
    """
    t = np.asarray(t, dtype=float)
    p = np.asarray(p, dtype=float)
    V = np.asarray(V, dtype=float)
    if not (t.ndim == p.ndim == V.ndim == 1 and t.size == p.size == V.size):
        raise ConfigError(f"metrics: t, p and V must be 1-D of equal length, got {t.shape}, {p.shape}, {V.shape}")
    if t.size < 3:
        raise ConfigError(f"metrics: a cycle needs at least 3 samples, got {t.size}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(V)) and np.all(np.isfinite(t))):
        raise ConfigError("metrics: the pressure/volume traces contain NaN or Inf")
    if np.any(np.diff(t) <= 0.0):
        raise ConfigError("metrics: the times t must be strictly increasing")

    if definition == "extrema":
        i_ed, i_es = int(np.argmax(V)), int(np.argmin(V))
    elif definition == "valves":
        if q_in is None or q_out is None:
            raise ConfigError("metrics: definition='valves' needs the valve flows q_in and q_out")
        q_in = np.asarray(q_in, dtype=float)
        q_out = np.asarray(q_out, dtype=float)
        if q_in.shape != t.shape or q_out.shape != t.shape:
            raise ConfigError(f"metrics: q_in and q_out must have the shape of t {t.shape}")
        open_in = q_in > open_fraction * np.max(np.abs(q_in))
        open_out = q_out > open_fraction * np.max(np.abs(q_out))
        i_ed = _closure_before(open_in, open_out)
        i_es = _closure_before(open_out, open_in)
        if i_ed is None or i_es is None:
            raise ConfigError(
                "metrics: definition='valves' needs a cycle in which both valves open and close; "
                "use definition='extrema'"
            )
    else:
        raise ConfigError(f"metrics: EDV/ESV definition '{definition}' is unknown; allowed: extrema, valves")

    edv, esv = float(V[i_ed]), float(V[i_es])
    if edv <= 0.0:
        raise ConfigError(f"metrics: end-diastolic volume must be > 0 mm^3, got {edv}")
    sv = edv - esv
    sw = stroke_work(p, V)
    p_peak = float(np.max(p))
    return VentricleMetrics(
        edv_ml=edv * MM3_TO_ML,
        esv_ml=esv * MM3_TO_ML,
        sv_ml=sv * MM3_TO_ML,
        ef=sv / edv,
        sw_j=sw * KPA_MM3_TO_J,
        p_peak_mmhg=p_peak * KPA_TO_MMHG,
        edv_mm3=edv,
        esv_mm3=esv,
        sv_mm3=sv,
        sw_kpa_mm3=sw,
        p_peak_kpa=p_peak,
        t_ed=float(t[i_ed]),
        t_es=float(t[i_es]),
        definition=definition,
    )


def fractional_recovery(x_patch, x_fibrotic, x_healthy, name: str = "metric"):
    """Fractional recovery FR = (X_x - X_f) / (X_h - X_f) of a patch case x (SPEC 9).

    FR = 0: no better than the comparable fibrotic case f; FR = 1: healthy function h restored; FR < 0: worse than
    fibrotic. Thin-wall patches compare against the thinned fibrotic case. Works element-wise on arrays.
    Raises :class:`ConfigError` if X_h == X_f (the recovery is then undefined).
    """
    x = np.asarray(x_patch, dtype=float)
    f = np.asarray(x_fibrotic, dtype=float)
    h = np.asarray(x_healthy, dtype=float)
    denom = h - f
    tiny = 1e-12 * np.maximum(np.abs(h), np.abs(f))
    if np.any(np.abs(denom) <= tiny):
        raise ConfigError(
            f"fractional recovery of '{name}' is undefined: the healthy and the fibrotic values are equal "
            f"({np.asarray(h).tolist()} vs {np.asarray(f).tolist()})"
        )
    fr = (x - f) / denom
    return float(fr) if fr.ndim == 0 else fr


def last_cycle(t, *traces, T: float):
    """The samples of the last full cycle [t_end - T, t_end] (both ends included) of time traces.

    Parameters
    ----------
    t : (n,) increasing times [s].
    traces : arrays whose first axis matches t.
    T : cycle length [s].

    Returns
    -------
    (t_cycle, *traces_cycle)
    """
    t = np.asarray(t, dtype=float)
    if not T > 0.0:
        raise ConfigError(f"cycle length 'T' must be > 0, got {T!r}")
    tol = 1e-9 * max(1.0, abs(T))
    if t.size == 0 or t[-1] - t[0] < T - tol:
        span = 0.0 if t.size == 0 else t[-1] - t[0]
        raise ConfigError(f"the traces span {span:.6g} s, less than one cycle T = {T} s")
    keep = t >= t[-1] - T - tol
    out = [t[keep]]
    for tr in traces:
        tr = np.asarray(tr)
        if tr.shape[0] != t.shape[0]:
            raise ConfigError(f"a trace of length {tr.shape[0]} does not match the {t.shape[0]} times")
        out.append(tr[keep])
    return tuple(out)


# ---------------------------------------------------------------------------------------------------------------
# numerical uncertainty of the metrics (issue 14): the last-cycle change and its propagation
# ---------------------------------------------------------------------------------------------------------------
#: the metrics of a ventricle that carry an uncertainty (reported units)
REPORTED = ("edv_ml", "esv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg")

UNCERTAINTY_METHOD = (
    "periodicity: per metric the larger of |m(last cycle) - m(previous cycle)| and the distance to the periodic "
    "state the fitted 0D surrogate predicts, |m(periodic) - m(last cycle)|; the uncertainties of two values are "
    "added (worst case of errors with unknown sign)"
)
#: the method of a run without the surrogate's prediction (written before it was stored, or its fixed point failed)
UNCERTAINTY_METHOD_CHANGE_ONLY = (
    "periodicity: |m(last cycle) - m(previous cycle)| per metric (no predicted distance to the periodic state: "
    "this can understate it by 1 / (1 - rho) for a mode contracting by rho per beat); the uncertainties of two "
    "values are added (worst case of errors with unknown sign)"
)


def cycle_metrics(traces: dict, sl: slice) -> dict:
    """SPEC 9 metrics per ventricle ("LV", "RV") over the cycle ``sl`` of traces in solver units (keys ``t``,
    ``p_LV``, ``V_LV``, ``q_mv``, ``q_av``, ``p_RV``, ``V_RV``, ``q_tv``, ``q_pv``), with the valve-event
    definition of ED and ES, as dicts (:meth:`VentricleMetrics.as_dict`)."""
    t = np.asarray(traces["t"])[sl]
    inflow = {"LV": "q_mv", "RV": "q_tv"}
    outflow = {"LV": "q_av", "RV": "q_pv"}
    out = {}
    for c in ("LV", "RV"):
        m = ventricle_metrics(
            t,
            np.asarray(traces[f"p_{c}"])[sl],
            np.asarray(traces[f"V_{c}"])[sl],
            np.asarray(traces[inflow[c]])[sl],
            np.asarray(traces[outflow[c]])[sl],
            "valves",
        )
        out[c] = m.as_dict()
    return out


def cycle_change(last: dict, previous: dict | None) -> dict | None:
    """|m(last cycle) - m(previous cycle)| of every reported metric of each ventricle (``{"LV": {metric: u},
    "RV": ...}``), or None without a previous cycle.

    A run stops when its periodicity error (SPEC 7, the largest relative change of the 0D state over a cycle)
    is below the tolerance; the metrics then still move from cycle to cycle. For a geometric approach to the
    periodic state with ratio r per cycle, the last cycle's distance to the limit is r / (1 - r) times this
    change: at most the change for r <= 1/2, but 5.7x it for the systemic veins' r ~ 0.85 (two runs of the basic
    patch ended 5.2x their summed changes apart, benchmarks/results/periodic_start_coarse.md). Hence the
    surrogate's prediction next to it (:func:`uncertainty_record`).
    """
    if previous is None:
        return None
    return {c: {k: abs(float(last[c][k]) - float(previous[c][k])) for k in REPORTED} for c in last if c in previous}


def uncertainty_record(last: dict, previous: dict | None, reason: str = "", predicted=None, why_not: str = "") -> dict:
    """The ``uncertainty`` entry of ``metrics.json``, the periodicity part of the metrics' uncertainty.

    Per metric the larger of the last cycle's change (:func:`cycle_change`) and ``predicted``, the distance to
    the periodic state the run's 0D surrogate predicts (:func:`heartpatch.surrogate.predicted_distance`; None:
    not known, ``why_not`` says why, and the change alone is used). Both are stored (``last_cycle_change``,
    ``predicted_distance``). Without a previous cycle the uncertainty is unknown (None, ``reason``): a single
    cycle from rest is too far from the periodic state for a linear prediction to be trusted.
    """
    change = cycle_change(last, previous)
    rec = {"method": UNCERTAINTY_METHOD if predicted else UNCERTAINTY_METHOD_CHANGE_ONLY, "LV": None, "RV": None}
    rec["last_cycle_change"], rec["predicted_distance"] = change, predicted
    if not predicted and why_not:
        rec["predicted_unknown"] = why_not
    if change is None:
        rec["unknown"] = reason or "no previous cycle"
        return rec
    for c, u in change.items():
        p = (predicted or {}).get(c) or {}
        rec[c] = {k: max(v, float(p.get(k, 0.0))) for k, v in u.items()}
    return rec


def add_uncertainties(*us: float | None) -> float | None:
    """The uncertainty of a sum or difference of values with uncertainties ``us``: their sum, None if one is
    unknown.

    A sum rather than a quadrature: these are deterministic errors of unknown sign (how far a cycle is from the
    periodic state, and later the mesh error), not independent random ones, so only the worst case is a bound.
    """
    if any(u is None for u in us):
        return None
    return float(sum(abs(u) for u in us))


def fractional_recovery_uncertainty(x_patch, x_fibrotic, x_healthy, u_patch, u_fibrotic, u_healthy) -> float | None:
    """First-order uncertainty of FR = (x_p - x_f) / (x_h - x_f) (SPEC 9) from those of its three values.

    With D = x_h - x_f the partial derivatives are dFR/dx_p = 1 / D, dFR/dx_f = (FR - 1) / D and
    dFR/dx_h = -FR / D, so

        u_FR = (u_p + |FR - 1| u_f + |FR| u_h) / |D|,

    the contributions added as for :func:`add_uncertainties` (worst case, errors of unknown sign). First order:
    valid while u_f + u_h << |D|; near D = 0 the FR itself is meaningless. None if an uncertainty is unknown.
    Raises :class:`ConfigError` if the FR is undefined (x_h == x_f).
    """
    if any(u is None for u in (u_patch, u_fibrotic, u_healthy)):
        return None
    fr = fractional_recovery(x_patch, x_fibrotic, x_healthy)
    d = abs(float(x_healthy) - float(x_fibrotic))
    return float((abs(u_patch) + abs(fr - 1.0) * abs(u_fibrotic) + abs(fr) * abs(u_healthy)) / d)
