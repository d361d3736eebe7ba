"""Benchmark: the graded BiV mesh (issue 15.1) against the uniform default mesh.

For the default mesh, the graded mesh with its defaults (2 mm over the infarct, 6.44 mm elsewhere) and the graded
mesh with infarct_size = 3 mm: build time (gmsh + distribution, no cache), cells, P2 displacement dofs, radius-ratio
quality, element sizes (mean edge length per cell) in the infarct core (15 mm ball about the default centre), in
the border zone ball (30 mm) and in the remote wall (beyond graded_radius + grading_distance), and the default
2 mm surface patch built on each mesh (its layer quality and volume error against the exact lens, SPEC 5).
Writes benchmarks/results/graded_mesh.{json,md}.

    python benchmarks/graded_mesh.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

MESHES = {
    "default (uniform)": ("default", None),
    "graded (defaults)": ("graded", {}),
    "graded, infarct_size = 3 mm": ("graded", {"infarct_size": 3.0}),
}


def measure(resolution: str, grading: dict | None) -> dict:
    import numpy as np

    from heartpatch import geometry as G
    from heartpatch import meshkit as mk
    from heartpatch import tissue as T
    from heartpatch.config import InfarctSpec, PatchSpec

    params = G.BiVParameters()
    t0 = time.perf_counter()
    g = G.biv_ellipsoid(params, resolution, cache_dir=False, grading=grading)
    build = time.perf_counter() - t0
    report = G.check_mesh(g.mesh)
    centre = np.asarray(g.landmarks["lv_free_wall_mid"])
    resolved = G.resolve_grading(params, "graded", grading or {})
    remote_r = resolved.graded_radius + resolved.grading_distance
    infarct = InfarctSpec()
    core = G.element_sizes(g, centre, infarct.core_radius, remote_r)
    border = G.element_sizes(g, centre, infarct.border_radius)
    patch = PatchSpec(kind="surface")
    t1 = time.perf_counter()
    patched = T.add_surface_patch(g, thickness=patch.thickness, radius=patch.radius, layers=patch.layers)
    t_patch = time.perf_counter() - t1
    b = T.gather_mesh(patched)
    layer = b.cell_values == T.PATCH
    q_layer = mk.radius_ratio(b.points, b.cells)[layer]
    lens = T.reference_lens_volume(params.lv_epi_r_short, params.lv_epi_r_long, centre, patch.thickness, patch.radius)
    thinned = T.thin_infarct(g, infarct)
    bt = T.gather_mesh(thinned)
    return {
        "resolution": resolution,
        "grading": g.parameters.get("grading"),
        "mesh_hash": g.mesh_hash,
        "build_seconds": build,
        "cells": report.num_cells,
        "vertices": report.num_vertices,
        "p2_dofs": G.p2_dofs(g.mesh),
        "quality_min": report.quality_min,
        "quality_mean": report.quality_mean,
        "valid": report.valid,
        "core": core.to_dict(),
        "border_zone_ball": border.to_dict(),
        "remote_radius": remote_r,
        "core_elements_across": 2 * infarct.core_radius / core.inside_median,
        "surface_patch": {
            "seconds": t_patch,
            "layer_cells": int(layer.sum()),
            "layer_quality_min": float(q_layer.min()),
            "layer_quality_median": float(np.median(q_layer)),
            "volume_error_vs_lens": T.patch_volume(patched) / lens - 1.0,
            "valid": G.check_tetrahedra(b.points, b.cells).valid,
        },
        "thinned": {
            "valid": G.check_tetrahedra(bt.points, bt.cells).valid,
            "quality_min": G.check_tetrahedra(bt.points, bt.cells).quality_min,
        },
    }


def markdown(data: dict) -> str:
    rows = data["meshes"]
    ref = rows["default (uniform)"]["p2_dofs"]
    lines = [
        "# Graded BiV mesh (issue 15.1)",
        "",
        f"commit {data['commit']}, {data['machine']['date']}, host {data['machine']['host']} "
        f"({data['machine']['cpus']} cpus, load {data['machine']['load_average_1_5_15min'][0]:.1f}); serial, "
        "no mesh cache (build = gmsh + distribution). Sizes are the mean edge length per cell (mm), median over the "
        "cells whose centroid is within 15 mm (infarct core) / 30 mm (border zone ball) of the default infarct "
        "centre, or beyond graded_radius + grading_distance (remote; 35 + 17.8 mm for the default grading).",
        "",
        "| mesh | build (s) | cells | P2 dofs | x default | quality min / mean | core size (max) | core elements "
        "across 30 mm | border-zone ball size | remote size | patch layer cells | patch quality min / median | "
        "patch volume error | thinned valid |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        c, bz, sp = r["core"], r["border_zone_ball"], r["surface_patch"]
        lines.append(
            f"| {name} | {r['build_seconds']:.1f} | {r['cells']} | {r['p2_dofs']} | {r['p2_dofs'] / ref:.2f} | "
            f"{r['quality_min']:.3f} / {r['quality_mean']:.3f} | {c['inside_median']:.2f} ({c['inside_max']:.2f}) | "
            f"{r['core_elements_across']:.1f} | {bz['inside_median']:.2f} | {c['outside_median']:.2f} | "
            f"{sp['layer_cells']} | {sp['layer_quality_min']:.3f} / {sp['layer_quality_median']:.3f} | "
            f"{100 * sp['volume_error_vs_lens']:+.2f} % | {r['thinned']['valid']} |"
        )
    lines += [
        "",
        "The gmsh target size is `infarct_size` within `graded_radius` (35 mm: the default border zone / patch "
        "radius 30 mm + 5 mm) of the centre and grows linearly to `remote_size` over `grading_distance` ((remote - "
        "infarct) / 0.25); a Delaunay tetrahedron's mean edge is ~1.1-1.3 x its target size. The remote median of "
        "the uniform mesh is below its core's because the thin RV wall (5 mm) and the apex take smaller elements. "
        "Build times are wall-clock on a shared machine (see the load average). `infarct_size` = 2 mm is a gmsh "
        "target size, as the default's '6.4 mm' is; measured as the mean edge, the default graded core has "
        "~2.7 mm elements (the uniform default's core: ~7.9 mm).",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    import heartpatch  # noqa: F401

    data = {"machine": _common.machine(), "commit": _common.commit(), "meshes": {}}
    for name, (resolution, grading) in MESHES.items():
        data["meshes"][name] = measure(resolution, grading)
        print(name, {k: data["meshes"][name][k] for k in ("build_seconds", "p2_dofs", "quality_min")}, flush=True)
    _common.write("graded_mesh", data, markdown(data))


if __name__ == "__main__":
    main()
