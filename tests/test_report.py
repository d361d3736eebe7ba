"""The study report: fractional recovery, the findings check, tables, figures and the rebuild (SPEC 9, 10).

Nothing here runs the heart model: results directories are synthesised in the layout the runner writes.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from heartpatch.report import (
    FINDINGS,
    build_report,
    check_findings,
    collect_results,
    fractional_recoveries,
    margin_text,
    paper_values,
)
from heartpatch.study import RECORD, VARIANTS_DIR, load_study, parse_study, variant_run, write_study_json
from heartpatch.study.store import record_failure, variants_path
from heartpatch.units import ML_TO_MM3, MMHG_TO_KPA


@pytest.fixture(scope="module")
def paper():
    return load_study("paper")


# ----------------------------------------------------------------------------------------------------------
# a synthetic heart for which every finding holds
# ----------------------------------------------------------------------------------------------------------
FIBER_GAIN = {"native": 1.0, "circumferential": 0.8, "longitudinal": 0.6}


def synthetic_values(study) -> dict[str, dict[str, float]]:
    """LV metrics from a toy model with every property the paper reports.

    Transmural: SV = SV_f + 10 a g_fib s_stiff (rises with activation a, native > circ > long, the native benefit
    10 a (g_native - g_circ) grows with a, softer (s = 1.1) > native (1) > stiffer (0.9)); surface patches: below
    the fibrotic SV (SV_f - 1.5 + a), with a smaller EDV, and nearer their reference on the thinned wall.
    SW = 0.0125 SV, EF = SV / EDV, peak = 1.8 SV.
    """
    sv_h, sv_f = {None: 70.0}, {"acute": 60.0, "thinned": 59.0}
    edv_f = {"acute": 210.0, "thinned": 220.0}
    out = {}
    for name, v in study.variants.items():
        t = v.traits
        if t.morphology is None:
            sv, edv = sv_h[None], 200.0
        elif t.patch is None:
            sv, edv = sv_f[t.morphology], edv_f[t.morphology]
        elif t.patch == "transmural":
            s = 1.0 if t.stiffness == 1.0 else (1.1 if t.stiffness < 1.0 else 0.9)
            sv, edv = sv_f[t.morphology] + 10.0 * t.activation * FIBER_GAIN[t.fibers] * s, edv_f[t.morphology]
        else:
            drop = 1.5 if t.morphology == "acute" else -1.0
            sv, edv = (
                sv_f[t.morphology] - drop + t.activation * (1.0 if t.stiffness == 1.0 else 0.9),
                edv_f[t.morphology] - 3.0,
            )
        out[name] = {
            "sv_ml": sv,
            "sw_j": 0.0125 * sv,
            "ef": sv / edv,
            "p_peak_mmhg": 1.8 * sv,
            "edv_ml": edv,
            "esv_ml": edv - sv,
        }
    return out


def _set(values, name, **kw):
    values = {n: dict(m) for n, m in values.items()}
    values[name].update(kw)
    if "sv_ml" in kw:
        values[name]["sw_j"] = 0.0125 * kw["sv_ml"]
    return values


BREAKERS = {
    # each makes exactly its finding fail, by one physically plausible wrong number
    "fibrotic_pumps_less": lambda v: _set(v, "thinned_fibrotic", sv_ml=71.0),
    "monotone_in_activation": lambda v: _set(v, "active_30", sv_ml=v["active_20"]["sv_ml"] - 0.1),
    "fiber_order": lambda v: _set(v, "longitudinal", sv_ml=v["basic"]["sv_ml"] + 0.05),
    "alignment_benefit_grows": lambda v: _set(v, "aligned_80", sv_ml=v["active_80"]["sv_ml"] + 0.5),
    "softer_helps_stiffer_hurts": lambda v: _set(v, "stiffer", sv_ml=v["basic"]["sv_ml"] + 0.01),
    "transmural_beats_surface": lambda v: _set(v, "soft_surface", sv_ml=v["softer"]["sv_ml"] + 0.01),
    "surface_restricts_filling": lambda v: _set(v, "thin_soft_surface", edv_ml=221.0),
    "surface_better_thinned": lambda v: _set(v, "active_thin_surface", sv_ml=58.0),
}


def test_synthetic_heart_satisfies_every_finding(paper):
    findings = check_findings(paper, synthetic_values(paper))
    assert [f.key for f in findings] == [k for k, *_ in FINDINGS]
    for f in findings:
        assert f.holds is True, f"{f.key}: {f.detail}"
        assert any(ch.isdigit() for ch in f.detail)  # the numbers are reported


@pytest.mark.parametrize("key", [k for k, *_ in FINDINGS])
def test_each_finding_can_fail(paper, key):
    values = BREAKERS[key](synthetic_values(paper))
    findings = {f.key: f for f in check_findings(paper, values)}
    assert findings[key].holds is False, findings[key].detail
    assert findings[key].verdict == "does not hold"
    # the other findings are untouched by this one wrong number
    assert all(f.holds for k, f in findings.items() if k != key), {
        k: f.detail for k, f in findings.items() if not f.holds
    }


# ----------------------------------------------------------------------------------------------------------
# verdicts against the numerical uncertainty: holds / does not hold / not resolved
# ----------------------------------------------------------------------------------------------------------
U_SMALL = {"sv_ml": 0.002, "sw_j": 0.0125 * 0.002, "edv_ml": 0.002, "esv_ml": 0.002, "ef": 1e-5, "p_peak_mmhg": 0.004}
"""Uncertainties below every difference of the synthetic heart and of its breakers."""
BROKEN = {
    "fibrotic_pumps_less": "thinned_fibrotic",
    "monotone_in_activation": "active_30",
    "fiber_order": "longitudinal",
    "alignment_benefit_grows": "aligned_80",
    "softer_helps_stiffer_hurts": "stiffer",
    "transmural_beats_surface": "soft_surface",
    "surface_restricts_filling": "thin_soft_surface",
    "surface_better_thinned": "active_thin_surface",
}
"""The variant whose one wrong number each breaker sets."""


def _unc(values, **override):
    """U_SMALL for every variant; ``name=factor`` scales one variant's uncertainties (None: unknown)."""
    out = {n: dict(U_SMALL) for n in values}
    for n, f in override.items():
        out[n] = {k: None if f is None else f * u for k, u in U_SMALL.items()}
    return out


@pytest.mark.parametrize("key", [k for k, *_ in FINDINGS])
def test_each_finding_holds_fails_or_is_not_resolved_against_its_uncertainty(paper, key):
    """Each finding rule can come out each way: it holds when its differences exceed their uncertainty, does not
    hold when one goes the wrong way by more than it, and is not resolved when that wrong way is within it."""
    good = synthetic_values(paper)
    bad = BREAKERS[key](good)
    by = lambda values, unc: {f.key: f for f in check_findings(paper, values, unc)}  # noqa: E731
    holds = by(good, _unc(good))[key]
    assert holds.verdict == "holds" and holds.holds is True, holds.detail
    assert holds.margin["difference"] > holds.margin["uncertainty"] > 0
    fails = by(bad, _unc(bad))[key]
    assert fails.verdict == "does not hold" and fails.holds is False, fails.detail
    assert fails.margin["difference"] < -fails.margin["uncertainty"] < 0
    assert paper.variants[BROKEN[key]].label in fails.margin["comparison"]
    # the same wrong number, but the variant it belongs to is 2500 times less certain: within its uncertainty
    open_ = by(bad, _unc(bad, **{BROKEN[key]: 2500.0}))[key]
    assert open_.verdict == "not resolved" and open_.holds is None, open_.detail
    assert abs(open_.margin["difference"]) <= open_.margin["uncertainty"]
    assert paper.variants[BROKEN[key]].label in open_.margin["comparison"]
    assert open_.signs_agree is False  # the signs alone would have said "does not hold"
    # an unknown uncertainty cannot resolve anything
    unknown = by(good, _unc(good, **{BROKEN[key]: None}))[key]
    assert unknown.verdict == "not resolved" and "uncertainty unknown" in margin_text(unknown)
    assert unknown.signs_agree is True


def test_the_margin_is_the_weakest_difference_and_is_reported_in_numbers(paper):
    """'holds' rests on the difference nearest to its uncertainty; its numbers are in the margin text."""
    values = synthetic_values(paper)
    f = {f.key: f for f in check_findings(paper, values, _unc(values))}["softer_helps_stiffer_hurts"]
    # softer vs basic and basic vs stiffer differ by 0.08 mL SV (u 0.004) and 0.001 J SW (u 5e-5): SV decides
    # (ratio 20 for both; the SV difference is the smaller relative to its values)
    assert f.margin["metric"] in ("sv_ml", "sw_j")
    assert f.margin["difference"] == pytest.approx(0.08 if f.margin["metric"] == "sv_ml" else 0.001, rel=1e-6)
    assert f.margin["uncertainty"] == pytest.approx(2 * U_SMALL[f.margin["metric"]])
    assert "difference +" in margin_text(f) and "uncertainty" in margin_text(f)
    assert "± 0.002" in f.detail


def test_paper_table_is_taken_as_exact(paper):
    """Without uncertainties the values are exact: the margin says so and the verdicts are the sign checks."""
    for f in check_findings(paper, paper_values(paper)):
        assert f.verdict in ("holds", "does not hold") and f.margin["uncertainty"] == 0.0
        assert f.holds is f.signs_agree
        assert "exact values" in margin_text(f)


def test_findings_on_the_papers_own_table(paper):
    """The checker applied to Table 3: every finding holds except 'surface patches restrict filling', because
    the Soft Surface EDV derived from the table (SV / EF = 56.80 / 0.2606 = 218.0 mL) exceeds the Fibrotic one
    (57.92 / 0.2787 = 207.8 mL)."""
    findings = {f.key: f for f in check_findings(paper, paper_values(paper))}
    assert {k for k, f in findings.items() if not f.holds} == {"surface_restricts_filling"}
    assert "Soft Surface vs Fibrotic: EDV 217.96 >= 207.82 mL" in findings["surface_restricts_filling"].detail
    # native benefit over circumferential SV at 10 / 50 / 80 %: 1.29, 2.37, 3.09 mL
    assert "10 %: 1.29 mL, 50 %: 2.37 mL, 80 %: 3.09 mL" in findings["alignment_benefit_grows"].detail


def test_findings_without_their_variants_are_not_checked(paper):
    values = {n: m for n, m in synthetic_values(paper).items() if n in ("healthy", "fibrotic", "basic")}
    findings = {f.key: f for f in check_findings(paper, values)}
    assert findings["fibrotic_pumps_less"].holds is True
    for key in (
        "monotone_in_activation",
        "fiber_order",
        "alignment_benefit_grows",
        "transmural_beats_surface",
        "surface_restricts_filling",
        "surface_better_thinned",
        "softer_helps_stiffer_hurts",
    ):
        assert findings[key].holds is None and findings[key].verdict == "not checked"


def test_fractional_recovery_against_the_right_reference(paper):
    """SPEC 9: FR = (X - X_f) / (X_h - X_f), thinned variants against the thinned fibrotic heart."""
    fr = fractional_recoveries(paper, paper_values(paper))
    assert fr["basic"]["sv_ml"] == pytest.approx((58.26 - 57.92) / (66.82 - 57.92))
    assert fr["thin_surface"]["sv_ml"] == pytest.approx((57.53 - 57.43) / (66.82 - 57.43))
    assert fr["aligned_50"]["sw_j"] == pytest.approx((0.7972 - 0.6556) / (0.8948 - 0.6556))  # the paper's 59.2 %
    assert fr["active_80"]["sw_j"] == pytest.approx(0.489, abs=5e-4)  # the paper's 48.9 %
    assert fr["surface"]["p_peak_mmhg"] == pytest.approx((109.6 - 112.3) / (126.2 - 112.3))
    assert all(x is None for x in fr["healthy"].values()) and all(x is None for x in fr["fibrotic"].values())


# ----------------------------------------------------------------------------------------------------------
# a synthetic results directory
# ----------------------------------------------------------------------------------------------------------
STUDY = """
[study]
name = "synthetic"
healthy = "healthy"
fiber_stretch = ["healthy", "basic", "surface"]
[base.geometry]
resolution = "coarse"
[variants.healthy]
group = "baseline"
paper = { sv_ml = 66.82, sw_j = 0.8948, ef = 0.3119, p_peak_mmhg = 126.2 }
[variants.fibrotic]
group = "baseline"
infarct = {}
paper = { sv_ml = 57.92, sw_j = 0.6556, ef = 0.2787, p_peak_mmhg = 112.3 }
[variants.basic]
group = "activation"
reference = "fibrotic"
extends = "fibrotic"
patch = { kind = "transmural", activation = 0.1, fibers = "circumferential" }
[variants.active_50]
group = "activation"
reference = "fibrotic"
extends = "basic"
patch.activation = 0.5
[variants.surface]
group = "surface_acute"
reference = "fibrotic"
extends = "fibrotic"
patch = { kind = "surface", activation = 0.1 }
[variants.half]
group = "other"
extends = "fibrotic"
infarct.kappa = 5.0
"""

LV = {
    "healthy": (180.0, 120.0, 110.0),
    "fibrotic": (185.0, 133.0, 100.0),
    "basic": (184.0, 131.0, 101.0),
    "active_50": (183.0, 126.0, 104.0),
    "surface": (181.0, 131.0, 98.0),
}
"""Synthetic (EDV mL, ESV mL, peak mmHg) of the LV."""
SURFACE_PREVIOUS = (181.3, 131.1, 98.5)
"""The loop of the cycles before the last of 'surface': its uncertainties are 0.3, 0.1, 0.2 mL, 0.5 mmHg."""


def _loop(edv, esv, peak, n=200):
    """A PV loop (V, p) with EDV/ESV extremes and peak pressure; its work is pi/4 (EDV - ESV) peak."""
    th = np.linspace(0.0, 2.0 * np.pi, n)
    return 0.5 * (edv + esv) + 0.5 * (edv - esv) * np.cos(th), 0.5 * peak * (1.0 + np.sin(th))


def _cycles(loops, n=200):
    """Traces (solver units) of consecutive cycles of length 1 s, one (EDV, ESV, peak) loop each, with valve flows:
    filling (V rising, low p) through the inflow valve, ejection (V falling, high p) through the outflow valve."""
    th = np.linspace(0.0, 2.0 * np.pi, n)
    parts = {k: [] for k in ("t", "p_LV", "V_LV", "q_mv", "q_av")}
    for k, (edv, esv, peak) in enumerate(loops):
        V, p = _loop(edv, esv, peak, n)
        sl = slice(0 if k == 0 else 1, None)  # a cycle's first sample ends the one before
        rate = 0.5 * (edv - esv) * np.sin(th) * ML_TO_MM3  # -dV/dtheta
        for key, x in (
            ("t", k + th / (2.0 * np.pi)),
            ("p_LV", p * MMHG_TO_KPA),
            ("V_LV", V * ML_TO_MM3),
            ("q_mv", np.maximum(-rate, 0.0)),
            ("q_av", np.maximum(rate, 0.0)),
        ):
            parts[key].append(x[sl])
    tr = {k: np.concatenate(v) for k, v in parts.items()}
    tr.update(p_RV=0.3 * tr["p_LV"], V_RV=0.8 * tr["V_LV"], q_tv=tr["q_mv"], q_pv=tr["q_av"])
    return tr


def _lv_metrics(edv, esv, peak):
    sw = np.pi / 4 * (edv - esv) * peak * 0.133322 * 1e-3  # mL mmHg -> J
    return {"edv_ml": edv, "esv_ml": esv, "sv_ml": edv - esv, "ef": (edv - esv) / edv, "sw_j": sw, "p_peak_mmhg": peak}


U_STORED = {"edv_ml": 0.2, "esv_ml": 0.15, "sv_ml": 0.1, "ef": 5e-4, "sw_j": 2e-3, "p_peak_mmhg": 0.3}
"""The LV uncertainty written to metrics.json of the synthetic variants that store one (RV: half of it)."""


def _write_variant(out, v, lv, uncertainty="stored", previous=None, cycles=3):
    """A finished variant: its last cycle's metrics (analytic, from ``lv`` = (EDV, ESV, peak)), traces of
    ``cycles`` cycles (the earlier ones the loop ``previous``, default the same) and the uncertainty:
    "stored" (:data:`U_STORED` in metrics.json, as runs write it now), "traces" (none stored: a result of an
    older version, recomputed from traces.csv), or a dict of LV uncertainties to store."""
    rd = variant_run(out, v.name)
    rd.create()
    lvm = _lv_metrics(*lv)
    rvm = {
        **{k: 0.8 * lvm[k] for k in ("edv_ml", "esv_ml", "sv_ml")},
        "ef": lvm["ef"],
        "sw_j": 0.24 * lvm["sw_j"],
        "p_peak_mmhg": 0.3 * lvm["p_peak_mmhg"],
    }  # the RV of the traces: 0.8 V_LV, 0.3 p_LV
    n = 200
    tr = _cycles([previous or lv] * (cycles - 1) + [lv], n)
    summary = {
        "name": v.name,
        "metrics": {"LV": lvm, "RV": rvm},
        "cycles": cycles,
        "periodicity_errors": [0.1, 0.01, 5e-4][-cycles:],
        "periodic": True,
        "seconds_per_cycle": [10.0, 9.0, 9.5][-cycles:],
        "steps_last_cycle": n - 1,
        "dofs": 2007,
        "provenance": {"heartpatch_version": "0.1.0", "mesh_hash": "abc123", "mpi_size": 1},
    }
    if uncertainty != "traces":
        u = U_STORED if uncertainty == "stored" else uncertainty
        summary["uncertainty"] = {"method": "test", "LV": dict(u), "RV": {k: 0.5 * x for k, x in u.items()}}
    rd.write_metrics(summary)
    rd.write_traces(tr)  # the run directory holds traces in solver units
    _write_snapshot(rd.snapshot(2, 0.2), v.traits.patch is not None)
    (rd.path / RECORD).write_text(
        json.dumps({"name": v.name, "hash": v.hash, "case_hash": v.case_hash, "wall_seconds": 42.0})
    )
    return lvm


def _write_snapshot(path, infarct):
    """A small tetrahedral 'wall' with lambda_f (cells), displacement (points) and region labels."""
    import pyvista as pv

    grid = pv.ImageData(dimensions=(6, 6, 8), spacing=(4.0, 4.0, 4.0), origin=(20.0, -10.0, -30.0)).triangulate()
    c = grid.cell_centers().points
    grid.cell_data["lambda_f"] = 1.0 + 0.05 * np.sin(c[:, 2] / 5.0)
    grid.cell_data["region"] = ((np.abs(c[:, 2] + 15.0) < 6.0) & infarct).astype(np.int32)
    grid.point_data["displacement"] = 0.05 * grid.points
    grid.save(str(path))


@pytest.fixture()
def results_dir(tmp_path):
    study = parse_study(__import__("tomllib").loads(STUDY), source="synthetic.toml", root=tmp_path, text=STUDY)
    out = tmp_path / "res"
    write_study_json(study, out)
    # 'surface' is a result of an older version: no stored uncertainty, the previous cycle in traces.csv
    lv = {n: _write_variant(out, study.variants[n], LV[n]) for n in LV if n != "surface"}
    lv["surface"] = _write_variant(out, study.variants["surface"], LV["surface"], "traces", previous=SURFACE_PREVIOUS)
    # a failed variant and a half-written one (no record) that must both be shown as not done
    half = variant_run(out, "half")
    half.path.mkdir()
    half.metrics.write_text("{")
    record_failure(variants_path(out), "active_50", {"name": "active_50", "hash": "old"})
    record_failure(
        variants_path(out),
        "half",
        {"name": "half", "hash": study.variants["half"].hash, "message": "SolverError: Newton did not converge"},
    )
    return out, study, lv


def test_report_rebuild_from_results(results_dir):
    out, study, lv = results_dir
    results = collect_results(out, study)
    assert {n: r.state for n, r in results.items()} == {
        "healthy": "done",
        "fibrotic": "done",
        "basic": "done",
        "active_50": "done",
        "surface": "done",
        "half": "failed",
    }
    path = build_report(out)
    assert path == out / "report.html"
    with open(out / "metrics.csv") as fh:
        rows = {r["variant"]: r for r in csv.DictReader(fh)}
    # fractional recovery of SV of 'basic' against 'fibrotic' and 'healthy'
    sv = {n: lv[n]["sv_ml"] for n in lv}
    expected = (sv["basic"] - sv["fibrotic"]) / (sv["healthy"] - sv["fibrotic"])
    assert float(rows["basic"]["fr_sv_ml"]) == pytest.approx(expected, rel=1e-6)
    # SW of the loop = pi/4 (EDV - ESV) peak, in J
    assert float(rows["active_50"]["lv_sw_j"]) == pytest.approx(math.pi / 4 * 57 * 104 * 0.133322e-3, rel=1e-6)
    assert rows["half"]["state"] == "failed" and "Newton" in rows["half"]["message"]
    assert rows["fibrotic"]["paper_sv_ml"] == "57.92" and rows["basic"]["paper_sv_ml"] == ""
    findings = json.loads((out / "findings.json").read_text())
    by = {f["key"]: f for f in findings["model"]}
    assert by["fibrotic_pumps_less"]["holds"] is True  # SV 60 > 52 mL
    assert by["monotone_in_activation"]["holds"] is True  # 53 -> 57 mL
    assert by["transmural_beats_surface"]["holds"] is True  # 53 > 50 mL
    assert by["surface_restricts_filling"]["holds"] is True  # EDV 181 < 185 mL
    assert by["fiber_order"]["holds"] is None
    text = path.read_text()
    for needle in ("SolverError: Newton did not converge", "abc123", "metrics.csv"):
        assert needle in text
    # each finding's row shows its own verdict first (this study), then the paper's
    import html
    import re

    for f in findings["model"]:
        row = next(r for r in text.split("<tr>") if html.escape(f["statement"]) in r)
        verdicts = re.findall(r">(holds|does not hold|not checked)<", row)
        assert verdicts and verdicts[0] == {True: "holds", False: "does not hold", None: "not checked"}[f["holds"]], row
    figs = out / "figures"
    for name in (
        "pv_baseline.png",
        "pv_activation.png",
        "pv_surface_acute.png",
        "metrics_vs_activation.png",
        "recovery_vs_activation.png",
        "fiber_stretch_basic.png",
        "fiber_stretch_surface.png",
    ):
        assert (figs / name).is_file() and (figs / name).stat().st_size > 5000, name
        assert f"figures/{name}" in text
    # rebuilding reads the same files and recomputes nothing
    before = {p: p.stat().st_mtime_ns for p in (out / VARIANTS_DIR).rglob("*")}
    from typer.testing import CliRunner

    from heartpatch.cli import app

    res = CliRunner().invoke(app, ["report", str(out)])
    assert res.exit_code == 0, res.output
    assert "holds" in res.output
    assert {p: p.stat().st_mtime_ns for p in (out / VARIANTS_DIR).rglob("*")} == before


def test_every_metric_is_kept_with_its_uncertainty(results_dir):
    """metrics.csv: LV and RV metrics and the LV FR of each metric, each with u; stored uncertainties are used,
    an older result's are recomputed from its traces (the change from the previous cycle)."""
    out, study, lv = results_dir
    build_report(out)
    with open(out / "metrics.csv") as fh:
        rows = {r["variant"]: r for r in csv.DictReader(fh)}
    for c in ("lv", "rv"):
        for k in ("edv_ml", "esv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg"):
            assert rows["basic"][f"{c}_{k}"] != "" and rows["basic"][f"u_{c}_{k}"] != ""
    for k in ("edv_ml", "esv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg"):
        assert f"fr_{k}" in rows["basic"] and f"u_fr_{k}" in rows["basic"]
    assert float(rows["basic"]["u_lv_sv_ml"]) == pytest.approx(U_STORED["sv_ml"])
    assert float(rows["basic"]["u_rv_edv_ml"]) == pytest.approx(0.5 * U_STORED["edv_ml"])
    assert rows["basic"]["uncertainty"] == "last-cycle change"
    # 'surface': the previous cycles' loop was (181.3, 131.1, 98.5) against the last (181, 131, 98)
    surf = rows["surface"]
    assert surf["uncertainty"] == "last-cycle change (from traces.csv)"
    # (to the valve timing of the 200-sample loop: ED and ES are taken at the first sample past valve closure)
    assert float(surf["u_lv_edv_ml"]) == pytest.approx(0.3, abs=1e-2)
    assert float(surf["u_lv_esv_ml"]) == pytest.approx(0.1, abs=1e-2)
    assert float(surf["u_lv_sv_ml"]) == pytest.approx(0.2, abs=1e-2)
    assert float(surf["u_lv_p_peak_mmhg"]) == pytest.approx(0.5, abs=2e-3)
    assert float(surf["u_rv_edv_ml"]) == pytest.approx(0.8 * 0.3, abs=1e-2)
    # FR uncertainty of 'surface' by first-order propagation from its u, the fibrotic and the healthy u
    sv = {n: lv[n]["sv_ml"] for n in lv}
    fr = (sv["surface"] - sv["fibrotic"]) / (sv["healthy"] - sv["fibrotic"])
    u = (float(surf["u_lv_sv_ml"]) + abs(fr - 1) * U_STORED["sv_ml"] + abs(fr) * U_STORED["sv_ml"]) / abs(
        sv["healthy"] - sv["fibrotic"]
    )
    assert float(surf["u_fr_sv_ml"]) == pytest.approx(u, rel=1e-6)
    assert surf["mesh_uncertainty"] == "mesh error not estimated"
    text = (out / "report.html").read_text()
    assert "mesh error not estimated" in text and "rests on" in text and "± 0.1" in text
    fj = json.loads((out / "findings.json").read_text())
    assert fj["uncertainty"]["mesh"] == "mesh error not estimated"
    assert "exact" in fj["uncertainty"]["paper"]


def test_findings_recomputed_from_the_written_record_agree(results_dir, tmp_path):
    """The record alone (metrics.csv, or the JSON record of benchmarks/study.py) gives the findings.json
    verdicts and margins again."""
    from heartpatch.report import record_values
    from heartpatch.report.record import findings_from_record, study_record

    out, study, _ = results_dir
    _write_variant(out, study.variants["active_50"], LV["active_50"], {**U_STORED, "sv_ml": 4.0})  # unresolved
    build_report(out)
    written = json.loads((out / "findings.json").read_text())["model"]
    verdicts = {f["key"]: f["verdict"] for f in written}
    assert verdicts["monotone_in_activation"] == "not resolved" and verdicts["fibrotic_pumps_less"] == "holds"
    with open(out / "metrics.csv") as fh:
        again = check_findings(study, *record_values(list(csv.DictReader(fh))))
    assert {f.key: f.verdict for f in again} == verdicts
    for f, w in zip(again, written, strict=True):
        assert (f.margin is None) == (w["margin"] is None)
        if f.margin:
            assert f.margin["comparison"] == w["margin"]["comparison"]
            assert f.margin["difference"] == pytest.approx(w["margin"]["difference"], rel=1e-6)
            assert f.margin["uncertainty"] == pytest.approx(w["margin"]["uncertainty"], rel=1e-6)
    record = json.loads(json.dumps(study_record(out)))  # as stored in benchmarks/results
    assert [f["verdict"] for f in record["findings"]] == [verdicts[k] for k in verdicts]
    assert {f.key: f.verdict for f in findings_from_record(study, record)} == verdicts
    basic = record["variants"]["basic"]
    assert set(basic["metrics"]) == {"LV", "RV"} and basic["metrics"]["RV"]["sv_ml"]["uncertainty"] is not None
    assert basic["fr"]["sv_ml"]["uncertainty"] is not None and basic["periodicity_error"] == 5e-4
    assert record["variants"]["half"]["state"] == "failed"


def test_a_single_cycle_leaves_the_uncertainty_unknown_and_the_finding_not_resolved(results_dir):
    from typer.testing import CliRunner

    from heartpatch.cli import app

    out, study, _ = results_dir
    _write_variant(out, study.variants["active_50"], LV["active_50"], "traces", cycles=1)
    res = CliRunner().invoke(app, ["report", str(out)])
    assert res.exit_code == 0, res.output
    by = {f["key"]: f for f in json.loads((out / "findings.json").read_text())["model"]}
    assert by["monotone_in_activation"]["verdict"] == "not resolved"
    assert "uncertainty unknown" in by["monotone_in_activation"]["margin_text"]
    assert by["fibrotic_pumps_less"]["verdict"] == "holds"
    with open(out / "metrics.csv") as fh:
        row = next(r for r in csv.DictReader(fh) if r["variant"] == "active_50")
    assert row["u_lv_sv_ml"] == "" and row["uncertainty"].startswith("unknown: 1 cycle")
    text = " ".join(res.output.split())  # the console wraps lines
    assert "not resolved" in text and "rests on" in text and "uncertainty unknown" in text
    assert "mesh error not estimated" in text


def test_a_mesh_uncertainty_table_adds_to_the_periodicity_part(results_dir):
    from typer.testing import CliRunner

    from heartpatch.cli import app

    out, study, _ = results_dir
    table = {
        "source": "convergence study conv/ (coarse, default, fine)",
        "default": {"LV": {"sv_ml": 0.5}},
        "variants": {"basic": {"LV": {"sv_ml": 1.5}}},
    }
    (out / "mesh_uncertainty.json").write_text(json.dumps(table))
    build_report(out)
    with open(out / "metrics.csv") as fh:
        rows = {r["variant"]: r for r in csv.DictReader(fh)}
    assert float(rows["healthy"]["u_lv_sv_ml"]) == pytest.approx(U_STORED["sv_ml"] + 0.5)
    assert float(rows["basic"]["u_lv_sv_ml"]) == pytest.approx(U_STORED["sv_ml"] + 1.5)
    assert float(rows["healthy"]["u_lv_edv_ml"]) == pytest.approx(U_STORED["edv_ml"])  # no mesh entry
    assert rows["healthy"]["mesh_uncertainty"] == table["source"]
    assert table["source"] in (out / "report.html").read_text()
    # basic vs active_50: SV 53 -> 57 mL, u = 1.6 + 0.6: still resolved
    by = {f["key"]: f for f in json.loads((out / "findings.json").read_text())["model"]}
    assert by["monotone_in_activation"]["verdict"] == "holds"
    assert by["monotone_in_activation"]["margin"]["uncertainty"] == pytest.approx(2.2)
    (out / "mesh_uncertainty.json").write_text(json.dumps({"source": "x", "default": {"LV": {"sv": 0.5}}}))
    res = CliRunner().invoke(app, ["report", str(out)])
    assert res.exit_code != 0 and "unknown metric" in str(res.exception)
    res = CliRunner().invoke(app, ["report", str(out), "--mesh-uncertainty", str(out / "nowhere.json")])
    assert res.exit_code != 0 and "no such file" in str(res.exception)


def test_a_study_without_its_own_table_takes_the_one_stored_for_its_heart(results_dir, tmp_path, monkeypatch):
    """Issue 15 item 4: the report of a study on a built-in heart states that heart's mesh error (the table the
    convergence study stored for it) without the user copying anything; a study's own table wins; a study whose
    variants run on different meshes, or on a user mesh, has no stored table."""
    import copy

    from heartpatch.report import uncertainty as unc

    out, study, _ = results_dir
    mesh = unc.study_mesh(v.config for v in study.variants.values())
    assert mesh is not None
    kind, resolution, degree = mesh
    assert unc.stored_mesh_uncertainty_path(resolution, degree, kind).name == f"{kind}_{resolution}_p{degree}.json"
    table = {"source": "convergence study (coarse vs default)", "variants": {"basic": {"LV": {"sv_ml": 1.5}}}}
    build_report(out)  # the tests' environment: no stored table (HEARTPATCH_MESH_UNCERTAINTY = "none")
    with open(out / "metrics.csv") as fh:
        assert next(csv.DictReader(fh))["mesh_uncertainty"] == unc.MESH_NOT_ESTIMATED
    monkeypatch.setenv(unc.MESH_UNCERTAINTY_DIR_ENV, str(tmp_path / "tables"))
    stored = unc.stored_mesh_uncertainty_path(resolution, degree, kind)
    assert stored.parent == tmp_path / "tables"
    stored.parent.mkdir()
    stored.write_text(json.dumps(table))
    build_report(out)
    with open(out / "metrics.csv") as fh:
        rows = {r["variant"]: r for r in csv.DictReader(fh)}
    assert float(rows["basic"]["u_lv_sv_ml"]) == pytest.approx(U_STORED["sv_ml"] + 1.5)
    assert rows["basic"]["mesh_uncertainty"].startswith(f"stored for the built-in {kind} '{resolution}' P{degree}")
    assert table["source"] in rows["basic"]["mesh_uncertainty"]
    (out / "mesh_uncertainty.json").write_text(json.dumps({"source": "own", "default": {"LV": {"sv_ml": 0.5}}}))
    build_report(out)
    with open(out / "metrics.csv") as fh:
        rows = {r["variant"]: r for r in csv.DictReader(fh)}
    assert rows["basic"]["mesh_uncertainty"] == "own"
    assert float(rows["basic"]["u_lv_sv_ml"]) == pytest.approx(U_STORED["sv_ml"] + 0.5)
    a = next(iter(study.variants.values())).config
    other = copy.deepcopy(a)
    other["geometry"]["resolution"] = "fine" if a["geometry"]["resolution"] != "fine" else "coarse"
    user = copy.deepcopy(a)
    user["geometry"]["kind"] = "file"
    assert unc.study_mesh([a, other]) is None and unc.study_mesh([a, user]) is None
    assert unc.mesh_uncertainty_for(tmp_path / "empty", [a, other]) is None
    with pytest.raises(unc.ConfigError, match="not found"):
        unc.mesh_uncertainty_for(out, [a], tmp_path / "nowhere.json")


def test_an_fr_mesh_part_measured_on_the_fr_replaces_the_propagated_one(results_dir):
    """A table's ``fr`` entry (the convergence study's Richardson on the FR itself) is added to the propagated
    periodicity parts of that FR; an FR without one propagates the totals (periodicity + mesh) of its metrics.
    The record and the findings recomputed from it agree."""
    from heartpatch.metrics import fractional_recovery_uncertainty
    from heartpatch.report.record import findings_from_record, study_record

    out, study, _ = results_dir
    table = {"source": "conv", "default": {"LV": {"sv_ml": 5.0}}, "fr": {"basic": {"sv_ml": 0.01}}}
    (out / "mesh_uncertainty.json").write_text(json.dumps(table))
    build_report(out)
    with open(out / "metrics.csv") as fh:
        rows = {r["variant"]: r for r in csv.DictReader(fh)}

    def propagated(name, mesh_part):
        r, f, h = (rows[n] for n in (name, study.variants[name].reference, study.healthy))
        x = [float(v["lv_sv_ml"]) for v in (r, f, h)]
        return fractional_recovery_uncertainty(*x, *[U_STORED["sv_ml"] + mesh_part] * 3)

    assert float(rows["basic"]["u_fr_sv_ml"]) == pytest.approx(propagated("basic", 0.0) + 0.01)
    assert float(rows["active_50"]["u_fr_sv_ml"]) == pytest.approx(propagated("active_50", 5.0))
    record = study_record(out)
    assert record["variants"]["basic"]["fr"]["sv_ml"]["uncertainty"] == pytest.approx(
        float(rows["basic"]["u_fr_sv_ml"])
    )
    again = findings_from_record(study, record)
    assert [(f.key, f.verdict) for f in again] == [(f["key"], f["verdict"]) for f in record["findings"]]
    html = (out / "report.html").read_text()
    assert "Mesh error of this heart" in html and "± 0.010" in html  # basic's FR(SV) mesh part, as measured
    from rich.console import Console

    from heartpatch.report.html import rebuild_and_summarise

    console = Console(record=True, width=200)
    rebuild_and_summarise(out, console)
    assert "mesh error of this heart (largest over the variants): FR(SV) ± 0.010" in console.export_text()


def test_a_difference_whose_mesh_error_was_measured_takes_it_instead_of_both_sides_mesh_parts(results_dir):
    """Two hearts on one mesh share most of its error: where the table measured the mesh error of a difference
    (``pairs``), a finding resting on it adds that to the two periodicity parts instead of the two mesh parts;
    the record keeps what it takes to recompute the verdicts (periodicity parts, the table)."""
    from heartpatch.report.record import findings_from_record, study_record

    out, study, _ = results_dir
    big = {"sv_ml": 50.0, "sw_j": 5.0}  # far beyond any difference here: every comparison would be unresolved
    table = {"source": "conv", "default": {"LV": big}, "pairs": {"fibrotic|healthy": {"sv_ml": 0.1, "sw_j": 0.001}}}
    (out / "mesh_uncertainty.json").write_text(json.dumps(table))
    build_report(out)
    by = {f["key"]: f for f in json.loads((out / "findings.json").read_text())["model"]}
    f = by["fibrotic_pumps_less"]
    assert f["verdict"] == "holds", f
    m = f["margin"]["metric"]
    assert f["margin"]["uncertainty"] == pytest.approx(2 * U_STORED[m] + table["pairs"]["fibrotic|healthy"][m])
    assert by["monotone_in_activation"]["verdict"] == "not resolved"  # no pair measured: both mesh parts
    record = study_record(out)
    assert record["uncertainty"]["mesh_table"]["pairs"] == table["pairs"]
    assert record["variants"]["healthy"]["metrics"]["LV"]["sv_ml"]["periodicity"] == pytest.approx(U_STORED["sv_ml"])
    again = findings_from_record(study, record)
    assert [(g.key, g.verdict) for g in again] == [(g["key"], g["verdict"]) for g in record["findings"]]


def test_the_benchmark_record_keeps_every_metric(results_dir):
    """benchmarks/study.py: the record of a finished study has every metric with its uncertainty and the
    verdicts, next to the timings."""
    import importlib.util
    import pathlib

    out, study, _ = results_dir
    (out / "run.json").write_text(
        json.dumps(
            {
                "study": study.name,
                "preset": None,
                "jobs": 2,
                "wall_seconds": 100.0,
                "variants": {n: {"state": "done", "seconds": 10.0} for n in LV},
            }
        )
    )
    path = pathlib.Path(__file__).resolve().parent.parent / "benchmarks" / "study.py"
    spec = importlib.util.spec_from_file_location("benchmark_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    data = mod.summarise(out)
    row = data["variants"]["surface"]
    assert row["lv_sv_ml"] == pytest.approx(50.0)
    for c in ("LV", "RV"):
        assert set(row["metrics"][c]) == {"edv_ml", "esv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg"}
    assert row["metrics"]["LV"]["edv_ml"]["uncertainty"] == pytest.approx(0.3, abs=1e-2)
    assert row["fr"]["sv_ml"]["value"] is not None
    assert [f["key"] for f in data["findings"]] == [k for k, *_ in FINDINGS]
    assert data["uncertainty"]["mesh"] == "mesh error not estimated"
    # the paper's Table 3 beside ours: its values, its FR recomputed from them, and the markdown table with the
    # infarct's cost in both
    fib = data["variants"]["fibrotic"]
    assert fib["paper"]["sv_ml"] == pytest.approx(57.92) and row["paper"]["sv_ml"] is None  # surface: none given
    lines = mod.paper_table(data["variants"])
    assert any(line.startswith("| fibrotic |") and "| 57.92 |" in line for line in lines)
    assert "sv_ml" in lines[-1] and "paper -13.3 %" in lines[-1]  # the infarct's cost: 57.92 vs 66.82 mL


def test_fiber_stretch_uses_the_last_cycle_and_notes_a_missing_snapshot(results_dir):
    """The picture is drawn from the latest cycle's snapshot; a variant without one is named with the file it lacks."""
    from heartpatch.report import render_fiber_stretch

    out, study, _ = results_dir
    results = collect_results(out, study)
    basic, surface = results["basic"].run, results["surface"].run
    basic.snapshot(2, 0.2).unlink()
    basic.snapshot(1, 0.5).write_text("not a snapshot at 0.2 T")
    surface.snapshot(1, 0.2).write_text("an older cycle: never read")
    assert surface.last_snapshot(0.2) == surface.snapshot(2, 0.2)
    pictures, notes = render_fiber_stretch(study, results, out / "figures")
    assert set(pictures) == {"healthy", "surface"}
    assert notes == [f"{study.variants['basic'].label}: no field snapshot at t = 0.2 T (fields/cycleNN_0.200T.vtu)"]


def test_report_of_a_directory_without_a_study(tmp_path):
    from typer.testing import CliRunner

    from heartpatch.cli import app

    res = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert res.exit_code != 0
    assert "not a study results directory" in str(res.exception)


def _stored_tables():
    from importlib import resources

    root = Path(str(resources.files("heartpatch") / "data" / "mesh_uncertainty"))
    return sorted(root.glob("*.json")) if root.is_dir() else []


@pytest.mark.parametrize("path", _stored_tables() or [None], ids=lambda p: "none stored" if p is None else p.name)
def test_each_stored_mesh_table_is_valid_and_names_its_heart(path):
    """A table stored in the package (benchmarks/convergence.py --store) reads, says where it comes from, and is
    the one its heart looks up: its file name is that of its 'mesh' entry."""
    from heartpatch.geometry import RESOLUTIONS
    from heartpatch.report.uncertainty import read_mesh_uncertainty

    if path is None:
        pytest.skip("no mesh-uncertainty table stored in the package yet")
    table = read_mesh_uncertainty(path)
    mesh = json.loads(path.read_text())["mesh"]
    assert (
        mesh["resolution"] in RESOLUTIONS and path.name == f"{mesh['kind']}_{mesh['resolution']}_p{mesh['degree']}.json"
    )
    assert "mesh convergence study" in table.source and table.variants and table.fr
    for name, chambers in table.variants.items():
        assert set(chambers) == {"LV", "RV"} and all(u >= 0 for c in chambers.values() for u in c.values()), name


@pytest.mark.parametrize("preset", ["quick", None])
def test_the_paper_study_states_its_mesh_error_from_a_clean_checkout(preset, monkeypatch):
    """Issue 15 item 4: the README's main job (the quick preset, coarse P2) and the paper study itself (default
    P2) run on built-in hearts with a stored convergence table, which covers the variants of the convergence
    study, each with its metrics and its FRs."""
    from heartpatch.report import uncertainty as unc
    from heartpatch.study import load_study

    monkeypatch.delenv(unc.MESH_UNCERTAINTY_DIR_ENV, raising=False)
    study = load_study("paper", preset=preset)
    kind, resolution, degree = unc.study_mesh(v.config for v in study.variants.values())
    table = unc.mesh_uncertainty_for("/nonexistent", [v.config for v in study.variants.values()])
    assert table is not None, f"no mesh-uncertainty table stored for the {kind} {resolution} P{degree} heart"
    assert table.source.startswith(f"stored for the built-in {kind} '{resolution}' P{degree} heart")
    for name in ("healthy", "fibrotic", "basic", "surface"):
        assert table.get(name, "LV", "sv_ml") is not None, name
    assert table.get_fr("basic", "sv_ml") is not None and table.get_fr("surface", "sw_j") is not None


def test_the_report_says_how_each_periodicity_part_was_obtained():
    """A run that stored the surrogate's predicted distance, one that stored the change alone (written before the
    prediction, or its fixed point failed), one with a single cycle: each variant's status says which, and the
    study's method lists both methods when its runs mix them."""
    from types import SimpleNamespace

    from heartpatch.metrics import REPORTED, UNCERTAINTY_METHOD, UNCERTAINTY_METHOD_CHANGE_ONLY, uncertainty_record
    from heartpatch.report.uncertainty import periodicity_method, uncertainty_status

    last = {c: {k: 1.0 for k in REPORTED} for c in ("LV", "RV")}
    prev = {c: {k: 1.1 for k in REPORTED} for c in ("LV", "RV")}
    pred = {c: {k: 0.3 for k in REPORTED} for c in ("LV", "RV")}

    def done(rec):
        return SimpleNamespace(state="done", uncertainty=rec)

    a, b = done(uncertainty_record(last, prev, predicted=pred)), done(uncertainty_record(last, prev))
    c = done(uncertainty_record(last, None, "1 cycle(s) run", predicted=pred))
    assert uncertainty_status(a) == "last-cycle change and predicted distance"
    assert a.uncertainty["LV"]["sv_ml"] == pytest.approx(0.3)  # the prediction, larger than the 0.1 change
    assert uncertainty_status(b) == "last-cycle change" and b.uncertainty["LV"]["sv_ml"] == pytest.approx(0.1)
    assert uncertainty_status(c) == "unknown: 1 cycle(s) run" and c.uncertainty["LV"] is None
    assert periodicity_method({"a": a}) == UNCERTAINTY_METHOD
    assert periodicity_method({"a": a, "b": b}) == sorted([UNCERTAINTY_METHOD, UNCERTAINTY_METHOD_CHANGE_ONLY])
