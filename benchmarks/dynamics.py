"""Benchmark: the paper's dynamic problem (rho u'', SPEC 3) against the study's quasi-static one (issue 14, item 5).

Runs variants of the paper study (default: healthy, fibrotic, active_50 and surface) quasi-static to their periodic
state (``max_cycles``, ``periodicity_tol`` of the study), and then each once more with ``heartbeat.mode =
"dynamic"`` (generalized-alpha, rho = 1.055e-6 kg/mm^3) from its own quasi-static periodic state with the wall at
rest (``start_from``; the dynamic beat has no PV prefit, and from rest its closed loop relaxes over tens of cycles),
for ``--dynamic-cycles`` cycles or until periodic. Both are variants of one study (``<name>`` and
``<name>_dynamic``) on the calibrated heart of ``--resolution``, through the study runner (cache, resume, jobs).

For every metric (LV and RV EDV, ESV, SV, EF, SW, peak pressure) and every LV fractional recovery it records the
quasi-static value, the dynamic value, their difference, and the numerical uncertainty of that difference (the
two periodicity uncertainties of :mod:`heartpatch.report.uncertainty` added, as everywhere in the report:
deterministic errors of unknown sign; no mesh part, since both modes share the mesh): a difference is *resolved*
when it exceeds that uncertainty. Written to ``benchmarks/results/dynamics_<resolution>.{json,md}``; each mode's study
directory stays under ``--out`` and a re-run resumes it (the study cache).

    python benchmarks/dynamics.py --resolution coarse --out results/dynamics_coarse
    python benchmarks/dynamics.py --resolution default --out results/dynamics_default   # the issue's heart (hours)

The dynamic FRs are those of the dynamic variants against the dynamic healthy and fibrotic hearts.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

from heartpatch.metrics import add_uncertainties, fractional_recovery, fractional_recovery_uncertainty  # noqa: E402
from heartpatch.report.findings import METRICS  # noqa: E402
from heartpatch.report.record import study_record  # noqa: E402
from heartpatch.report.uncertainty import CHAMBERS, MESH_UNCERTAINTY_DIR_ENV  # noqa: E402
from heartpatch.study import parse_study, run_study  # noqa: E402

PAPER = Path(__file__).resolve().parent.parent / "src" / "heartpatch" / "data" / "studies" / "paper.toml"
MODES = ("quasistatic", "dynamic")
VARIANTS = ["healthy", "fibrotic", "active_50", "surface"]


def dynamic_name(name: str) -> str:
    return f"{name}_dynamic"


def both_modes_study(resolution: str, variants: list[str], dynamic_cycles: int, rho_inf: float | None = None):
    """The paper study on ``resolution`` (preset "quasistatic": the resolution only) with a dynamic twin of each of
    ``variants`` that starts from that variant's quasi-static periodic state."""
    text = PAPER.read_text()
    data = tomllib.loads(text)
    data.setdefault("presets", {})["quasistatic"] = {"geometry": {"resolution": resolution}}
    data["base"]["heartbeat"]["mode"] = "quasistatic"  # the paper study's own default is dynamic since 2026-12-17
    for name in variants:
        v = data["variants"][name]
        ref = v.get("reference")
        data["variants"][dynamic_name(name)] = {
            "label": f"{v.get('label', name)} (dynamic)",
            "group": v.get("group", "baseline"),
            "extends": name,
            "start_from": name,
            **({"reference": dynamic_name(ref)} if ref else {}),
            # from the quasi-static variant's state (start_from): no lead-in of their own
            "heartbeat": {"mode": "dynamic", "lead_in": "none", "max_cycles": dynamic_cycles}
            | ({} if rho_inf is None else {"rho_inf": rho_inf}),
        }
    return parse_study(data, source=str(PAPER), root=PAPER.parent, preset="quasistatic", text=text)


def difference(qs: dict | None, dyn: dict | None) -> dict:
    """``dyn - qs`` with the sum of their uncertainties, and whether it is resolved."""
    if not qs or not dyn or qs.get("value") is None or dyn.get("value") is None:
        return {"quasistatic": qs, "dynamic": dyn, "difference": None, "uncertainty": None, "resolved": None}
    d = dyn["value"] - qs["value"]
    u = add_uncertainties(qs.get("uncertainty"), dyn.get("uncertainty"))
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


def dynamic_fr(record: dict, name: str, ref: str | None, key: str) -> dict | None:
    """FR of ``key`` of the dynamic twin of ``name`` against the dynamic twins of its reference ``ref`` and of the
    healthy heart (SPEC 9)."""
    v = record["variants"]
    trio = [v.get(dynamic_name(n), {}).get("metrics", {}).get("LV", {}).get(key) for n in (name, ref, "healthy")]
    if ref is None or any(not x or x.get("value") is None for x in trio):
        return None
    (xp, up), (xf, uf), (xh, uh) = ((x["value"], x.get("uncertainty")) for x in trio)
    return {
        "value": fractional_recovery(xp, xf, xh),
        "uncertainty": fractional_recovery_uncertainty(xp, xf, xh, up, uf, uh),
    }


def compare(record: dict, variants: list[str], out: Path, refs: dict) -> dict:
    rows = {}
    for name in variants:
        names = {"quasistatic": name, "dynamic": dynamic_name(name)}
        q, y = (record["variants"].get(names[m], {}) for m in MODES)
        row = {
            "state": {m: record["variants"].get(names[m], {}).get("state", "not run") for m in MODES},
            "message": {m: record["variants"].get(names[m], {}).get("message") for m in MODES},
            "cycle_log": {m: cycle_log(out, names[m]) for m in MODES},
            "cycles": {m: record["variants"].get(names[m], {}).get("cycles") for m in MODES},
        }
        for c in CHAMBERS:
            for k in METRICS:
                row[f"{c} {k}"] = difference(
                    q.get("metrics", {}).get(c, {}).get(k), y.get("metrics", {}).get(c, {}).get(k)
                )
        for k in METRICS:
            row[f"FR {k}"] = difference(q.get("fr", {}).get(k), dynamic_fr(record, name, refs.get(name), k))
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
        "Quasi-static variants run to their periodic state, each dynamic twin from it; `difference` is dynamic minus "
        "quasi-static, `u` the sum of the two numerical uncertainties "
        f"({data['uncertainty_method']}; no mesh part: both modes share the mesh); resolved = |difference| > u.\n",
        *([] if data["seconds"] is None else [f"wall time of the last invocation: {data['seconds']:.0f} s\n"]),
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
    ap.add_argument("--dynamic-cycles", type=int, default=4, help="cycles of each dynamic twin at most")
    ap.add_argument(
        "--rho-inf", type=float, help="generalized-alpha spectral radius of the dynamic twins (case default)"
    )
    ap.add_argument("--out", type=Path, required=True, help="directory of the two studies (re-running resumes them)")
    ap.add_argument("--remark", action="append", default=[], help="a line on the conditions of the run")
    ap.add_argument(
        "--summarise",
        action="store_true",
        help="write the record of the studies under --out as they are (finished variants compared, the others "
        "listed with their state and the cycles they ran), without running anything",
    )
    args = ap.parse_args()
    # both modes run on one mesh: a stored mesh table (the convergence study's) would add the same mesh part to both
    # sides of every difference, where it cancels; only the periodicity parts enter
    os.environ[MESH_UNCERTAINTY_DIR_ENV] = "none"
    commit = _common.commit()
    seconds = None
    study = both_modes_study(args.resolution, args.variants, args.dynamic_cycles, args.rho_inf)
    if not args.summarise:
        t0 = time.perf_counter()
        only = [*args.variants, *(dynamic_name(n) for n in args.variants)]
        run_study(study, args.out, jobs=args.jobs, only=only)  # a failed variant is in the record
        seconds = time.perf_counter() - t0
    record = study_record(args.out)
    data = {
        "benchmark": "dynamic vs quasi-static",
        "resolution": args.resolution,
        "machine": _common.machine(),
        "commit": commit,
        "remarks": args.remark,
        "seconds": seconds,
        "uncertainty_method": record["uncertainty"]["method"],
        "variants": compare(record, args.variants, args.out, {n: study.variants[n].reference for n in args.variants}),
    }
    _common.write(f"dynamics_{args.resolution}", data, to_markdown(data))


if __name__ == "__main__":
    main()
