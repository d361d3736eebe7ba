"""Benchmark: the factorization of the heart's solid tangent K, the largest cost of a heartbeat (issue 13).

A heartbeat refreshes K some 50 times per beat on the default heart, each time an assembly and a MUMPS LU
factorization; the factorization is the larger part. This benchmark takes K of the calibrated healthy heart at a
loaded, active state (LV 2 kPa, RV 0.5 kPa, alpha at 30 % of its peak) and measures, in one run:

- the symmetry of K, ``||K - K^T||_F / ||K||_F`` (a symmetric K could be factorized by LDL^T, half the work);
- for each MUMPS fill-reducing ordering (ICNTL(7)): the analysis and numeric factorization times, the entries
  of the factors (INFOG(29)) and the factorization's memory (INFOG(22), MB), and a back-solve;
- LDL^T (Cholesky of MUMPS) of the symmetric part (K + K^T)/2 with the best ordering, and how well it
  preconditions K: the relative residual of one back-solve ``||K x - b|| / ||b||``.

    python benchmarks/factorization.py --resolution default
    python benchmarks/factorization.py --resolution coarse --orderings 0,2,5,7

Writes ``benchmarks/results/factorization_<resolution>.{json,md}``.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

import numpy as np  # noqa: E402

from heartpatch.calibration.store import default_calibration_dir, stored_resolutions  # noqa: E402
from heartpatch.config import load_case  # noqa: E402
from heartpatch.heart import build_heart  # noqa: E402
from heartpatch.solver import NewtonOptions, factor_precision  # noqa: E402
from petsc4py import PETSc  # noqa: E402

#: MUMPS ICNTL(7) values: the sequential fill-reducing orderings
ORDERINGS = {0: "AMD", 2: "AMF", 3: "SCOTCH", 4: "PORD", 5: "METIS", 6: "QAMD", 7: "automatic"}


def loaded_tangent(resolution: str):
    """K of the calibrated healthy heart on ``resolution`` at a loaded, active state (module docstring)."""
    ref = resolution if resolution in stored_resolutions() else "default"
    cfg = load_case(default_calibration_dir(ref) / "healthy.toml").model_copy(deep=True)
    cfg.geometry.resolution = resolution
    heart = build_heart(cfg)
    mech, solver = heart.mechanics, heart.solver
    solver.options = NewtonOptions(acceleration="anderson")  # modified Newton: few factorizations to get there
    peak = activation_peaks(cfg)
    for c in heart.alpha:
        heart.alpha[c].value = 0.3 * peak[c]
    steps = 8
    for k in range(1, steps + 1):  # ramp the load
        mech.set_pressures({"LV": 2.0 * k / steps, "RV": 0.5 * k / steps})
        solver.solve()
    solver._jacobian()  # K at the solution, as the heartbeat assembles it (boundary conditions included)
    return solver.A, mech


def activation_peaks(cfg) -> dict[str, float]:
    """The peaks of the case's activation per ventricle (kPa): its table's, else alpha_max_lv / alpha_max_rv."""
    a = cfg.activation
    if a.table is not None:
        t = np.loadtxt(a.table, delimiter=",", skiprows=1)
        return {"LV": float(t[:, 1].max()), "RV": float(t[:, 2].max())}
    return {"LV": float(a.alpha_max_lv), "RV": float(a.alpha_max_rv)}


def timed_solve(ksp: PETSc.KSP, A: PETSc.Mat) -> tuple[PETSc.Vec, PETSc.Vec, float]:
    """One solve of ``ksp`` for a random right-hand side: (x, b, seconds)."""
    b = A.createVecLeft()
    b.setRandom()
    x = A.createVecRight()
    t0 = time.perf_counter()
    ksp.solve(b, x)
    return x, b, time.perf_counter() - t0


def factorize(A: PETSc.Mat, ordering: int, cholesky: bool = False, blr: float = 0.0, precision: str = "double") -> dict:
    """Analysis + numeric factorization of ``A`` by MUMPS with ``ordering`` (block low-rank at drop tolerance
    ``blr`` if positive, as ``NewtonOptions.blr_tolerance`` sets it; in single precision if ``precision`` says so,
    as ``NewtonOptions.factor_precision`` does); times, fill and memory."""
    ksp = PETSc.KSP().create(A.getComm())
    ksp.setOperators(A)
    ksp.setType("preonly")
    pc = ksp.getPC()
    pc.setType("cholesky" if cholesky else "lu")
    pc.setFactorSolverType("mumps")
    pc.setFactorSetUpSolverType()
    F = pc.getFactorMatrix()
    F.setMumpsIcntl(7, ordering)
    F.setMumpsIcntl(14, 200)
    F.setMumpsIcntl(24, 1)
    if blr > 0:
        F.setMumpsIcntl(35, 2)
        F.setMumpsCntl(7, blr)
    t0 = time.perf_counter()
    with factor_precision(pc, precision):
        pc.setUp()  # symbolic (analysis) + numeric
    first = time.perf_counter() - t0
    # a second numeric factorization on the same pattern, as every refresh after the first
    A.assemble()
    pc.setReusePreconditioner(False)
    ksp.setOperators(A)
    t0 = time.perf_counter()
    with factor_precision(pc, precision):
        pc.setUp()
    numeric = time.perf_counter() - t0
    x, b, solve = timed_solve(ksp, A)
    entries, memory = F.getMumpsInfog(29), F.getMumpsInfog(22)
    approximate = blr > 0 or precision != "double"
    if approximate:  # how good a preconditioner the approximate factors are: one back-solve, then GMRES on K
        res = A.createVecLeft()
        A.mult(x, res)
        res.axpy(-1.0, b)
        residual = res.norm() / b.norm()
        ksp.setType("gmres")
        ksp.setTolerances(rtol=1e-10, max_it=200)
        x.set(0.0)
        t0 = time.perf_counter()
        ksp.solve(b, x)
        gmres_s, its = time.perf_counter() - t0, ksp.getIterationNumber()
    ksp.destroy()  # one factorization alive at a time: the peak memory is that of a heartbeat's solver
    return {
        "ordering": ORDERINGS[ordering],
        "factor": ("LDL^T" if cholesky else "LU")
        + (f" BLR {blr:g}" if blr > 0 else "")
        + (f" {precision}" if precision != "double" else ""),
        "first_s": first,
        "numeric_s": numeric,
        "solve_s": solve,
        "factor_entries": entries,
        "memory_mb": memory,
        **({"preconditioner_residual": residual, "iterations": its, "gmres_s": gmres_s} if approximate else {}),
        "x": x,
        "b": b,
    }


def rigid_body_modes(V) -> PETSc.NullSpace:
    """The six rigid-body modes of the vector space ``V`` (three translations, three rotations), orthonormal."""
    x = V.tabulate_dof_coordinates()  # one row per block (node)
    n = x.shape[0]
    modes = np.zeros((6, n, 3))
    for i in range(3):
        modes[i, :, i] = 1.0
    modes[3, :, 0], modes[3, :, 1] = -x[:, 1], x[:, 0]
    modes[4, :, 0], modes[4, :, 2] = x[:, 2], -x[:, 0]
    modes[5, :, 1], modes[5, :, 2] = -x[:, 2], x[:, 1]
    size_local = V.dofmap.index_map.size_local
    vecs = []
    for m in modes:
        v = PETSc.Vec().createMPI((3 * size_local, PETSc.DECIDE), bsize=3, comm=V.mesh.comm)
        v.getArray()[:] = m[:size_local].ravel()
        vecs.append(v)
    q = [vecs[0].duplicate() for _ in vecs]  # Gram-Schmidt
    for i, v in enumerate(vecs):
        v.copy(q[i])
        for j in range(i):
            q[i].axpy(-q[i].dot(q[j]), q[j])
        q[i].scale(1.0 / q[i].norm())
    return PETSc.NullSpace().create(vectors=q, comm=V.mesh.comm)


def krylov_amg(A: PETSc.Mat, V, rtol: float = 1e-8) -> dict:
    """GMRES(200) preconditioned by GAMG (smoothed aggregation with the rigid-body near-nullspace, the wheel's
    PETSc has no hypre): setup time, iterations and solve time to ``rtol``, for the large meshes' lever."""
    A.setNearNullSpace(rigid_body_modes(V))
    ksp = PETSc.KSP().create(A.getComm())
    ksp.setOperators(A)
    ksp.setType("gmres")
    ksp.setGMRESRestart(200)
    ksp.setTolerances(rtol=rtol, max_it=2000)
    pc = ksp.getPC()
    pc.setType("gamg")
    t0 = time.perf_counter()
    pc.setUp()
    setup = time.perf_counter() - t0
    x, b, solve = timed_solve(ksp, A)
    res = A.createVecLeft()
    A.mult(x, res)
    res.axpy(-1.0, b)
    out = {
        "ordering": "GAMG (rigid-body modes)",
        "factor": f"GMRES to {rtol:g}",
        "first_s": setup,
        "numeric_s": setup,
        "solve_s": solve,
        "iterations": ksp.getIterationNumber(),
        "converged": ksp.getConvergedReason() > 0,
        "preconditioner_residual": res.norm() / b.norm(),
    }
    ksp.destroy()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", default="default")
    ap.add_argument("--orderings", default="0,2,3,4,5,6,7", help="MUMPS ICNTL(7) values")
    ap.add_argument(
        "--blr",
        default="",
        help="block low-rank drop tolerances (CNTL(7)) to factorize with, automatic ordering, e.g. 1e-8,1e-6,1e-4: "
        "each row also gives one back-solve's residual on K and the GMRES iterations to 1e-10 it preconditions",
    )
    ap.add_argument(
        "--single",
        action="store_true",
        help="add the exact LU in single precision (MUMPS smumps, automatic ordering), with one back-solve's "
        "residual on K and the GMRES iterations to 1e-10 it preconditions",
    )
    ap.add_argument("--no-gamg", action="store_true", help="leave out the GMRES + GAMG row")
    ap.add_argument("--name", default=None, help="record name (default factorization_<resolution>)")
    args = ap.parse_args()
    A, mech = loaded_tangent(args.resolution)
    n = A.getSize()[0]
    At = A.copy()
    At.transpose()
    D = A.copy()
    D.axpy(-1.0, At)
    asym = D.norm(PETSc.NormType.FROBENIUS) / A.norm(PETSc.NormType.FROBENIUS)
    rows = []
    for o in [int(x) for x in args.orderings.split(",") if x]:
        r = factorize(A, o)
        print(
            f"{r['ordering']:>9} {r['factor']}: first {r['first_s']:.2f} s, numeric {r['numeric_s']:.2f} s, "
            f"solve {r['solve_s']:.3f} s, {r['factor_entries']:.3g} entries, {r['memory_mb']} MB",
            flush=True,
        )
        rows.append(r)
    approximate = [{"blr": float(x)} for x in args.blr.split(",") if x] + ([{"precision": "single"}] * args.single)
    for kw in approximate:  # BLR, single precision: approximate factors, measured as preconditioners of K
        r = factorize(A, 7, **kw)
        print(
            f"automatic {r['factor']}: first {r['first_s']:.2f} s, numeric {r['numeric_s']:.2f} s, solve "
            f"{r['solve_s']:.3f} s, {r['factor_entries']:.3g} entries, {r['memory_mb']} MB, ||K x - b|| / ||b|| = "
            f"{r['preconditioner_residual']:.2e}, GMRES {r['iterations']} its to 1e-10 in {r['gmres_s']:.2f} s",
            flush=True,
        )
        rows.append(r)
    best = min((r for r in rows if r["factor"] == "LU"), key=lambda r: r["numeric_s"])
    S = A.copy()
    S.axpy(1.0, At)
    S.scale(0.5)
    S.setOption(PETSc.Mat.Option.SYMMETRIC, True)
    order = next(k for k, v in ORDERINGS.items() if v == best["ordering"])
    chol = factorize(S, order, cholesky=True)
    res = A.createVecLeft()
    A.mult(chol["x"], res)
    res.axpy(-1.0, chol["b"])
    chol["preconditioner_residual"] = res.norm() / chol["b"].norm()
    print(
        f"LDL^T of sym(K), {chol['ordering']}: numeric {chol['numeric_s']:.2f} s, solve {chol['solve_s']:.3f} s, "
        f"||K x - b|| / ||b|| = {chol['preconditioner_residual']:.2e}"
    )
    rows.append(chol)
    amg = None if args.no_gamg else krylov_amg(A, mech.space)
    if amg is not None:
        print(
            f"GMRES + GAMG: setup {amg['first_s']:.2f} s, {amg['iterations']} iterations in {amg['solve_s']:.2f} s, "
            f"converged {amg['converged']}, ||K x - b|| / ||b|| = {amg['preconditioner_residual']:.2e}",
            flush=True,
        )
        rows.append(amg)
    keep = (
        "ordering",
        "factor",
        "first_s",
        "numeric_s",
        "solve_s",
        "factor_entries",
        "memory_mb",
        "preconditioner_residual",
        "iterations",
        "gmres_s",
    )
    table = [{k: r[k] for k in keep if k in r} for r in rows]
    record = {
        "benchmark": "factorization of the solid tangent",
        "machine": _common.machine(),
        "commit": _common.commit(),
        "resolution": args.resolution,
        "unknowns": n,
        "asymmetry": asym,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "rows": table,
    }
    lines = [
        f"# Factorization of the solid tangent K ({args.resolution} heart, {n} unknowns)\n",
        f"machine: {record['machine']}; commit {record['commit']}\n",
        f"||K - K^T||_F / ||K||_F = {asym:.3e} (healthy heart, LV 2 kPa, RV 0.5 kPa, alpha 30 % of peak); "
        f"peak memory of the process {record['peak_rss_mb']:.0f} MB (one factorization alive at a time)\n",
        "| ordering | factor | analysis + numeric (s) | numeric (s) | back-solve (s) | factor entries | memory (MB) "
        "| K x - b (rel.) | Krylov its |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table:
        pr = r.get("preconditioner_residual")
        lines.append(
            f"| {r['ordering']} | {r['factor']} | {r['first_s']:.2f} | {r['numeric_s']:.2f} | {r['solve_s']:.3f} "
            f"| {r.get('factor_entries', 0):.3g} | {r.get('memory_mb', '')} | {'' if pr is None else f'{pr:.2e}'} "
            f"| {r.get('iterations', '')} |"
        )
    lines.append(
        "\nK x - b: one back-solve's relative residual on K (LDL^T of sym(K), BLR, single: how good a preconditioner "
        "of K the factors are); Krylov its: GMRES iterations on K to the tolerance of the row (GAMG: 1e-8), or, for "
        "BLR and single-precision rows, preconditioned by those factors to 1e-10."
    )
    _common.write(args.name or f"factorization_{args.resolution}", record, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
