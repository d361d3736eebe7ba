"""Benchmark: passive inflation of the default-resolution BiV (P2) on 1 and 2 MPI ranks.

Records dofs, Newton iterations, time in residual assembly, Jacobian assembly, factorization + back-solves,
and checks that the final cavity volumes agree between 1 and 2 ranks. Writes benchmarks/results/inflation.{json,md}.

    python benchmarks/inflation.py [--resolution default] [--steps 8]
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

    from heartpatch.config import CaseConfig
    from heartpatch.heart import build_heart
    from heartpatch.inflation import inflate
    from heartpatch.units import MMHG_TO_KPA

    comm = MPI.COMM_WORLD
    t0 = time.perf_counter()
    case = CaseConfig.model_validate({"geometry": {"resolution": args.resolution}})
    heart = build_heart(case, comm, active=False)
    t_build = time.perf_counter() - t0
    mech, solver = heart.mechanics, heart.solver
    t1 = time.perf_counter()
    res = inflate(mech, solver, {"LV": args.lv * MMHG_TO_KPA, "RV": args.rv * MMHG_TO_KPA}, steps=args.steps)
    t_solve = time.perf_counter() - t1
    st = solver.stats
    local = {"t_residual": st.t_residual, "t_jacobian": st.t_jacobian, "t_factor_solve": st.t_factor_solve}
    times = {k: comm.allreduce(v, op=MPI.MAX) for k, v in local.items()}
    data = {
        "ranks": comm.size,
        "dofs": mech.V.dofmap.index_map.size_global * mech.V.dofmap.index_map_bs,
        "build_seconds": t_build,
        "solve_seconds": t_solve,
        "load_steps": len(res.load) - 1,
        "newton_iterations": st.iterations,
        "newton_iterations_per_step": res.iterations[1:],
        "jacobian_assemblies": st.jacobian_assemblies,
        "residual_assemblies": st.residual_assemblies,
        "back_solves": st.back_solves,
        **{f"{k}_seconds": v for k, v in times.items()},
        "final_volume_mL": {c: res.volume[c][-1] / 1e3 for c in res.volume},
        "reference_volume_mL": {c: res.volume[c][0] / 1e3 for c in res.volume},
    }
    if comm.rank == 0:
        Path(args.json).write_text(json.dumps(data, indent=2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--json")
    ap.add_argument("--resolution", default="default")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--lv", type=float, default=8.0, help="final LV pressure, mmHg")
    ap.add_argument("--rv", type=float, default=4.0, help="final RV pressure, mmHg")
    ap.add_argument("--ranks", default="1,2")
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(r) for r in args.ranks.split(",")):
            extra = [
                "--resolution",
                args.resolution,
                "--steps",
                str(args.steps),
                "--lv",
                str(args.lv),
                "--rv",
                str(args.rv),
            ]
            runs.append(_common.run_worker(__file__, n, extra, Path(tmp) / f"r{n}.json"))
    ref = runs[0]["final_volume_mL"]
    for r in runs:
        r["max_rel_volume_difference_vs_1_rank"] = max(abs(r["final_volume_mL"][c] - ref[c]) / ref[c] for c in ref)
    data = {"benchmark": "passive inflation", "resolution": args.resolution, "machine": _common.machine(), "runs": runs}
    lines = [
        f"# Passive inflation, {args.resolution} BiV (P2), LV {args.lv} / RV {args.rv} mmHg in {args.steps} steps",
        "",
        f"machine: {data['machine']}",
        "",
        "| ranks | dofs | Newton its | K assemblies | residual s | Jacobian s | factor+solve s | solve s | total s | V_LV mL | V_RV mL | rel. diff vs 1 rank |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(
            f"| {r['ranks']} | {r['dofs']} | {r['newton_iterations']} | {r['jacobian_assemblies']} | "
            f"{r['t_residual_seconds']:.1f} | {r['t_jacobian_seconds']:.1f} | {r['t_factor_solve_seconds']:.1f} | "
            f"{r['solve_seconds']:.1f} | {r['wall_seconds_total']:.1f} | {r['final_volume_mL']['LV']:.3f} | "
            f"{r['final_volume_mL']['RV']:.3f} | {r['max_rel_volume_difference_vs_1_rank']:.1e} |"
        )
    _common.write("inflation", data, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
