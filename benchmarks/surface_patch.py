"""Benchmark: passive end-diastolic volumes of the surface-patch hearts and their references (SPEC 5, 9).

A layer bonded to the epicardium can only stiffen the wall, so at the same end-diastolic pressures a surface-patch
heart must hold less blood than its reference (fibrotic / thinned fibrotic) heart, and the less the stiffer the
layer. The quasi-static passive inflation of each heart (active law off: alpha = 0 in diastole, SPEC 8) to fixed
LV / RV pressures is compared for the two ways the merged mesh gets its fibres (``patch.fiber_transfer``): the
legacy "nodal" path and the "quadrature" path (the reference heart's own quadrature-point fibres, cell by cell).

Hearts: the paper study's variants (src/heartpatch/data/studies/paper.toml) with the quick preset (the calibrated
coarse P2 heart), or ``--resolution default``. Writes benchmarks/results/surface_patch.{json,md}.

    python benchmarks/surface_patch.py [--resolution coarse] [--lv 12] [--rv 5] [--steps 4] [--hearts fibrotic surface]
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

#: (label, study variant, patch overrides); a None patch override marks a reference heart
HEARTS = [
    ("fibrotic", "fibrotic", None),
    ("surface", "surface", {}),
    ("soft surface (x0.5)", "soft_surface", {}),
    ("stiff layer (x4)", "surface", {"stiffness": 4.0}),
    ("stiff layer (x10)", "surface", {"stiffness": 10.0}),
    ("thinned fibrotic", "thinned_fibrotic", None),
    ("thin surface", "thin_surface", {}),
]
REFERENCE = {"surface": "fibrotic", "soft_surface": "fibrotic", "thin_surface": "thinned fibrotic"}


def measure(args) -> dict:
    from heartpatch.config import CaseConfig
    from heartpatch.heart import build_heart
    from heartpatch.inflation import inflate
    from heartpatch.study.spec import load_study
    from heartpatch.units import MMHG_TO_KPA

    study = load_study("paper", preset="quick")
    pressures = {"LV": args.lv * MMHG_TO_KPA, "RV": args.rv * MMHG_TO_KPA}
    rows = []
    for label, variant, patch in HEARTS:
        if args.hearts and label.split(" (")[0] not in args.hearts:
            continue
        for path in ("nodal", "quadrature") if patch is not None else (None,):
            data = copy.deepcopy(study.variants[variant].data)
            data["geometry"]["resolution"] = args.resolution
            if patch is not None:
                data["patch"].update(patch, fiber_transfer=path)
            case = CaseConfig.model_validate(data)
            t0 = time.perf_counter()
            heart = build_heart(case, active=False)
            v0 = heart.mechanics.cavity_volumes()
            res = inflate(heart.mechanics, heart.solver, pressures, steps=args.steps)
            rows.append(
                {
                    "heart": label,
                    "variant": variant,
                    "fiber_transfer": path,
                    "reference": None if patch is None else REFERENCE[variant],
                    "stiffness": case.patch.stiffness if case.patch is not None else None,
                    "V0_mL": {c: v / 1e3 for c, v in v0.items()},
                    "V_ED_mL": {c: res.volume[c][-1] / 1e3 for c in res.volume},
                    "seconds": time.perf_counter() - t0,
                }
            )
            print(
                f"{label:22s} {path or '-':10s} LV {rows[-1]['V_ED_mL']['LV']:9.4f}  RV {rows[-1]['V_ED_mL']['RV']:9.4f}"
                f"  ({rows[-1]['seconds']:.0f} s)",
                flush=True,
            )
    return {"resolution": args.resolution, "lv_mmHg": args.lv, "rv_mmHg": args.rv, "steps": args.steps, "rows": rows}


def markdown(data: dict) -> str:
    rows = data["rows"]
    ref = {r["heart"]: r for r in rows if r["fiber_transfer"] is None}
    out = [
        f"# Surface patch: passive ED volumes ({data['resolution']} BiV, P2, calibrated; LV {data['lv_mmHg']:g} / RV "
        f"{data['rv_mmHg']:g} mmHg)",
        "",
        f"commit {data.get('commit', '?')}, {data.get('date', '')}. Quasi-static inflation, active law off. dV = volume minus "
        "the reference heart's (fibrotic or thinned fibrotic) at the same pressures: a layer bonded to the "
        "epicardium can only make it negative. `nodal` = legacy fibre transfer, `quadrature` = new default.",
        "",
        "| heart | fibres | V0 LV mL | V0 RV mL | EDV LV mL | EDV RV mL | dV LV mL | dV RV mL |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        v0, v = r["V0_mL"], r["V_ED_mL"]
        if r["reference"] is None:
            d = ("", "")
        else:
            base = ref[r["reference"]]["V_ED_mL"]
            d = tuple(f"{v[c] - base[c]:+.4f}" for c in ("LV", "RV"))
        out.append(
            f"| {r['heart']} | {r['fiber_transfer'] or '(reference)'} | {v0['LV']:.4f} | {v0['RV']:.4f} | "
            f"{v['LV']:.4f} | {v['RV']:.4f} | {d[0]} | {d[1]} |"
        )
    out.append("")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="coarse", choices=["coarse", "default"])
    ap.add_argument("--lv", type=float, default=12.0, help="LV end-diastolic pressure, mmHg")
    ap.add_argument("--rv", type=float, default=5.0, help="RV end-diastolic pressure, mmHg")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument(
        "--hearts",
        nargs="*",
        default=None,
        help="only these hearts (labels without the bracket: fibrotic, surface, 'stiff layer', ...)",
    )
    ap.add_argument("--name", default=None, help="results file stem (default surface_patch[_<resolution>])")
    args = ap.parse_args()
    t0 = time.perf_counter()
    data = measure(args)
    data.update(
        wall_seconds_total=time.perf_counter() - t0,
        commit=_common.commit(),
        machine=_common.machine(),
        date=time.strftime("%Y-%m-%d %H:%M:%S"),
    )
    name = args.name or ("surface_patch" if args.resolution == "coarse" else f"surface_patch_{args.resolution}")
    _common.write(name, data, markdown(data))


if __name__ == "__main__":
    main()
