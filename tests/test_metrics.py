"""Tests of the SPEC 9 metrics: loop areas (stroke work) against analytic values, EDV/ESV/SV/EF on synthetic
traces, both EDV/ESV definitions, fractional recovery identities and the last-cycle slicer."""

from __future__ import annotations

import numpy as np
import pytest

from heartpatch.errors import ConfigError
from heartpatch.metrics import fractional_recovery, last_cycle, stroke_work, ventricle_metrics
from heartpatch.units import MMHG_TO_KPA, ML_TO_MM3


def _rectangle_ccw(V_lo, V_hi, p_lo, p_hi, n_edge=50):
    """A PV 'box' loop, counter-clockwise in the V-p plane: filling at p_lo, isovolumic contraction at V_hi,
    ejection at p_hi, isovolumic relaxation at V_lo (the normal direction of a ventricular loop)."""
    s = np.linspace(0, 1, n_edge, endpoint=False)
    dV, dp, n = V_hi - V_lo, p_hi - p_lo, n_edge
    V = np.concatenate([V_lo + dV * s, np.full(n, V_hi), V_hi - dV * s, np.full(n, V_lo)])
    p = np.concatenate([np.full(n, p_lo), p_lo + dp * s, np.full(n, p_hi), p_hi - dp * s])
    return V, p


def test_rectangle_loop_area_and_sign():
    V_lo, V_hi = 50 * ML_TO_MM3, 120 * ML_TO_MM3
    p_lo, p_hi = 8 * MMHG_TO_KPA, 110 * MMHG_TO_KPA
    V, p = _rectangle_ccw(V_lo, V_hi, p_lo, p_hi)
    area = (V_hi - V_lo) * (p_hi - p_lo)  # kPa mm^3
    assert stroke_work(p, V) == pytest.approx(area, rel=1e-12)
    assert stroke_work(p[::-1], V[::-1]) == pytest.approx(-area, rel=1e-12)  # clockwise: negative
    # invariances: starting sample, a constant pressure offset and a volume shift do not change a closed integral
    assert stroke_work(np.roll(p, 37), np.roll(V, 37)) == pytest.approx(area, rel=1e-12)
    assert stroke_work(p + 3.0, V + 1e4) == pytest.approx(area, rel=1e-10)

    t = np.linspace(0, 1, V.size)
    m = ventricle_metrics(t, p, V)
    assert m.edv_ml == pytest.approx(120) and m.esv_ml == pytest.approx(50)
    assert m.sv_ml == pytest.approx(70) and m.ef == pytest.approx(70 / 120)
    assert m.sw_j == pytest.approx(area * 1e-6, rel=1e-12)  # J = kPa mm^3 * 1e-6
    assert m.sw_kpa_mm3 == pytest.approx(area, rel=1e-12)
    assert m.p_peak_mmhg == pytest.approx(110) and m.p_peak_kpa == pytest.approx(p_hi)
    # 70 mL ejected against ~102 mmHg: about 0.95 J, the order of the paper's 0.89 J
    assert 0.9 < m.sw_j < 1.0


@pytest.mark.parametrize("n", [64, 2000])
def test_ellipse_loop_area(n):
    V0, a = 90e3, 35e3  # mm^3
    p0, b = 8.0, 6.0  # kPa
    theta = 2 * np.pi * np.arange(n) / n  # counter-clockwise in (V, p)
    V, p = V0 + a * np.cos(theta), p0 + b * np.sin(theta)
    polygon = 0.5 * n * a * b * np.sin(2 * np.pi / n)  # area of the inscribed n-gon: exact for the trapezoid rule
    assert stroke_work(p, V) == pytest.approx(polygon, rel=1e-12)
    assert stroke_work(p, V) == pytest.approx(np.pi * a * b, rel=2 * (2 * np.pi / n) ** 2 / 6)
    assert stroke_work(p[::-1], V[::-1]) == pytest.approx(-polygon, rel=1e-12)


def test_sv_ef_on_synthetic_cosine_trace():
    T = 0.8
    t = np.linspace(0, T, 801)
    V = (95 + 35 * np.cos(2 * np.pi * t / T)) * ML_TO_MM3  # EDV 130 mL at t = 0, ESV 60 mL at T/2
    p = (10 + 100 * np.sin(np.pi * t / T) ** 4) * MMHG_TO_KPA
    m = ventricle_metrics(t, p, V)
    assert m.edv_ml == pytest.approx(130) and m.esv_ml == pytest.approx(60)
    assert m.sv_ml == pytest.approx(70) and m.ef == pytest.approx(70 / 130)
    assert m.t_es == pytest.approx(T / 2)
    assert m.p_peak_mmhg == pytest.approx(110, rel=1e-6)
    assert m.definition == "extrema"
    d = m.as_dict()
    assert d["sv_ml"] == m.sv_ml and d["sv_mm3"] == pytest.approx(70e3)


def _valve_cycle():
    """Filling [0, 0.3), isovolumic contraction [0.3, 0.4) with a small volume creep, ejection [0.4, 0.7),
    isovolumic relaxation [0.7, 0.8), filling again until T = 1."""
    t = np.linspace(0, 1, 1001)[:-1]
    q_in = np.where((t < 0.3) | (t >= 0.8), 300e3, 0.0)  # mm^3/s
    q_out = np.where((t >= 0.4) & (t < 0.7), 200e3, 0.0)
    V = np.empty_like(t)
    V[0] = 100e3
    dt = t[1] - t[0]
    creep = np.where((t >= 0.3) & (t < 0.4), 2e3, 0.0)  # e.g. a 3D cavity that still deforms when the valves shut
    for i in range(1, t.size):
        V[i] = V[i - 1] + dt * (q_in[i - 1] - q_out[i - 1] + creep[i - 1])
    p = np.where((t >= 0.3) & (t < 0.7), 12.0, 1.0)
    return t, p, V, q_in, q_out


def test_valve_based_edv_esv():
    t, p, V, q_in, q_out = _valve_cycle()
    m = ventricle_metrics(t, p, V, q_in, q_out, definition="valves")
    assert m.t_ed == pytest.approx(0.3) and m.t_es == pytest.approx(0.7)
    i_ed, i_es = np.searchsorted(t, 0.3), np.searchsorted(t, 0.7)
    assert m.edv_mm3 == V[i_ed] and m.esv_mm3 == V[i_es]
    # the extrema definition picks the end of the creep instead: larger EDV
    e = ventricle_metrics(t, p, V)
    assert e.edv_mm3 == pytest.approx(V.max()) and e.edv_mm3 > m.edv_mm3
    # cyclic: the same cycle started during ejection gives the same valve events
    k = np.searchsorted(t, 0.55)
    m2 = ventricle_metrics(t, np.roll(p, -k), np.roll(V, -k), np.roll(q_in, -k), np.roll(q_out, -k), "valves")
    assert m2.edv_mm3 == m.edv_mm3 and m2.esv_mm3 == m.esv_mm3


def test_metric_input_errors():
    t, p, V, q_in, q_out = _valve_cycle()
    with pytest.raises(ConfigError, match="q_in"):
        ventricle_metrics(t, p, V, definition="valves")
    with pytest.raises(ConfigError, match="extrema, valves"):
        ventricle_metrics(t, p, V, definition="median")
    with pytest.raises(ConfigError, match="equal length"):
        ventricle_metrics(t[:-1], p, V)
    with pytest.raises(ConfigError, match="increasing"):
        ventricle_metrics(t[::-1], p, V)
    with pytest.raises(ConfigError, match="open and close"):
        ventricle_metrics(t, p, V, q_in, np.zeros_like(q_out), definition="valves")  # the aortic valve never opens


def test_fractional_recovery_identities():
    f, h = 57.92, 66.82
    assert fractional_recovery(f, f, h) == 0.0
    assert fractional_recovery(h, f, h) == pytest.approx(1.0)
    assert fractional_recovery(0.5 * (f + h), f, h) == pytest.approx(0.5)
    assert fractional_recovery(f - (h - f), f, h) == pytest.approx(-1.0)  # worse than fibrotic
    # affine invariance (units do not matter: mL vs mm^3, mmHg vs kPa with offsets)
    x = 59.55
    assert fractional_recovery(1e3 * x + 7, 1e3 * f + 7, 1e3 * h + 7) == pytest.approx(fractional_recovery(x, f, h))
    # a metric where lower is better still maps healthy -> 1
    assert fractional_recovery(2.0, 3.0, 2.0) == pytest.approx(1.0)
    # element-wise on arrays, e.g. the paper's Table 3 SV of Active 20/50/80 %
    fr = fractional_recovery(np.array([59.01, 61.11, 62.65]), f, h)
    np.testing.assert_allclose(fr, (np.array([59.01, 61.11, 62.65]) - f) / (h - f))
    assert np.all(np.diff(fr) > 0)


def test_fractional_recovery_undefined():
    with pytest.raises(ConfigError, match="SV.*equal"):
        fractional_recovery(1.0, 2.0, 2.0, name="SV")
    with pytest.raises(ConfigError):
        fractional_recovery(np.array([1.0, 2.0]), np.array([3.0, 4.0]), np.array([5.0, 4.0]))


def test_last_cycle():
    T, dt = 0.8, 0.01
    t = np.arange(0, 3 * T + dt / 2, dt)
    x = np.sin(2 * np.pi * t / T)
    xy = np.stack([t, 2 * t], axis=1)
    tc, xc, xyc = last_cycle(t, x, xy, T=T)
    assert tc[0] == pytest.approx(2 * T) and tc[-1] == pytest.approx(3 * T)
    assert tc.size == int(round(T / dt)) + 1
    np.testing.assert_array_equal(xc, x[-tc.size :])
    np.testing.assert_array_equal(xyc[:, 0], tc)
    with pytest.raises(ConfigError, match="less than one cycle"):
        last_cycle(t[:10], x[:10], T=T)
    with pytest.raises(ConfigError, match="does not match"):
        last_cycle(t, x[:-1], T=T)


# ----------------------------------------------------------------------------------------------------------
# uncertainties (issue 14)
# ----------------------------------------------------------------------------------------------------------
def test_fractional_recovery_uncertainty_is_the_first_order_worst_case():
    """u_FR = (u_p + |FR - 1| u_f + |FR| u_h) / |x_h - x_f|: checked against the extreme FR over the corners of
    the uncertainty box (exact to first order for small uncertainties) and against the partial derivatives."""
    from itertools import product

    from heartpatch.metrics import fractional_recovery_uncertainty

    xp, xf, xh = 58.3, 57.9, 66.8
    up, uf, uh = 0.02, 0.03, 0.015
    u = fractional_recovery_uncertainty(xp, xf, xh, up, uf, uh)
    fr = fractional_recovery(xp, xf, xh)
    corners = [fractional_recovery(xp + a * up, xf + b * uf, xh + c * uh) for a, b, c in product((-1, 1), repeat=3)]
    assert max(abs(x - fr) for x in corners) == pytest.approx(u, rel=1e-2)
    # one uncertainty at a time: the partial derivative times it
    eps = 1e-7
    for k, (du, args) in enumerate(((up, (xp + eps, xf, xh)), (uf, (xp, xf + eps, xh)), (uh, (xp, xf, xh + eps)))):
        only = [0.0, 0.0, 0.0]
        only[k] = du
        slope = (fractional_recovery(*args) - fr) / eps
        assert fractional_recovery_uncertainty(xp, xf, xh, *only) == pytest.approx(abs(slope) * du, rel=1e-5)
    # exact values: exact FR; an unknown uncertainty: unknown
    assert fractional_recovery_uncertainty(xp, xf, xh, 0.0, 0.0, 0.0) == 0.0
    assert fractional_recovery_uncertainty(xp, xf, xh, up, None, uh) is None
    with pytest.raises(ConfigError, match="undefined"):
        fractional_recovery_uncertainty(1.0, 2.0, 2.0, 0.1, 0.1, 0.1)


def test_cycle_change_and_the_sum_of_uncertainties():
    from heartpatch.metrics import REPORTED, add_uncertainties, cycle_change, uncertainty_record

    last = {c: {k: 10.0 + i for i, k in enumerate(REPORTED)} for c in ("LV", "RV")}
    prev = {c: {k: 10.0 + i + (0.25 if c == "LV" else -0.5) for i, k in enumerate(REPORTED)} for c in ("LV", "RV")}
    ch = cycle_change(last, prev)
    assert all(ch["LV"][k] == pytest.approx(0.25) for k in REPORTED)
    assert all(ch["RV"][k] == pytest.approx(0.5) for k in REPORTED)
    assert cycle_change(last, None) is None
    rec = uncertainty_record(last, None, "1 cycle(s) run")
    assert rec["LV"] is None and rec["RV"] is None and rec["unknown"] == "1 cycle(s) run"
    # the surrogate's predicted distance to the periodic state raises a metric's u where it exceeds the change
    pred = {c: {k: (1.0 if k == "sv_ml" else 0.0) for k in REPORTED} for c in ("LV", "RV")}
    rec = uncertainty_record(last, prev, predicted=pred)
    assert rec["LV"]["sv_ml"] == 1.0 and rec["LV"]["edv_ml"] == pytest.approx(0.25)
    assert rec["RV"]["sv_ml"] == 1.0 and rec["RV"]["ef"] == pytest.approx(0.5)
    assert rec["last_cycle_change"] == ch and rec["predicted_distance"] == pred
    assert "surrogate predicts" in rec["method"] and "understate" not in rec["method"]
    rec = uncertainty_record(last, prev, why_not="no predicted periodic state: ...")
    assert rec["LV"] == ch["LV"] and "understate" in rec["method"] and rec["predicted_unknown"].startswith("no ")
    assert add_uncertainties(0.1, 0.2, 0.3) == pytest.approx(0.6)
    assert add_uncertainties(0.1, None) is None


def test_cycle_metrics_of_two_cycles_give_their_change():
    """Two valve-timed box loops differing by 1 mL in EDV: the change of EDV is 1 mL, of ESV 0, of SV 1 mL."""
    from heartpatch.metrics import cycle_change, cycle_metrics

    def cycle(edv):
        V, p = _rectangle_ccw(50 * ML_TO_MM3, edv * ML_TO_MM3, 8 * MMHG_TO_KPA, 110 * MMHG_TO_KPA)
        dV = np.gradient(V)
        tr = {
            "t": np.linspace(0, 1, V.size),
            "p_LV": p,
            "V_LV": V,
            "q_mv": np.maximum(dV, 0) * 1e3,
            "q_av": np.maximum(-dV, 0) * 1e3,
        }
        tr.update(p_RV=tr["p_LV"] * 0.3, V_RV=tr["V_LV"], q_tv=tr["q_mv"], q_pv=tr["q_av"])
        return cycle_metrics(tr, slice(None))

    a, b = cycle(120.0), cycle(121.0)
    ch = cycle_change(b, a)
    assert ch["LV"]["edv_ml"] == pytest.approx(1.0, rel=1e-6)
    assert ch["LV"]["esv_ml"] == pytest.approx(0.0, abs=1e-9)
    assert ch["LV"]["sv_ml"] == pytest.approx(1.0, rel=1e-6)
    assert ch["LV"]["p_peak_mmhg"] == pytest.approx(0.0, abs=1e-9)
