"""Benchmark: the paper's dynamic problem (rho u'', SPEC 3) against the study's quasi-static one (issue 14, item 5).

Runs the same variants of the paper study (default: healthy, fibrotic, active_50 and surface) twice through the study
runner, once with ``heartbeat.mode = "quasistatic"`` and once with ``"dynamic"`` (generalized-alpha, rho = 1.055e-6
kg/mm^3), each to its periodic state (``max_cycles``, ``periodicity_tol`` of the study unless overridden), on the
calibrated heart of ``--resolution``. The variants keep the study's ``start_from`` within each mode (the fibrotic
heart and the transmural patch start from that mode's periodic healthy heart); a dynamic run cannot start from a
quasi-static state (the study refuses a start across modes), so the dynamic healthy and surface hearts start from
rest without the quasi-static PV prefit.

For every metric (LV and RV EDV, ESV, SV, EF, SW, peak pressure) and every LV fractional recovery it records the
quasi-static value, the dynamic value, their difference, and the numerical uncertainty of that difference (the
two uncertainties of :mod:`heartpatch.report.uncertainty` added, as everywhere in the report: deterministic errors
of unknown sign): a difference is *resolved* when it
exceeds that uncertainty. Written to ``benchmarks/results/dynamics_<resolution>.{json,md}``; each mode's study
directory stays under ``--out`` and a re-run resumes it (the study cache).

    python benchmarks/dynamics.py --resolution coarse --out results/dynamics_coarse
    python benchmarks/dynamics.py --resolution default --out results/dynamics_default   # the issue's heart (hours)
"""

from __future__ import annotations

import argparse
import re
import sys
import time
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

from heartpatch.report.findings import METRICS  # noqa: E402
from heartpatch.report.record import study_record  # noqa: E402
from heartpatch.report.uncertainty import CHAMBERS  # noqa: E402
from heartpatch.study import parse_study, run_study  # noqa: E402

PAPER = Path(__file__).resolve().parent.parent / "src" / "heartpatch" / "data" / "studies" / "paper.toml"
MODES = ("quasistatic", "dynamic")
VARIANTS = ["healthy", "fibrotic", "active_50", "surface"]


def mode_study(mode: str, resolution: str, max_cycles: int | None, tol: float | None):
    """The paper study with a preset that runs ``mode`` on ``resolution`` (every other key as the study has it)."""
    text = PAPER.read_text()
    data = tomllib.loads(text)
    heartbeat: dict = {"mode": mode}
    if max_cycles is not None:
        heartbeat["max_cycles"] = max_cycles
    if tol is not None:
        heartbeat["periodicity_tol"] = tol
    data.setdefault("presets", {})[mode] = {"geometry": {"resolution": resolution}, "heartbeat": heartbeat}
    return parse_study(data, source=str(PAPER), root=PAPER.parent, preset=mode, text=text)


def difference(qs: dict | None, dyn: dict | None) -> dict:
    """``dyn - qs`` with the sum of their uncertainties, and whether it is resolved."""
    if not qs or not dyn or qs.get("value") is None or dyn.get("value") is None:
        return {"quasistatic": qs, "dynamic": dyn, "difference": None, "uncertainty": None, "resolved": None}
    d = dyn["value"] - qs["value"]
    us = [x.get("uncertainty") for x in (qs, dyn)]
    u = None if any(v is None for v in us) else sum(us)  # added: errors of unknown sign (report.uncertainty)
    rel = d / qs["value"] if qs["value"] else None
    return {
        "quasistatic": qs,
        "dynamic": dyn,
        "difference": d,
        "relative": rel,
        "uncertainty": u,
        "resolved": None if u is None else abs(d) > u,
    }


CYCLE_LINE = re.compile(r"^cycle (\d+): ([0-9.]+) s, periodicity error ([0-9.eE+-]+)")
INFO = ("state", "message", "cycle_log", "cycles")


def cycle_log(out: Path, name: str) -> list[dict]:
    """Seconds and periodicity error of each cycle a variant has run, from its run log (finished or not)."""
    logs = sorted((out / "variants").glob(f"{name}.tmp-*/run.log")) + [out / "variants" / name / "run.log"]
    for log in logs:
        if log.is_file():
            rows = [CYCLE_LINE.match(line) for line in log.read_text(errors="replace").splitlines()]
            return [{"cycle": int(m[1]), "seconds": float(m[2]), "periodicity_error": float(m[3])} for m in rows if m]
    return []


def compare(records: dict, variants: list[str], outs: dict) -> dict:
    rows = {}
    for name in variants:
        q, y = (records[m]["variants"].get(name, {}) for m in MODES)
        row = {
            "state": {m: records[m]["variants"].get(name, {}).get("state", "not run") for m in MODES},
            "message": {m: records[m]["variants"].get(name, {}).get("message") for m in MODES},
            "cycle_log": {m: cycle_log(outs[m], name) for m in MODES},
            "cycles": {m: records[m]["variants"].get(name, {}).get("cycles") for m in MODES},
        }
        for c in CHAMBERS:
            for k in METRICS:
                row[f"{c} {k}"] = difference(
                    q.get("metrics", {}).get(c, {}).get(k), y.get("metrics", {}).get(c, {}).get(k)
                )
        for k in METRICS:
            row[f"FR {k}"] = difference(q.get("fr", {}).get(k), y.get("fr", {}).get(k))
        rows[name] = row
    return rows


def _v(x: dict | None, digits: int = 4) -> str:
    if not x or x.get("value") is None:
        return "-"
    u = x.get("uncertainty")
    return f"{x['value']:.{digits}g} ± {'?' if u is None else f'{u:.2g}'}"


def to_markdown(data: dict) -> str:
    lines = [
        f"# Dynamic vs quasi-static heartbeat ({data['resolution']} heart, calibrated healthy case)\n",
        f"machine: {data['machine']}; commit {data['commit']}\n",
        *(f"remark: {r}\n" for r in data["remarks"]),
        "Each mode runs the variants to their periodic state through the study runner; `difference` is dynamic minus "
        "quasi-static, `u` the sum of the two numerical uncertainties "
        f"({data['uncertainty_method']}); resolved = |difference| > u.\n",
        "| mode | wall s |",
        "|---|---|",
        *(f"| {m} | {data['seconds'][m]:.0f} |" for m in MODES if data["seconds"].get(m) is not None),
        "",
    ]
    for name, row in data["variants"].items():
        cyc = row["cycles"]
        lines.append(f"## {name} (cycles: quasi-static {cyc['quasistatic']}, dynamic {cyc['dynamic']})\n")
        for m in MODES:
            log = row["cycle_log"][m]
            state = row["state"][m] + (f": {row['message'][m]}" if row["message"][m] else "")
            per = ", ".join(f"{c['seconds']:.0f} s / {c['periodicity_error']:.2g}" for c in log)
            lines.append(f"- {m}: {state}; per cycle (wall / periodicity error): {per or '-'}")
        lines += [
            "",
            "| quantity | quasi-static | dynamic | difference | relative | u | resolved |",
            "|---|---|---|---|---|---|---|",
        ]
        for key, d in row.items():
            if key in INFO or d["quasistatic"] is None:
                continue
            diff = "-" if d["difference"] is None else f"{d['difference']:+.4g}"
            rel = "-" if d.get("relative") is None else f"{100 * d['relative']:+.2f} %"
            u = "-" if d["uncertainty"] is None else f"{d['uncertainty']:.2g}"
            res = {True: "yes", False: "no", None: "-"}[d["resolved"]]
            lines.append(f"| {key} | {_v(d['quasistatic'])} | {_v(d['dynamic'])} | {diff} | {rel} | {u} | {res} |")
        lines.append("")
    resolved = [
        (n, k) for n, row in data["variants"].items() for k, d in row.items() if k not in INFO and d["resolved"]
    ]
    measured = [d for row in data["variants"].values() for k, d in row.items() if k not in INFO and d["difference"]]
    if not measured:
        lines.append("No difference measured: no variant finished in both modes.\n")
        return "\n".join(lines)
    lines.append(
        "Resolved differences: "
        + (", ".join(f"{n} {k}" for n, k in resolved) if resolved else "none (every difference within its uncertainty)")
        + "\n"
    )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", default="coarse")
    ap.add_argument("--variants", nargs="+", default=VARIANTS)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--max-cycles", type=int, help="override the study's max_cycles")
    ap.add_argument("--periodicity-tol", type=float, help="override the study's periodicity_tol")
    ap.add_argument("--out", type=Path, required=True, help="directory of the two studies (re-running resumes them)")
    ap.add_argument("--remark", action="append", default=[], help="a line on the conditions of the run")
    ap.add_argument(
        "--summarise",
        action="store_true",
        help="write the record of the studies under --out as they are (finished variants compared, the others "
        "listed with their state and the cycles they ran), without running anything",
    )
    args = ap.parse_args()
    commit = _common.commit()
    records, seconds, outs = {}, {}, {m: args.out / m for m in MODES}
    for mode in MODES:
        if not args.summarise:
            study = mode_study(mode, args.resolution, args.max_cycles, args.periodicity_tol)
            t0 = time.perf_counter()
            run_study(study, outs[mode], jobs=args.jobs, only=args.variants)  # a failed variant is in the record
            seconds[mode] = time.perf_counter() - t0
        records[mode] = study_record(outs[mode])
    data = {
        "benchmark": "dynamic vs quasi-static",
        "resolution": args.resolution,
        "machine": _common.machine(),
        "commit": commit,
        "remarks": args.remark,
        "seconds": seconds,
        "uncertainty_method": records["quasistatic"]["uncertainty"]["method"],
        "variants": compare(records, args.variants, outs),
    }
    _common.write(f"dynamics_{args.resolution}", data, to_markdown(data))


if __name__ == "__main__":
    main()
