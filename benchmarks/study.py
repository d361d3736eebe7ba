"""Benchmark: wall time of the paper's patch study on this machine, per variant and in total.

Runs ``heartpatch study paper --preset PRESET --jobs JOBS --out DIR`` (a fresh DIR unless ``--out`` names a finished
run, whose recorded times are then summarised without recomputing) and writes the figures to
``benchmarks/results/study_<preset>.{json,md}``: total wall time, per-variant wall time (each variant is one
process; ``jobs`` of them at a time), cycles run and the periodicity error of the last cycle, and the full record
of the results (:func:`heartpatch.report.record.study_record`): per variant LV and RV EDV, ESV, SV, EF, SW, peak
pressure and the LV fractional recoveries, each with its numerical uncertainty, and the findings' verdicts, so
that every finding can be recomputed from the JSON alone (``findings_from_record``).

Records written before this (study_default.json, study_quick.json of December 2026) hold the LV SV only; their
result directories are gone, so they cannot be re-summarised and stay as they are until the next run.

    python benchmarks/study.py --preset quick              # the README's main job (~20 min on 2 cores)
    python benchmarks/study.py --preset default --out DIR  # the 22 variants on the default heart (hours)

A study that was interrupted and resumed spans several invocations of the runner; its ``run.json`` records the
last one only. Pass the wall time of each earlier invocation whose finished variants the last one took from the
cache with ``--earlier-invocation-seconds`` (from the variants' run logs); the total is then their sum, and the
figures say so.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

from heartpatch.metrics import add_uncertainties  # noqa: E402
from heartpatch.report.record import study_record  # noqa: E402
from heartpatch.study import read_run_json, variant_run  # noqa: E402


def summarise(out: Path) -> dict:
    """Per-variant figures from a finished study directory (its run.json, each variant's metrics.json) and the
    full record of its results with uncertainties and findings (:func:`study_record`)."""
    run = read_run_json(out)
    record = study_record(out)
    rows = {}
    for name, v in run["variants"].items():
        row = {"state": v["state"], "seconds": v["seconds"]}
        rd = variant_run(out, name)
        if rd.has_metrics():
            m = rd.read_metrics()
            row.update(
                cycles=m.get("cycles"),
                periodicity_error=(m.get("periodicity_errors") or [None])[-1],
                dofs=m.get("dofs"),
                lv_sv_ml=m["metrics"]["LV"]["sv_ml"],
                seconds_per_cycle=m.get("seconds_per_cycle"),
            )
        rec = record["variants"].get(name, {})
        row.update({k: rec[k] for k in ("metrics", "fr", "uncertainty", "paper") if k in rec})
        rows[name] = row
    return {
        "study": run["study"],
        "preset": run["preset"],
        "jobs": run["jobs"],
        "wall_seconds": run["wall_seconds"],
        "uncertainty": record["uncertainty"],
        "variants": rows,
        "findings": record["findings"],
        "findings_paper": record["findings_paper"],
    }


def _pm(x: dict | None, digits: int) -> str:
    if not x or x.get("value") is None:
        return ""
    u = x.get("uncertainty")
    return f"{x['value']:.{digits}f} ± {'?' if u is None else f'{u:.2g}'}"


def paper_table(variants: dict) -> list[str]:
    """Markdown: each variant's LV SV, SW, EF, peak pressure and FR(SV), FR(SW) beside the paper's Table 3 (SPEC 10),
    and the infarct's cost (fibrotic against healthy) in both."""
    keys = [("sv_ml", 2), ("sw_j", 4), ("ef", 4), ("p_peak_mmhg", 1)]
    head = "| variant | " + " | ".join(f"{k} here | {k} paper" for k, _ in keys)
    head += " | FR SV here | FR SV paper | FR SW here | FR SW paper |"
    lines = ["Against the paper's Table 3 (LV; the paper's values exact, ours ± numerical uncertainty):", "", head]
    lines.append("|---" * (1 + 2 * len(keys) + 4) + "|")
    for name, r in variants.items():
        lv, fr, paper = r.get("metrics", {}).get("LV", {}), r.get("fr", {}), r.get("paper") or {}
        if not lv:
            continue
        cells = [name]
        for k, d in keys:
            cells += [_pm(lv.get(k), d), "" if paper.get(k) is None else f"{paper[k]:.{d}f}"]
        for k in ("sv_ml", "sw_j"):
            p = paper.get(f"fr_{k}")
            cells += [_pm(fr.get(k), 3), "" if p is None else f"{p:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    h, f = (variants.get(n, {}) for n in ("healthy", "fibrotic"))
    cost = []
    for k, _ in keys:
        xh, xf = (v.get("metrics", {}).get("LV", {}).get(k) for v in (h, f))
        ph, pf = ((v.get("paper") or {}).get(k) for v in (h, f))
        if xh and xf and xh.get("value") and xf.get("value") is not None:
            here = 100.0 * (xf["value"] - xh["value"]) / xh["value"]
            u_diff = add_uncertainties(xh.get("uncertainty"), xf.get("uncertainty"))  # worst case, as in the report
            u = "" if u_diff is None else f" ± {100.0 * u_diff / xh['value']:.2g}"
            there = "" if not ph or pf is None else f", paper {100.0 * (pf - ph) / ph:+.1f} %"
            cost.append(f"{k} {here:+.1f}{u} %{there}")
    if cost:
        lines += ["", "The infarct's cost (fibrotic vs healthy, LV): " + "; ".join(cost) + "."]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick", help="a preset of the paper study, or 'default' for none")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, help="results directory (default: a fresh temporary one)")
    ap.add_argument(
        "--earlier-invocation-seconds",
        type=float,
        action="append",
        default=[],
        metavar="S",
        help="wall time of an earlier invocation of the same study, whose finished variants were reused",
    )
    ap.add_argument(
        "--remark",
        action="append",
        default=[],
        help="a line on the conditions of the run (e.g. other work on the machine), kept with the figures",
    )
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "study"
        run = read_run_json(out)
        # a fresh or an interrupted study is (re)run: the runner resumes it and takes the finished variants as cached
        if run is None or any(v["state"] not in ("done", "cached") for v in run["variants"].values()):
            cmd = [
                str(Path(sys.executable).with_name("heartpatch")),
                "study",
                "paper",
                "--jobs",
                str(args.jobs),
                "--out",
                str(out),
                "--no-report",
            ]
            if args.preset != "default":
                cmd += ["--preset", args.preset]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True)
            print(f"study took {time.perf_counter() - t0:.0f} s")
        data = {"benchmark": "paper study", "machine": _common.machine(), **summarise(out)}
    data["last_invocation_seconds"] = data["wall_seconds"]
    data["earlier_invocations_seconds"] = args.earlier_invocation_seconds
    data["wall_seconds"] += sum(args.earlier_invocation_seconds)
    data["remarks"] = args.remark
    split = ""
    if args.earlier_invocation_seconds:
        parts = " + ".join(f"{s:.0f}" for s in [*args.earlier_invocation_seconds, data["last_invocation_seconds"]])
        n = len(args.earlier_invocation_seconds) + 1
        split = f" = {parts} s over {n} invocations (the last reused the finished variants of the earlier)"
    lines = [
        f"# Paper study benchmark, preset {data['preset'] or 'default'}\n",
        f"machine: {data['machine']}\n",
        f"total wall time: {data['wall_seconds']:.0f} s ({data['wall_seconds'] / 60:.1f} min) for "
        f"{len(data['variants'])} variants, {data['jobs']} at a time{split}\n",
        *(f"remark: {r}\n" for r in args.remark),
        f"uncertainties: {data['uncertainty']['method']}; {data['uncertainty']['mesh']}; the paper's table exact\n",
        "| variant | state | wall s | cycles | periodicity error (last cycle) | LV EDV mL | LV SV mL | LV EF | LV SW J "
        "| LV peak mmHg | FR SV | FR SW |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in data["variants"].items():
        err = r.get("periodicity_error")
        lv, fr = r.get("metrics", {}).get("LV", {}), r.get("fr", {})
        cells = [
            name,
            r["state"],
            "" if r["seconds"] is None else f"{r['seconds']:.0f}",
            str(r.get("cycles", "")),
            "" if err is None else f"{err:.1e}",
            _pm(lv.get("edv_ml"), 2),
            _pm(lv.get("sv_ml"), 2),
            _pm(lv.get("ef"), 4),
            _pm(lv.get("sw_j"), 4),
            _pm(lv.get("p_peak_mmhg"), 1),
            _pm(fr.get("sv_ml"), 3),
            _pm(fr.get("sw_j"), 3),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", *paper_table(data["variants"])]
    lines += ["", "| finding | verdict | rests on | paper's table |", "|---|---|---|---|"]
    for i, f in enumerate(data["findings"]):
        p = (data["findings_paper"] or [None] * len(data["findings"]))[i]
        lines.append(f"| {f['statement']} | {f['verdict']} | {f['margin_text']} | {p['verdict'] if p else ''} |")
    _common.write(f"study_{data['preset'] or 'default'}", data, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
