"""Benchmark: beats to the periodic state with each surrogate activation (issue 13: fewer beats per variant).

Between beats (and in the PV prefit before the first) a 0D surrogate of the 3D ventricles, time-varying elastances
fitted to the last beat, moves the closed loop to its predicted periodic state (SPEC 7;
:func:`heartpatch.surrogate.fitted_surrogate`). ``heartbeat.surrogate`` chooses what activates those elastances:
"syspul", SPEC 7's y_v(t) of the 0D heart (the default), or "activation", the shape of the heart's own alpha(t). This runs, on one mesh with the stored calibration of the default heart (as the convergence
study does), each variant with each rule to the periodic state (1e-3) and records the periodicity error of every
beat, the beats needed and the metrics reached:

- ``healthy`` from rest (PV prefit, then corrections);
- the other variants from the healthy heart's periodic state, as the paper study starts them (``start_from``); the
  same start for both rules: ``--start CHECKPOINT``, else the "activation" healthy run of this benchmark.

    python benchmarks/periodic_start.py --out results/periodic --resolution coarse --variants healthy,fibrotic,basic
    python benchmarks/periodic_start.py --out results/periodic --variants fibrotic --start results/.../checkpoint.npz

Each run is a run directory ``OUT/<variant>_<rule>`` (resumed if interrupted). Writes
``benchmarks/results/periodic_start_<resolution>.{json,md}`` from every run finished in ``OUT``.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402
import convergence  # noqa: E402

from heartpatch.calibration.store import default_calibration_dir  # noqa: E402
from heartpatch.config import CaseConfig  # noqa: E402
from heartpatch.rundir import RunDirectory  # noqa: E402
from heartpatch.run import run_case  # noqa: E402

RULES = ("syspul", "activation")
METRICS = ("edv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg")


def variant_case(resolution: str, name: str, rule: str, max_cycles: int) -> CaseConfig:
    """The paper study's ``name`` on ``resolution`` with the default heart's calibration (the convergence study's
    case), with surrogate ``rule``, quasi-static, at most ``max_cycles`` beats to the periodic state."""
    calibration = default_calibration_dir("default") / "healthy.toml"
    data, path = convergence.study_of([resolution], calibration)
    variant = convergence.level_study(data, path, resolution, [name]).variants[name]
    cfg = copy.deepcopy(variant.data)  # the case as given (a dump would set every key explicitly)
    cfg.setdefault("heartbeat", {}).update(surrogate=rule, max_cycles=max_cycles)
    return CaseConfig.model_validate(cfg)


def summary(out: Path, name: str, rule: str, tol: float) -> dict | None:
    run = RunDirectory(out / f"{name}_{rule}")
    if not run.has_metrics():
        return None
    m = run.read_metrics()
    errors = [float(e) for e in m["periodicity_errors"]]
    return {
        "errors": errors,
        "beats_to_tol": next((k + 1 for k, e in enumerate(errors) if e < tol), None),
        "seconds_per_cycle": sum(m["seconds_per_cycle"]) / len(m["seconds_per_cycle"]),
        "lv": {k: m["metrics"]["LV"][k] for k in METRICS},
        "lv_uncertainty": {k: m["uncertainty"]["LV"][k] for k in METRICS},
        # its two parts (metrics.json of heartpatch >= caa429d): the last beat's change, the predicted distance
        "lv_change": {k: (m["uncertainty"].get("last_cycle_change") or {}).get("LV", {}).get(k) for k in METRICS},
        "lv_predicted": {
            k: ((m["uncertainty"].get("predicted_distance") or {}).get("LV") or {}).get(k) for k in METRICS
        },
    }


def _g(x) -> str:
    return "-" if x is None else f"{x:.2g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--resolution", default="coarse")
    ap.add_argument("--variants", default="healthy,fibrotic,basic")
    ap.add_argument("--rules", default=",".join(RULES))
    ap.add_argument("--start", type=Path, help="the periodic healthy checkpoint the other variants start from")
    ap.add_argument("--max-cycles", type=int, default=8)
    ap.add_argument("--no-run", action="store_true", help="only write the record of the runs finished in --out")
    ap.add_argument("--remark", default="")
    ap.add_argument("--name", default="", help="record name suffix: periodic_start_<resolution>[_<name>]")
    args = ap.parse_args()
    tol = 1e-3
    variants = [v for v in args.variants.split(",") if v]
    rules = [r for r in args.rules.split(",") if r]
    if not args.no_run:
        for name in variants:
            for rule in rules:
                cfg = variant_case(args.resolution, name, rule, args.max_cycles)
                start = None
                if name != "healthy":
                    start = args.start or RunDirectory(args.out / "healthy_activation").checkpoint
                    if not Path(start).is_file():
                        raise SystemExit(
                            f"{name}: no healthy periodic state to start from ({start}); run healthy first"
                        )
                print(f"=== {name}, surrogate {rule}", flush=True)
                run_case(cfg, args.out / f"{name}_{rule}", restart=start)
    names = sorted({p.name.rsplit("_", 1)[0] for p in args.out.glob("*_*") if p.name.rsplit("_", 1)[1] in RULES})
    rows = {n: {r: s for r in RULES if (s := summary(args.out, n, r, tol)) is not None} for n in names}
    record = {
        "benchmark": "beats to the periodic state by surrogate activation",
        "machine": _common.machine(),
        "commit": _common.commit(),
        "resolution": args.resolution,
        "tolerance": tol,
        "start": str(args.start) if args.start else "the activation rule's healthy run",
        "remark": args.remark,
        "runs": rows,
    }
    lines = [
        f"# Beats to the periodic state by surrogate activation ({args.resolution} heart, P2, quasi-static)\n",
        f"machine: {record['machine']}; commit {record['commit']}\n",
        *([f"remark: {args.remark}\n"] if args.remark else []),
        "healthy from rest (PV prefit, then a corrected start after each beat); the others from the healthy "
        f"periodic state ({record['start']}). Periodicity error of each beat (SPEC 7); tolerance {tol:g}.\n",
        "| variant | surrogate | error after beat 1, 2, ... | beats to 1e-3 | s per beat | LV EDV mL | LV SV mL | LV SW J "
        "| u(SV): change, predicted |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, by_rule in rows.items():
        for rule, s in by_rule.items():
            errs = ", ".join(f"{e:.2g}" for e in s["errors"])
            spc = s["seconds_per_cycle"]
            lv, u = s["lv"], s["lv_uncertainty"]
            lines.append(
                f"| {name} | {rule} | {errs} | {s['beats_to_tol'] or '-'} | {'' if spc is None else f'{spc:.0f}'} "
                f"| {lv['edv_ml']:.3f} ± {u['edv_ml']:.2g} | {lv['sv_ml']:.3f} ± {u['sv_ml']:.2g} "
                f"| {lv['sw_j']:.4f} ± {u['sw_j']:.2g} | {_g(s['lv_change']['sv_ml'])}, {_g(s['lv_predicted']['sv_ml'])} |"
            )
    lines += [
        "\nThe metrics are those of the last beat, with the periodicity part of their uncertainty as the run stored it "
        "(metrics.json: the larger of their change over that beat and the distance to the periodic state the fitted "
        "surrogate predicts; runs before caa429d stored the change alone, '-' in the last column). "
        "Where the two rules ended, per variant: the largest difference of an LV metric, and that difference over the "
        "sum of the two uncertainties, for the metric where that ratio is largest (above 1: the uncertainty does not cover the distance between two states that "
        "are both periodic to the tolerance).\n",
        "| variant | LV difference (relative) | metric | difference / (u_1 + u_2) |",
        "|---|---|---|---|",
    ]
    for name, by_rule in rows.items():
        if len(by_rule) < 2:
            continue
        a, b = (by_rule[r] for r in RULES)
        rel = {k: abs(a["lv"][k] - b["lv"][k]) / abs(b["lv"][k]) for k in METRICS}
        over = {
            k: abs(a["lv"][k] - b["lv"][k]) / max(a["lv_uncertainty"][k] + b["lv_uncertainty"][k], 1e-300)
            for k in METRICS
        }
        k = max(over, key=over.get)
        ratio = over[k]
        lines.append(f"| {name} | {rel[k]:.2e} | {k} | {ratio:.1f} |")
        record["runs"][name]["largest_difference"] = {"metric": k, "relative": rel[k], "over_uncertainty": ratio}
    _common.write(
        f"periodic_start_{args.resolution}" + (f"_{args.name}" if args.name else ""), record, "\n".join(lines) + "\n"
    )


if __name__ == "__main__":
    main()
