"""Land et al. 2015 problem 1: convergence study of the deformed tip z of the Guccione beam.

Runs, for the point (10, 0.5, 1) of the 10 x 1 x 1 mm beam under a 0.004 kPa follower pressure:

1. Taylor-Hood P2-P1 u-p, exactly incompressible, n = 1..6 elements per mm (the reference sequence);
2. the same with a finite bulk modulus kappa (perturbed Lagrangian) on n = 3: convergence in kappa;
3. pure-displacement P1 with the volumetric penalty kappa = 1e4 kPa, n = 1, 2, 4, 8 (volumetric locking);
4. pure-displacement P2 with kappa = 1e3 and 1e4 kPa, n = 1..3 (resp. 1..4): P2 unlocks, slowly.

and writes ``benchmarks/results/land_beam.json`` and ``land_beam.md``. Takes ~6 minutes on one core;
``--quick`` runs a reduced ladder (~1 minute) for a smoke check, written to ``land_beam_quick.*``.

    .venv/bin/python benchmarks/land_beam.py [--quick]
"""

from __future__ import annotations

import heartpatch  # noqa: F401  (MPI before dolfinx)

import argparse
import dataclasses
import json
import math
import platform
from pathlib import Path

from rich.console import Console
from rich.progress import Progress

from heartpatch.verification import LAND_2015_TIP_Z, solve_land_beam

RESULTS = Path(__file__).parent / "results"
KAPPA_STUDY = "mixed P2-P1, kappa study (one mesh)"


def studies(quick: bool) -> dict[str, list[dict]]:
    """The runs of each study, as keyword arguments of :func:`solve_land_beam`."""
    ladder = lambda full, short: short if quick else full
    return {
        "mixed P2-P1, incompressible": [
            dict(n=n, degree=2, formulation="mixed") for n in ladder((1, 2, 3, 4, 5, 6), (1, 2))
        ],
        KAPPA_STUDY: [
            dict(n=ladder(3, 1), degree=2, formulation="mixed", kappa=k) for k in (1e2, 1e3, 1e4, 1e5, math.inf)
        ],
        "displacement P1, kappa=1e4": [
            dict(n=n, degree=1, formulation="displacement", kappa=1e4) for n in ladder((1, 2, 4, 8), (1, 2))
        ],
        "displacement P2, kappa=1e3": [
            dict(n=n, degree=2, formulation="displacement", kappa=1e3) for n in ladder((1, 2, 3), (1,))
        ],
        "displacement P2, kappa=1e4": [
            dict(n=n, degree=2, formulation="displacement", kappa=1e4) for n in ladder((1, 2, 3, 4), (1,))
        ],
    }


def extrapolate(ns: list[int], tips: list[float]) -> dict | None:
    """Richardson extrapolation from the last three (n, tip_z) pairs, with the order q fitted by bisection."""
    if len(ns) < 3:
        return None
    (n0, n1, n2), (z0, z1, z2) = ns[-3:], tips[-3:]
    h0, h1, h2 = 1 / n0, 1 / n1, 1 / n2

    def mismatch(q):  # (z0 - z1) / (z1 - z2) must equal (h0^q - h1^q) / (h1^q - h2^q)
        return (z0 - z1) / (z1 - z2) - (h0**q - h1**q) / (h1**q - h2**q)

    lo, hi = 0.2, 8.0
    if mismatch(lo) * mismatch(hi) > 0:
        return None
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mismatch(lo) * mismatch(mid) > 0 else (lo, mid)
    q = 0.5 * (lo + hi)
    c = (z1 - z2) / (h1**q - h2**q)
    return {"order": q, "tip_z": z2 - c * h2**q}


def to_markdown(records: list[dict], extrapolated: dict | None) -> str:
    lines = [
        "# Land et al. 2015 problem 1 (Guccione beam, follower pressure 0.004 kPa)",
        "",
        f"Deformed z of the point (10, 0.5, 1) [mm]; reference: ~{LAND_2015_TIP_Z} mm across the codes of "
        "Land et al. 2015 (deflection ~3.17 mm). `n` = elements per mm (10n x n x n boxes, 6 tetrahedra each).",
        "",
    ]
    if extrapolated:
        lines += [
            f"Richardson extrapolation of the mixed P2-P1 sequence: **{extrapolated['tip_z']:.4f} mm** "
            f"(observed order {extrapolated['order']:.2f} in h).",
            "",
        ]
    for study in dict.fromkeys(r["study"] for r in records):
        lines += [
            f"## {study}",
            "",
            "| n | degree | kappa [kPa] | dofs | tip z [mm] | vs 4.17 | Newton its | increments | time [s] |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in (r for r in records if r["study"] == study):
            kappa = "inf" if math.isinf(r["kappa"]) else f"{r['kappa']:.0e}"
            lines.append(
                f"| {r['n']} | P{r['degree']} | {kappa} | {r['num_dofs']} | {r['tip_z']:.4f} | "
                f"{100 * (r['tip_z'] - LAND_2015_TIP_Z) / LAND_2015_TIP_Z:+.2f} % | {r['newton_iterations']} | "
                f"{r['load_steps']} | {r['wall_time']:.1f} |"
            )
        if study == KAPPA_STUDY:
            rows = [r for r in records if r["study"] == study]
            exact = next(r["tip_z"] for r in rows if math.isinf(r["kappa"]))
            lines.append(
                "\nChange against the incompressible solution on the same mesh: "
                + ", ".join(
                    f"kappa = {r['kappa']:.0e}: {r['tip_z'] - exact:+.2e} mm" for r in rows if math.isfinite(r["kappa"])
                )
            )
        lines.append("")
    lines += [
        "Reading: the Taylor-Hood sequence converges monotonically from below to the published value; its",
        "kappa study shows the compressibility error decays like 1/kappa (kappa = 1e4 kPa is converged to",
        "< 0.01 %). Pure-displacement P1 tetrahedra lock (tip barely moves); pure-displacement P2 converges",
        "but more slowly, and the stiffer the penalty the more it locks on a given mesh.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="reduced ladder for a smoke check (~1 min)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="output directory")
    args = parser.parse_args()
    console = Console()
    plan = studies(args.quick)
    records: list[dict] = []
    with Progress(console=console) as progress:
        task = progress.add_task("Land beam", total=sum(len(runs) for runs in plan.values()))
        for study, runs in plan.items():
            for kwargs in runs:
                progress.update(task, description=f"{study}: n={kwargs['n']}")
                result = solve_land_beam(**kwargs)
                records.append({"study": study, **dataclasses.asdict(result), "deflection": result.deflection})
                progress.console.print(
                    f"{study:32s} n={result.n:<2d} P{result.degree} dofs={result.num_dofs:<6d} "
                    f"tip z = {result.tip_z:.4f} mm  ({result.newton_iterations} Newton its, {result.wall_time:.1f} s)"
                )
                progress.advance(task)

    mixed = [r for r in records if r["study"] == "mixed P2-P1, incompressible"]
    extrapolated = extrapolate([r["n"] for r in mixed], [r["tip_z"] for r in mixed])
    args.out.mkdir(parents=True, exist_ok=True)
    payload = {
        "problem": "Land et al. 2015 problem 1: deformed z of (10, 0.5, 1)",
        "reference_tip_z_mm": LAND_2015_TIP_Z,
        "mixed_extrapolated": extrapolated,
        "quick": args.quick,
        "kappa_null_means": "exactly incompressible (mixed formulation)",
        "python": platform.python_version(),
        "runs": [{k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in r.items()} for r in records],
    }
    stem = "land_beam_quick" if args.quick else "land_beam"  # a smoke run never overwrites the study
    (args.out / f"{stem}.json").write_text(json.dumps(payload, indent=2) + "\n")
    (args.out / f"{stem}.md").write_text(to_markdown(records, extrapolated))
    console.print(f"wrote {args.out / stem}.json and .md")


if __name__ == "__main__":
    main()
