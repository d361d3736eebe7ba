"""The paper calibration's record as a benchmark result: every coupled 3D design, its cost and its errors.

    python benchmarks/calibration.py CALIBRATION_DIR [--probe RUN_DIR ...] [--name calibration]

CALIBRATION_DIR is the ``--out`` of ``heartpatch calibrate paper`` (``calibration.json`` and ``design_<k>/run``).
Writes ``benchmarks/results/<name>.{md,json}``: the targets, each design's unknowns, its 3D LV/RV metrics and
errors against the paper's healthy heart, the cycles and seconds of its 3D run, the surrogate solve that proposed
the next design, and the activation during filling of every design, recomputed from its run's traces
(:func:`heartpatch.calibration.pvsurrogate.alpha_during_filling`: the criterion alpha < 1 % of its peak while the
inflow valve is open, and its isovolumic bound, the alpha at which a quasi-static ventricle's inflow valve opens
whatever the timing of the relaxation). ``--probe`` adds other coupled runs of the calibrated heart (a directory
with ``activation.csv`` and ``run/``, e.g. another ``t_off`` per ventricle) to the filling table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from _common import commit, machine, write

from heartpatch.activation import ActivationTable
from heartpatch.calibration.pvsurrogate import FILLING_ALPHA_THRESHOLD, alpha_during_filling
from heartpatch.rundir import RunDirectory


def filling(run_dir: Path, T: float) -> dict:
    """alpha during filling over the last cycle of the coupled run in ``run_dir/run`` (its table
    ``run_dir/activation.csv`` gives each ventricle's t_off: the first time after its peak with alpha = 0)."""
    traces = RunDirectory(run_dir / "run").read_traces()
    t = np.asarray(traces["t"])
    sl = slice(int(np.searchsorted(t, t[-1] - T - 1e-9)), t.size)
    rec = alpha_during_filling(traces, sl)
    table = ActivationTable.read_csv(run_dir / "activation.csv", T)
    for c, f in rec.items():
        a = table.alpha[c]
        after = np.flatnonzero((np.arange(a.size) > np.argmax(a)) & (a == 0.0))
        f["t_off_s"] = float(table.t[after[0]]) if after.size else None
        open_ = np.asarray(traces["q_mv" if c == "LV" else "q_tv"])[sl] > 0.0
        i = np.flatnonzero(open_[1:] & ~open_[:-1]) + 1
        f["inflow_valve_opens_s"] = float(np.mod(t[sl][i[0]], T)) if i.size else None
    return rec


def _filling_row(label: str, rec: dict) -> str:
    cells = [label]
    for c in ("LV", "RV"):
        f = rec[c]
        b = f.get("isovolumic_bound") or {}
        cells += [
            f"{f['t_off_s']:.3f}" if f["t_off_s"] is not None else "-",
            f"{f['inflow_valve_opens_s']:.3f}" if f["inflow_valve_opens_s"] is not None else "-",
            f"{f['max_alpha_over_peak']:.4f}",
            f"{f['filling_time_with_alpha_above_1pct_s'] * 1e3:.0f}",
            f"{b['alpha_over_peak']:.4f}" if b else "-",
            f"{b['p_at_zero_alpha_mmhg']:.2f} / {b['p_atrium_mmhg']:.2f}" if b else "-",
        ]
    met = all(rec[c]["criterion_met"] for c in ("LV", "RV"))
    return "| " + " | ".join(cells) + f" | {met} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("directory", type=Path)
    ap.add_argument("--probe", type=Path, action="append", default=[], help="another run of the calibrated heart")
    ap.add_argument("--name", default="calibration")
    args = ap.parse_args()
    rec = json.loads((args.directory / "calibration.json").read_text())
    rows = []
    for k, h in enumerate(rec["history"]):
        run = json.loads((args.directory / f"design_{k}" / "run" / "metrics.json").read_text())
        lv, rv, err = h["metrics_3d"]["LV"], h["metrics_3d"]["RV"], h["errors"]
        rows.append(
            {
                "design": k,
                "theta": h["design"],
                "LV": {q: lv[q] for q in ("edv_ml", "sv_ml", "ef", "p_peak_mmhg", "sw_j")},
                "RV": {q: rv[q] for q in ("edv_ml", "sv_ml", "p_peak_mmhg")},
                "errors": err,
                "cycles": run["cycles"],
                "periodicity_errors": run["periodicity_errors"],
                "seconds_per_cycle": run["seconds_per_cycle"],
                "surrogate_beats": (h.get("surrogate") or {}).get("solve", {}).get("surrogate_beats"),
                "filling": filling(args.directory / f"design_{k}", rec["T_s"]),
            }
        )
    probes = {str(p): filling(p, rec["T_s"]) for p in args.probe}
    data = {"machine": machine(), "commit": commit(), "record": str(args.directory), "designs": rows, "probes": probes}
    data.update({k: rec[k] for k in ("targets", "achieved", "design", "seconds")})
    stored = rows[int(rec["achieved"]["design_run"].split("_")[1])]["filling"]
    data["alpha_during_filling"] = {
        "criterion": f"alpha < {FILLING_ALPHA_THRESHOLD:g} x its peak whenever the inflow valve is open (last cycle)",
        "criterion_met": all(stored[c]["criterion_met"] for c in ("LV", "RV")),
        "source": "recomputed from the stored design's run traces",
        **stored,
    }
    t = rec["targets"]
    md = [
        "# Calibration to the paper's healthy heart (`heartpatch calibrate paper`)",
        "",
        f"machine: {data['machine']}; commit {data['commit']}; {rec['summary']}; total {rec['seconds']:.0f} s",
        "",
        f"targets (paper Table 3, healthy LV): SV {t['sv_ml']} mL, EF {t['ef']}, peak {t['p_peak_mmhg']} mmHg, "
        f"SW {t['sw_j']} J (EDV {t['edv_ml']:.1f} mL); RV peak {t['rv_peak_mmhg']} mmHg; tolerance "
        f"{t['rel_tol']:.0%} (EF {t['ef_tol']})",
        "",
        "| design | alpha_LV kPa | alpha_RV kPa | R_ar_sys | C_ar_sys | p_ven_sys_0 kPa | R_ar_pul | LV EDV mL | "
        "LV SV mL | LV EF | LV peak mmHg | LV SW J | RV EDV mL | RV SV mL | RV peak mmHg | met | cycles | s/cycle | "
        "surrogate beats |",
        "|" + "---|" * 19,
    ]
    for r in rows:
        th, lv, rv = r["theta"], r["LV"], r["RV"]
        md.append(
            f"| {r['design']} | {th['alpha_peak_LV']:.2f} | {th['alpha_peak_RV']:.2f} | {th['R_ar_sys']:.4g} | "
            f"{th['C_ar_sys']:.5g} | {th['p_ven_sys_0']:.4f} | {th.get('R_ar_pul', float('nan')):.4g} | "
            f"{lv['edv_ml']:.2f} | {lv['sv_ml']:.2f} | {lv['ef']:.4f} | {lv['p_peak_mmhg']:.2f} | "
            f"{lv['sw_j']:.4f} | {rv['edv_ml']:.1f} | {rv['sv_ml']:.2f} | {rv['p_peak_mmhg']:.2f} | "
            f"{r['errors']['met']} | {r['cycles']} | {sum(r['seconds_per_cycle']) / len(r['seconds_per_cycle']):.0f} | "
            f"{r['surrogate_beats'] if r['surrogate_beats'] is not None else '-'} |"
        )
    a = rec["achieved"]["errors"]
    md += [
        "",
        f"stored: {rec['achieved']['design_run']}; LV relative errors "
        + ", ".join(f"{k} {v:+.2%}" for k, v in a["LV_relative"].items())
        + f"; EF {a['LV_ef_absolute']:+.4f}; RV peak {a['RV_p_peak_mmhg']:.1f} mmHg; "
        f"SV_RV vs SV_LV {a['RV_sv_relative_to_LV']:+.2%}; met: {a['met']}",
        "",
        "activation during filling (inflow valve open, last cycle), recomputed from each run's traces; criterion: "
        "alpha < 1 % of its peak whenever the inflow valve is open. Isovolumic bound: alpha / peak at which the "
        "inflow valve of a quasi-static ventricle opens whatever the timing of the relaxation, (p_at - p_es) / k "
        "from p = p_es + k alpha on the last two isovolumic samples; above 0.01 no t_off meets the criterion.",
        "",
        "| run | LV t_off s | LV opens s | LV max alpha/peak | LV ms > 1 % | LV bound | LV p_es / p_at mmHg | "
        "RV t_off s | RV opens s | RV max alpha/peak | RV ms > 1 % | RV bound | RV p_es / p_at mmHg | met |",
        "|" + "---|" * 14,
        *(_filling_row(f"design_{r['design']}", r["filling"]) for r in rows),
        *(_filling_row(f"probe {Path(p).name}", f) for p, f in probes.items()),
        "",
        f"filling criterion of the stored design met: {data['alpha_during_filling']['criterion_met']}",
        "",
    ]
    write(args.name, data, "\n".join(md))


if __name__ == "__main__":
    main()
