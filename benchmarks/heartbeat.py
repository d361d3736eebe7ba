"""Benchmark: coupled 3D-0D heartbeats (quasi-static, closed-loop syspul) on 1 and 2 MPI ranks.

Two measurements, written to benchmarks/results/heartbeat.{json,md}:

* speed and periodicity of the default: the default-resolution BiV with P2 displacements (the paper's
  discretisation) run from rest until periodic (SPEC 7, relative change < 1e-3) with the default start (PV
  prefit of the 0D surrogate, then the defect-corrected surrogate after each cycle), on 1 and 2 ranks: seconds per
  beat, steps per beat, Newton iterations per step, tangent refreshes, cycles to periodicity, and the
  agreement of the metrics between the rank counts;
* periodicity methods: cycles to periodicity on the coarse BiV with P2 (the heart of the quick study) with the
  default start, without the prefit, and with neither.

Both run the stored calibrated healthy heart of the mesh (``heartpatch/data/calibration/<resolution>/healthy.toml``:
stiffness multipliers, alpha(t) table, 0D initial pressures; a mesh without one takes another, with a warning, as
the paper study does) with the resolution and degree overridden.

    python benchmarks/heartbeat.py [--resolution default] [--ranks 1,2] [--max-cycles 8]

Solver paths side by side (old modified Newton vs the Anderson-accelerated path, predictors, quadrature) on the
same heart, written to benchmarks/results/heartbeat_paths.{json,md} (one table per resolution and rank count):

    python benchmarks/heartbeat.py --paths old,anderson+quadratic --resolution coarse --ranks 1 [--concurrent]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402


def worker(args) -> None:
    from mpi4py import MPI

    from heartpatch.config import load_case, with_overrides
    from heartpatch.heart import build_heart, coupled_heartbeat
    from heartpatch.run import cycle_metrics, heartbeat_traces

    comm = MPI.COMM_WORLD
    overrides = {
        "geometry.resolution": args.resolution,
        "numerics.degree": args.degree,
        "numerics.acceleration": args.acceleration,
        "numerics.jit": args.jit,
        "numerics.refresh": args.refresh,
        "numerics.factor_precision": args.factor_precision,
    }
    if args.quadrature_degree:
        overrides["numerics.quadrature_degree"] = args.quadrature_degree
    healthy = _common.calibrated_healthy(args.resolution)
    cfg = with_overrides(load_case(healthy), overrides, "benchmark")
    t0 = time.perf_counter()
    heart = build_heart(cfg, comm)
    t_build = time.perf_counter() - t0
    hb = coupled_heartbeat(cfg, heart)
    if args.predictor:
        hb.predictor = args.predictor
    heart.solver.options.blr_tolerance = args.blr
    t_run = time.perf_counter()
    r = hb.run(max_cycles=args.max_cycles, tol=1e-3, prefit=not args.no_prefit, accelerate=not args.no_accelerate)
    traces = heartbeat_traces(hb)
    sl = slice(r.cycle_start_index[-1], len(traces["t"]))
    t_run = time.perf_counter() - t_run
    st = heart.solver.stats
    import resource

    peak = comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, op=MPI.MAX) / 1024.0
    peak_total = comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, op=MPI.SUM) / 1024.0
    data = {
        "ranks": comm.size,
        "resolution": args.resolution,
        "calibration": healthy.parent.name,
        "degree": args.degree,
        "prefit": not args.no_prefit,
        "accelerate": not args.no_accelerate,
        "prefit_seconds": (r.prefit or {}).get("seconds", 0.0),
        "dofs": heart.mechanics.V.dofmap.index_map.size_global * heart.mechanics.V.dofmap.index_map_bs,
        "build_seconds": t_build,
        "seconds_per_cycle": r.cycle_seconds,
        "cycles": len(r.cycle_start_index),
        "periodicity_errors": r.periodicity_errors,
        "periodic": bool(r.periodicity_errors[-1] < 1e-3),
        "steps_first_cycle": r.cycle_start_index[1] if len(r.cycle_start_index) > 1 else len(r.t) - 1,
        "newton_iterations_per_step": st.iterations / max(st.solves, 1),
        "tangent_refreshes": st.jacobian_assemblies,
        "step_cuts": r.step_cuts,
        "t_residual_seconds": st.t_residual,
        "t_jacobian_seconds": st.t_jacobian,
        "t_factor_solve_seconds": st.t_factor_solve,
        "metrics_last_cycle": cycle_metrics(traces, sl),
        "acceleration": args.acceleration,
        "predictor": hb.predictor,
        "quadrature_degree": cfg.numerics.quadrature_degree,
        "jit": args.jit,
        "refresh": args.refresh,
        "blr_tolerance": args.blr,
        "factor_precision": args.factor_precision,
        "run_seconds": t_run,
        "steps_total": len(r.t) - 1,
        "solves": st.solves,
        "newton_iterations": st.iterations,
        "accelerated_steps": st.accelerated_steps,
        "rejected_steps": st.rejected_steps,
        "residual_assemblies": st.residual_assemblies,
        "back_solves": st.back_solves,
        "factorizations": st.factorizations,
        "t_factor_seconds": st.t_factor,
        "t_solve_seconds": st.t_solve,
        "t_solver_seconds": st.t_total,
        "peak_rss_mb_max_rank": peak,
        "peak_rss_mb_all_ranks": peak_total,
    }
    if comm.rank == 0:
        Path(args.json).write_text(json.dumps(data, indent=2))


#: the ways to a periodic state compared (the first is the default of heartpatch run)
PERIODICITY_RUNS = [
    ("PV prefit + defect-corrected surrogate (default)", []),
    ("defect-corrected surrogate, no prefit", ["--no-prefit"]),
    ("none", ["--no-prefit", "--no-accelerate"]),
]


#: solver paths compared by ``--paths`` (the first is the reference of the metric differences)
PATHS = {
    "old": ["--acceleration", "none", "--predictor", "linear", "--jit", "default"],
    "anderson": ["--acceleration", "anderson", "--predictor", "linear", "--jit", "default"],
    "anderson+quadratic": ["--acceleration", "anderson", "--predictor", "quadratic", "--jit", "default"],
    "quadratic": ["--acceleration", "none", "--predictor", "quadratic", "--jit", "default"],
    "anderson+quadratic+fastjit": ["--acceleration", "anderson", "--predictor", "quadratic", "--jit", "fast"],
    "anderson+quadratic+blr": [
        "--acceleration",
        "anderson",
        "--predictor",
        "quadratic",
        "--blr",
        "1e-5",
        "--jit",
        "default",
    ],
    "new": ["--acceleration", "anderson", "--predictor", "quadratic", "--jit", "fast", "--blr", "1e-5"],
    # the default path from the fast kernels (exact LU) until the renewal rule became the default (2026-12-18):
    # refresh after a solve of more than 4 iterations; "current+renewal" is the default path since
    "current": ["--acceleration", "anderson", "--predictor", "quadratic", "--jit", "fast"],
    "current+renewal": [
        "--acceleration",
        "anderson",
        "--predictor",
        "quadratic",
        "--jit",
        "fast",
        "--refresh",
        "renewal",
    ],
    "old-q3": ["--acceleration", "none", "--predictor", "linear", "--quadrature-degree", "3", "--jit", "default"],
}


# the default path with the tangent's LU factors in single precision (numerics.factor_precision, 2026-12-18)
PATHS["current+renewal+single"] = [*PATHS["current+renewal"], "--factor-precision", "single"]


def _metric_diff(a: dict, b: dict) -> float:
    """Largest relative difference of the healthy metrics (both ventricles) of ``b`` against ``a``."""
    worst = 0.0
    for c in ("LV", "RV"):
        for k, va in a[c].items():
            vb = b[c].get(k)
            if isinstance(va, (int, float)) and isinstance(vb, (int, float)):
                worst = max(worst, abs(vb - va) / max(abs(va), 1e-300))
    return worst


def paths_table(runs: list[dict], title: str) -> list[str]:
    ref = runs[0]["metrics_last_cycle"]
    lines = [
        f"## {title}\n",
        "| path | ranks | dofs | cycles | prefit s | s per beat | run s | steps | Newton its/step | accelerated steps | "
        "back-solves | factorizations | residual s | Jacobian s | factor s | solve s | peak MB (rank max) | "
        "LV SV mL | LV EF | LV peak mmHg | RV SV mL | max rel. metric diff vs first |",
        "|" + "---|" * 22,
    ]
    for r in runs:
        m = r["metrics_last_cycle"]
        secs = sum(r["seconds_per_cycle"]) / len(r["seconds_per_cycle"])
        lines.append(
            f"| {r['path']}{' (separate run)' if r.get('separate') else ''} | {r['ranks']} | {r['dofs']} | {r['cycles']} | "
            f"{r['prefit_seconds']:.1f} | {secs:.1f} | {r['run_seconds']:.1f} | "
            f"{r['steps_total']} | {r['newton_iterations_per_step']:.2f} | {r['accelerated_steps']} | {r['back_solves']} | "
            f"{r['factorizations']} | {r['t_residual_seconds']:.1f} | {r['t_jacobian_seconds']:.1f} | "
            f"{r['t_factor_seconds']:.1f} | {r['t_solve_seconds']:.1f} | {r['peak_rss_mb_max_rank']:.0f} | "
            f"{m['LV']['sv_ml']:.4f} | {m['LV']['ef']:.5f} | {m['LV']['p_peak_mmhg']:.3f} | {m['RV']['sv_ml']:.4f} | "
            f"{_metric_diff(ref, m):.1e} |"
        )
    lines.append(
        "\nCounts and seconds are totals over the prefit and all cycles run; 'Newton its/step' is per solve. "
        "Paths run "
        + ("concurrently (the same machine load)" if runs[0].get("concurrent") else "one after the other")
        + "; seconds are noisy on the shared machine, counts are not."
    )
    return lines


def run_paths(args) -> None:
    """Run the solver paths ``args.paths`` on the same heart and write benchmarks/results/heartbeat_paths.*"""
    import subprocess

    names = args.paths.split(",")
    unknown = [n for n in names if n not in PATHS]
    if unknown:
        raise SystemExit(f"unknown path(s) {unknown}; known: {sorted(PATHS)}")
    ranks = int(args.ranks.split(",")[0])
    with tempfile.TemporaryDirectory() as tmp:
        common = ["--resolution", args.resolution, "--degree", str(args.degree), "--max-cycles", str(args.max_cycles)]
        if args.concurrent:
            import os

            mpiexec = str(Path(sys.executable).with_name("mpiexec"))
            env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
            procs = []
            for n in names:
                cmd = [sys.executable, __file__, "--worker", "--json", str(Path(tmp) / f"{n}.json"), *common, *PATHS[n]]
                if ranks > 1:
                    cmd = [mpiexec, "-n", str(ranks), *cmd]
                procs.append(subprocess.Popen(cmd, env=env))
            for p in procs:
                if p.wait() != 0:
                    raise SystemExit("a path worker failed")
            runs = []
            for n in names:
                r = json.loads((Path(tmp) / f"{n}.json").read_text())
                r.update(commit=_common.commit(), date=time.strftime("%Y-%m-%d %H:%M:%S"), concurrent=True)
                runs.append(r)
        else:
            runs = [_common.run_worker(__file__, ranks, [*common, *PATHS[n]], Path(tmp) / f"{n}.json") for n in names]
        for n, r in zip(names, runs, strict=True):
            r["path"] = n
    key = args.table or f"{args.resolution}-P{args.degree}-{ranks}rank"  # a table of that key is replaced
    write_paths({key: {"machine": _common.machine(), "runs": runs}})


def write_paths(new_tables: dict, added: dict | None = None, notes: dict | None = None) -> None:
    """Merge tables (and runs measured separately, ``added = {table key: [run, ...]}``, and remarks ``notes =
    {table key: text}``) into heartbeat_paths.*"""
    out = _common.RESULTS / "heartbeat_paths.json"
    previous = json.loads(out.read_text()) if out.exists() else {}
    tables = dict(previous.get("tables", {}))
    tables.update(new_tables)
    for k, text in (notes or {}).items():
        tables[k]["notes"] = text
    for k, rs in (added or {}).items():
        tables[k]["runs"] = [r for r in tables[k]["runs"] if r["path"] not in {a["path"] for a in rs}] + rs
    data = {"benchmark": "heartbeat solver paths", "tables": tables}
    lines = ["# Heartbeat solver paths: old (modified Newton) vs new, the same heart in one invocation\n"]
    for k, t in tables.items():
        rs = t["runs"]
        lines.append(f"machine: {t['machine']}; commit {rs[0].get('commit', '?')}\n")
        lines += paths_table(rs, f"{k}: calibrated healthy BiV, quasi-static, from rest until periodic (default start)")
        if t.get("notes"):
            lines.append("\n" + t["notes"])
        lines.append("")
    _common.write("heartbeat_paths", data, "\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--json")
    ap.add_argument("--resolution", default="default")
    ap.add_argument("--degree", type=int, default=2)
    ap.add_argument("--max-cycles", type=int, default=6, help="worker: at most this many cycles (stops when periodic)")
    ap.add_argument("--no-prefit", action="store_true", help="worker: start the first beat from rest")
    ap.add_argument("--no-accelerate", action="store_true", help="worker: no corrected-surrogate step between cycles")
    ap.add_argument("--ranks", default="1,2")
    ap.add_argument("--periodicity-cycles", type=int, default=7)
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-periodicity", action="store_true")
    ap.add_argument("--acceleration", default="anderson", help="worker: numerics.acceleration")
    ap.add_argument("--predictor", default=None, help="worker: the heartbeat's predictor (default: its default)")
    ap.add_argument("--jit", default="fast", choices=["default", "fast"], help="worker: numerics.jit")
    ap.add_argument(
        "--refresh", default="iterations", choices=["iterations", "renewal"], help="worker: numerics.refresh"
    )
    ap.add_argument("--blr", type=float, default=0.0, help="worker: MUMPS BLR dropping tolerance (0: exact LU)")
    ap.add_argument(
        "--factor-precision", default="double", choices=["double", "single"], help="worker: numerics.factor_precision"
    )
    ap.add_argument("--quadrature-degree", type=int, default=0, help="worker: numerics.quadrature_degree (0: default)")
    ap.add_argument(
        "--paths",
        help=f"compare these solver paths (comma-separated, of {sorted(PATHS)}) on one heart "
        "(the first rank count of --ranks) and write heartbeat_paths.{json,md}",
    )
    ap.add_argument(
        "--add-path",
        action="append",
        default=[],
        metavar="KEY:PATH=JSON",
        help="add a worker's JSON as path PATH to the heartbeat_paths table KEY (e.g. coarse-P2-1rank)",
    )
    ap.add_argument("--note", action="append", default=[], metavar="KEY=TEXT", help="a remark under table KEY")
    ap.add_argument("--table", help="with --paths: the table's key (default <resolution>-P<degree>-<ranks>rank)")
    ap.add_argument("--concurrent", action="store_true", help="with --paths: run the paths at the same time")
    ap.add_argument(
        "--include",
        action="append",
        default=[],
        metavar="JSON",
        help="a worker's JSON measured earlier (with 'method': a periodicity run), listed with these runs",
    )
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    if args.paths:
        return run_paths(args)
    if args.note and not args.add_path:
        return write_paths({}, None, dict(n.split("=", 1) for n in args.note))
    if args.add_path:
        # a path measured by a separate worker run, listed in an existing table: KEY:PATH=JSON
        added = {}
        for spec in args.add_path:
            key, rest = spec.split(":", 1)
            name, f = rest.split("=", 1)
            added.setdefault(key, []).append(
                {**json.loads(Path(f).read_text()), "path": name, "separate": True, "commit": _common.commit()}
            )
        return write_paths({}, added, dict(n.split("=", 1) for n in args.note))
    ranks = [int(r) for r in args.ranks.split(",")]
    earlier = [json.loads(Path(f).read_text()) for f in args.include]
    speed = [r for r in earlier if "method" not in r]
    periodicity = [r for r in earlier if "method" in r]
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_speed:
            for n in ranks:
                extra = ["--resolution", args.resolution, "--degree", "2", "--max-cycles", str(args.max_cycles)]
                speed.append(_common.run_worker(__file__, n, extra, Path(tmp) / f"speed{n}.json"))
        if not args.skip_periodicity:
            for i, (label, flags) in enumerate(PERIODICITY_RUNS):
                if label in {r["method"] for r in periodicity}:
                    continue  # included from an earlier run
                extra = [
                    "--resolution",
                    "coarse",
                    "--degree",
                    "2",
                    "--max-cycles",
                    str(args.periodicity_cycles),
                    *flags,
                ]
                r = _common.run_worker(__file__, 1, extra, Path(tmp) / f"per{i}.json")
                periodicity.append({**r, "method": label})
    speed.sort(key=lambda r: r["ranks"])
    order = [label for label, _ in PERIODICITY_RUNS]
    periodicity.sort(key=lambda r: order.index(r["method"]) if r["method"] in order else len(order))
    data = {"benchmark": "coupled heartbeat", "machine": _common.machine(), "speed": speed, "periodicity": periodicity}
    lines = [
        f"# Coupled heartbeat benchmark\n\nmachine: {data['machine']}\n",
        "runs (commit, date): "
        + "; ".join(
            f"{r.get('ranks')} rank(s) {r.get('commit', '?')} {r.get('date', '?')}" for r in speed + periodicity
        )
        + "\n",
    ]
    if speed:
        ref = speed[0]["metrics_last_cycle"]["LV"]
        lines += [
            f"## {args.resolution} BiV, P2, quasi-static, from rest until periodic (default start)\n",
            "| ranks | dofs | prefit s | s per beat (mean) | cycles to periodic | periodicity error per cycle | steps/beat | "
            "Newton its/step | K refreshes | residual s | Jacobian s | factor+solve s | LV SV mL | LV EF | LV peak mmHg | "
            "SV rel. diff vs 1 rank |",
            "|" + "---|" * 16,
        ]
        for r in speed:
            m = r["metrics_last_cycle"]["LV"]
            errs = ", ".join(f"{e:.1e}" for e in r["periodicity_errors"])
            secs = sum(r["seconds_per_cycle"]) / len(r["seconds_per_cycle"])
            lines.append(
                f"| {r['ranks']} | {r['dofs']} | {r['prefit_seconds']:.1f} | {secs:.1f} | "
                f"{r['cycles'] if r['periodic'] else 'not in ' + str(r['cycles'])} | {errs} | {r['steps_first_cycle']} | "
                f"{r['newton_iterations_per_step']:.2f} | {r['tangent_refreshes']} | {r['t_residual_seconds']:.1f} | "
                f"{r['t_jacobian_seconds']:.1f} | {r['t_factor_solve_seconds']:.1f} | {m['sv_ml']:.3f} | {m['ef']:.4f} | "
                f"{m['p_peak_mmhg']:.2f} | {abs(m['sv_ml'] - ref['sv_ml']) / ref['sv_ml']:.1e} |"
            )
        lines.append(
            "\nNewton iterations and tangent refreshes are totals over all cycles run; residual/Jacobian/"
            "factor+solve seconds too (prefit included)."
        )
    if periodicity:
        lines += [
            "\n## Cycles to periodicity (calibrated coarse BiV, P2, tol 1e-3)\n",
            "| method | cycles run | periodic | periodicity error per cycle | prefit s | s per cycle | LV SV mL (last cycle) |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in periodicity:
            errs = ", ".join(f"{e:.1e}" for e in r["periodicity_errors"])
            secs = sum(r["seconds_per_cycle"]) / len(r["seconds_per_cycle"])
            sv = r["metrics_last_cycle"]["LV"]["sv_ml"]
            lines.append(
                f"| {r['method']} | {r['cycles']} | {r['periodic']} | {errs} | {r['prefit_seconds']:.1f} | "
                f"{secs:.1f} | {sv:.3f} |"
            )
    _common.write("heartbeat", data, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
