"""Benchmark: coupled 3D-0D heartbeats (quasi-static, closed-loop syspul) on 1 and 2 MPI ranks.

Two measurements, written to benchmarks/results/heartbeat.{json,md}:

* speed and periodicity of the default: the default-resolution BiV with P2 displacements (the paper's
  discretisation) run from rest until periodic (SPEC 7, relative change < 1e-3) with the default start (PV
  prefit of the 0D surrogate, then the defect-corrected surrogate after each cycle), on 1 and 2 ranks: seconds per
  beat, steps per beat, Newton iterations per step, tangent refreshes, cycles to periodicity, and the
  agreement of the metrics between the rank counts;
* periodicity methods: cycles to periodicity on the coarse BiV with P2 (the heart of the quick study) with the
  default start, without the prefit, and with neither.

Both run the stored calibrated healthy heart (``heartpatch/data/calibration/healthy.toml``: stiffness
multipliers, alpha(t) table, 0D initial pressures) with the resolution and degree overridden.

    python benchmarks/heartbeat.py [--resolution default] [--ranks 1,2] [--max-cycles 8]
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

    from heartpatch.calibration import default_calibration_dir
    from heartpatch.config import load_case, with_overrides
    from heartpatch.heart import build_activation, build_circulation, build_heart
    from heartpatch.heartbeat import CoupledHeartbeat, TimeStepping
    from heartpatch.run import cycle_metrics, heartbeat_traces

    comm = MPI.COMM_WORLD
    cfg = with_overrides(load_case(default_calibration_dir() / "healthy.toml"),
                         {"geometry.resolution": args.resolution, "numerics.degree": args.degree}, "benchmark")  # fmt: skip
    t0 = time.perf_counter()
    heart = build_heart(cfg, comm)
    t_build = time.perf_counter() - t0
    circ = build_circulation(cfg)
    h = cfg.heartbeat
    hb = CoupledHeartbeat(heart.mechanics, heart.solver, heart.alpha, build_activation(cfg, circ.params), circ,
                          TimeStepping(h.dt_active, h.dt_passive, h.dt_min))  # fmt: skip
    r = hb.run(max_cycles=args.max_cycles, tol=1e-3, prefit=not args.no_prefit, accelerate=not args.no_accelerate)
    traces = heartbeat_traces(hb)
    sl = slice(r.cycle_start_index[-1], len(traces["t"]))
    st = heart.solver.stats
    data = {
        "ranks": comm.size,
        "resolution": args.resolution,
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
    }
    if comm.rank == 0:
        Path(args.json).write_text(json.dumps(data, indent=2))


#: the ways to a periodic state compared (the first is the default of heartpatch run)
PERIODICITY_RUNS = [
    ("PV prefit + defect-corrected surrogate (default)", []),
    ("defect-corrected surrogate, no prefit", ["--no-prefit"]),
    ("none", ["--no-prefit", "--no-accelerate"]),
]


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
    ap.add_argument("--include", action="append", default=[], metavar="JSON",
                    help="a worker's JSON measured earlier (with 'method': a periodicity run), listed with these runs")
    args = ap.parse_args()
    if args.worker:
        return worker(args)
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
                extra = ["--resolution", "coarse", "--degree", "2", "--max-cycles", str(args.periodicity_cycles), *flags]
                r = _common.run_worker(__file__, 1, extra, Path(tmp) / f"per{i}.json")
                periodicity.append({**r, "method": label})
    speed.sort(key=lambda r: r["ranks"])
    order = [label for label, _ in PERIODICITY_RUNS]
    periodicity.sort(key=lambda r: order.index(r["method"]) if r["method"] in order else len(order))
    data = {"benchmark": "coupled heartbeat", "machine": _common.machine(), "speed": speed, "periodicity": periodicity}
    lines = [f"# Coupled heartbeat benchmark\n\nmachine: {data['machine']}\n",
             "runs (commit, date): " + "; ".join(f"{r.get('ranks')} rank(s) {r.get('commit', '?')} {r.get('date', '?')}"
                                                 for r in speed + periodicity) + "\n"]  # fmt: skip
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
        lines.append("\nNewton iterations and tangent refreshes are totals over all cycles run; residual/Jacobian/"
                     "factor+solve seconds too (prefit included).")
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
            lines.append(f"| {r['method']} | {r['cycles']} | {r['periodic']} | {errs} | {r['prefit_seconds']:.1f} | "
                         f"{secs:.1f} | {sv:.3f} |")
    _common.write("heartbeat", data, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
