"""Benchmark: mesh convergence of the paper study's metrics and fractional recoveries (issue 15).

Runs the variants that carry the paper's findings (healthy, fibrotic, thinned fibrotic, basic, active_50, aligned_80,
surface, active_surface, thin_surface) on a ladder of meshes, each to its periodic state, with **one** calibrated
healthy heart for every mesh (the same material, activation and circulation: a convergence study changes the
discretisation only), then for every LV/RV metric and every FR: the values against the number of unknowns, the
mesh-converged estimate (Richardson on the uniform family coarse -> default -> fine; :mod:`heartpatch.convergence`),
the observed order and each mesh's mesh uncertainty (GCI). The graded mesh is measured against the same estimate.

Writes ``benchmarks/results/convergence.{json,md}``, ``convergence.png`` and, for each mesh, the table of its mesh
uncertainties ``OUT/<mode>/mesh_uncertainty_<level>.json`` in the format of
:func:`heartpatch.report.uncertainty.read_mesh_uncertainty` (copy it into a study directory as
``mesh_uncertainty.json`` and the report adds it to the error bars). It names the cheapest mesh whose FR(SV) and
FR(SW) are within ``--tol`` (0.02) of the converged values for every variant.

    python benchmarks/convergence.py --out results/conv                      # all levels (many hours on 2 cores)
    python benchmarks/convergence.py --out results/conv --levels coarse,default --variants healthy,fibrotic,basic
    python benchmarks/convergence.py --out results/conv --dry-run            # the plan, nothing computed

Each level is an ordinary study directory ``OUT/<mode>/<level>/`` (cached, resumable: run the same command again
after an interruption); a level that is complete is only summarised.

``--mode quasistatic`` (default) runs every mesh quasi-static to its periodic state; ``--mode dynamic`` runs the
paper study's own mode (each variant's quasi-static lead-in, then dynamic: about twice the cost). The mesh error is a
property of the discretisation, and the dynamic metrics differ from the quasi-static ones by at most 0.1 % (LV) and
0.3 % (RV peak) on the default heart and 0.23 % on the coarse one (``dynamics_default.md``, ``dynamics_coarse.md``),
so the quasi-static mesh uncertainties stand for the dynamic study's too; ``--mode dynamic`` checks that claim.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

from heartpatch.checkpoint import load_checkpoint, write_start_state  # noqa: E402
from heartpatch.config.hashing import file_digest, read_start_state  # noqa: E402
from heartpatch.convergence import (  # noqa: E402
    CHAMBERS,
    METRICS,
    estimate_levels,
    mesh_uncertainty_tables,
    pick_resolution,
)
from heartpatch.geometry.model import MESH_SIZE_FACTOR  # noqa: E402
from heartpatch.metrics import fractional_recovery_uncertainty  # noqa: E402
from heartpatch.report.findings import fractional_recoveries  # noqa: E402
from heartpatch.report.record import findings_from_record, study_record  # noqa: E402
from heartpatch.report.uncertainty import MESH_UNCERTAINTY_DIR_ENV, stored_mesh_uncertainty_path  # noqa: E402
from heartpatch.rundir import RunDirectory  # noqa: E402
from heartpatch.study import parse_study, run_study, study_path, variant_run  # noqa: E402
from heartpatch.study.store import finished_record, plan_study  # noqa: E402

VARIANTS = (
    "healthy",
    "fibrotic",
    "thinned_fibrotic",
    "basic",
    "active_50",
    "aligned_80",
    "surface",
    "active_surface",
    "thin_surface",
)
#: mesh levels: the case overrides of each; the uniform family (Richardson) and the others measured against it
LEVELS = {
    "coarse": {"geometry": {"resolution": "coarse"}},
    "default": {"geometry": {"resolution": "default"}},
    "fine": {"geometry": {"resolution": "fine"}},
    "xfine": {"geometry": {"resolution": "xfine"}},
    "graded": {"geometry": {"resolution": "graded"}},
    # a cheaper grading: 3 mm over the infarct (84k P2 dofs, 1.9x the default heart; graded_mesh.md), opt-in
    "graded_3mm": {"geometry": {"resolution": "graded", "infarct_size": 3.0}},
}
UNIFORM = tuple(MESH_SIZE_FACTOR)  # the uniform resolutions, coarsest first
#: the levels run without --levels (xfine, ~4x the default heart's unknowns, on request)
DEFAULT_LEVELS = ("coarse", "default", "fine", "graded")


MODES = ("quasistatic", "dynamic")


def study_of(levels: str, calibration: Path | None, mode: str = "quasistatic"):
    """The paper study with one preset per mesh level, in ``mode`` (its base heartbeat mode; "dynamic" is the paper
    study's own, with the quasi-static lead-in) and, if given, a fixed calibrated base case."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    path = study_path("paper")
    data = tomllib.loads(path.read_text())
    data["base"]["heartbeat"]["mode"] = mode
    if calibration is not None:
        data["study"]["base_case"] = str(calibration.resolve())
    presets = data.setdefault("presets", {})
    for level in levels:
        presets[f"conv_{level}"] = copy.deepcopy(LEVELS[level])
    return data, path


def level_study(data: dict, path: Path, level: str, variants, starts: dict[str, Path] | None = None):
    """The paper study on one mesh level, restricted to ``variants``; a variant in ``starts`` begins from that
    checkpoint's 0D state (``heartbeat.start_state``) instead of its own start."""
    data = copy.deepcopy(data)
    for name, start in (starts or {}).items():
        data["variants"][name].setdefault("heartbeat", {})["start_state"] = str(start.resolve())
    study = parse_study(data, source=str(path), root=path.parent, preset=f"conv_{level}")
    return study.select(list(variants))


def warm_starts(
    data: dict,
    path: Path,
    root: Path,
    levels: list[str],
    level: str,
    variants,
    seeded: dict | None = None,
    partials: dict | None = None,
) -> dict[str, tuple[Path, str]]:
    """Which variants of ``level`` start from the periodic state of the same variant on the nearest coarser level
    of ``levels`` (its 0D state; the heart inflated to its volumes), as ``name -> (start file, coarser level)``:
    every variant finished there, except one this level already computed or began from its own start (kept as it
    began, so a resumed study stays one study). A coarser level's variant finished here gives its checkpoint; one
    taken from a record (``seeded``: level -> variant -> values with ``state_x``) its stored 0D state, written to
    ``root/starts/<coarser>/<variant>.json`` (it hashes as the checkpoint it came from, so the variant is the same).
    A variant that a record holds unfinished on this level (``partials``: level -> variant -> ``state_x`` and
    ``cycles`` of its last finished beat, :func:`unfinished_states`) starts from there instead.

    Near the periodic state from the first beat, a variant needs fewer beats: the default heart's variants took 4-6
    from their own starts (PV prefit, or the healthy heart's state)."""
    before = levels[: levels.index(level)]
    if not before:
        return {}
    own = plan_study(level_study(data, path, level, variants), root / level)
    starts = {}
    for name in variants:
        if own.get(name) in ("cached", "resume"):
            continue
        partial_file = root / "starts" / f"{level}_partial" / f"{name}.json"
        partial = (partials or {}).get(level, {}).get(name)
        if partial is not None:  # its own run, unfinished on another machine: from its last finished beat
            origin = f"{level} after {partial['cycles']} beats"
            starts[name] = (write_start_state(partial_file, partial["state_x"], origin=origin), origin)
            continue
        done = finished_record(root / level, name)
        if done is not None and partial_file.is_file():  # finished here from such a start: kept, not run again
            if level_study(data, path, level, [name], {name: partial_file}).variants[name].hash == done.get("hash"):
                origin = json.loads(partial_file.read_text()).get("origin", f"{level}, its own earlier beats")
                starts[name] = (partial_file, origin)
                continue
        for coarser in reversed(before):
            ckpt = variant_run(root / coarser, name).checkpoint
            if finished_record(root / coarser, name) is not None and ckpt.is_file():
                starts[name] = (ckpt, coarser)
                break
            x = ((seeded or {}).get(coarser, {}).get(name) or {}).get("state_x")
            if x is not None:
                starts[name] = (write_start_state(root / "starts" / coarser / f"{name}.json", x), coarser)
                break
    return starts


def unfinished_states(out: Path, names) -> dict:
    """variant -> {"cycles", "periodicity_errors", "state_x"} of each variant of the level in ``out`` that is not
    finished but has a checkpoint of a finished beat: kept in the record, so that a run of this benchmark on another
    machine (``--record``) starts it from there instead of from the beginning."""
    found = {}
    for name in names:
        if finished_record(out, name) is not None:
            continue
        for work in sorted((out / "variants").glob(f"{name}.tmp-*")):
            run = RunDirectory(work)
            if run.has_checkpoint() and (cycles := run.cycles_done()):
                state = load_checkpoint(run.checkpoint, {})
                found[name] = {
                    "cycles": cycles,
                    "periodicity_errors": [float(e) for e in state.get("periodicity_errors", [])],
                    "state_x": [float(v) for v in state["x"]],
                }
    return found


def read_seed(record_path: Path, mode: str, calibration: Path) -> dict:
    """The finished variants of a stored convergence record (``--record``): level -> variant -> values, for the
    same mode and calibration. A record that names another calibration gives nothing; one that names none (written
    before records named it) is taken as made with this one, and the summary says so."""
    if not record_path.is_file():
        print(f"record {record_path}: not found, every variant is run")
        return {}
    rec = json.loads(record_path.read_text())
    if rec.get("mode") != mode:
        print(f"record {record_path}: mode {rec.get('mode')!r}, not {mode!r}: nothing taken from it")
        return {}
    digest = rec.get("calibration_digest")
    if digest is not None and digest != file_digest(calibration):
        print(f"record {record_path}: made with another calibration ({rec.get('calibration')}): nothing taken")
        return {}
    values = {lv: dict(v) for lv, v in (rec.get("values") or {}).items()}
    for vs in values.values():
        for v in vs.values():
            v.setdefault("commit", rec.get("commit"))
    return {
        "values": values,
        "findings": rec.get("findings") or {},
        "warm": rec.get("warm_starts") or {},
        "unfinished": rec.get("unfinished") or {},
    }


def seeded_variants(seed: dict, level: str, study, out: Path) -> dict:
    """The variants of ``level`` taken from the record: there, not finished under ``out``, the same variant (the
    record's hash, where it has one, is this study's: same case, same start), and no variant run here starts from
    its state (``start_from``; a warm start, ``heartbeat.start_state``, replaces that)."""
    taken = {}
    for name, v in (seed.get("values") or {}).get(level, {}).items():
        if name not in study.variants or finished_record(out, name) is not None:
            continue
        if v.get("hash") is not None and v["hash"] != study.variants[name].hash:
            print(f"    {level} {name}: the record's is another variant (hash differs), run again")
            continue
        taken[name] = v
    # a variant run here that starts from another one's state (start_from) needs that one finished here
    for name, var in study.variants.items():
        if name not in taken and var.start_from in taken:
            print(f"    {level} {var.start_from}: run again here, {name} starts from its state (start_from)")
            del taken[var.start_from]
    return taken


def run_level(data: dict, path: Path, level: str, variants, out: Path, jobs: int, ranks: int, starts=None):
    run_study(level_study(data, path, level, variants, starts), out, jobs=jobs, ranks_per_job=ranks)


def level_findings(out: Path, study) -> list[dict]:
    """The paper's findings on one level (its study record: verdict, margin), as ``heartpatch report`` has them."""
    return [
        {"key": f["key"], "verdict": f["verdict"], "margin": f.get("margin"), "statement": f["statement"]}
        for f in study_record(out, study=study)["findings"]
    ]


def level_values(out: Path, variants, study) -> dict:
    """variant -> {"dofs", "metrics": {chamber: {metric: value}}, "fr": {metric: value}} of a finished level (of
    ``study``, whatever subset the last runner in ``out`` ran)."""
    record = study_record(out, study=study)
    values = {}
    for name in variants:
        rec = record["variants"].get(name)
        if rec is None or rec["state"] != "done":
            continue
        run = variant_run(out, name)
        m = run.read_metrics()
        values[name] = {
            "hash": (finished_record(out, name) or {}).get("hash"),  # the variant (case and start) it is
            "commit": _common.commit(),  # of the benchmark run that wrote this record from the runs here
            "created": (m.get("provenance") or {}).get("created"),  # when the variant finished
            "dofs": m.get("dofs"),
            "cycles": m.get("cycles"),
            # the path to the periodic state and its cost (solver totals over the whole run, start included)
            "periodicity_errors": m.get("periodicity_errors"),
            "seconds_per_cycle": m.get("seconds_per_cycle"),
            "solver": {k: v for k, v in (m.get("solver") or {}).items() if not isinstance(v, list)},
            "metrics": {c: {k: rec["metrics"][c][k]["value"] for k in METRICS} for c in CHAMBERS},
            "periodicity": {c: {k: rec["metrics"][c][k]["uncertainty"] for k in METRICS} for c in CHAMBERS},
            "fr": {k: rec["fr"][k]["value"] for k in METRICS},
            "fr_uncertainty": {k: rec["fr"][k]["uncertainty"] for k in METRICS},
            "paper": rec.get("paper") or {},  # Table 3 (LV SV, SW, EF, peak) and its FR, None where absent
            # the periodic 0D state: a later run of this benchmark (--record) starts the next level from it
            "state_x": read_start_state(run.checkpoint).tolist() if run.checkpoint.is_file() else None,
        }
    return values


def merged_fr(study, values: dict) -> None:
    """Fill in the LV FRs (and their periodicity uncertainties) of a level whose variants come partly from a record:
    a variant run here whose healthy or reference heart was taken from the record has none in its own study
    record (SPEC 9, from the level's values)."""
    lv = {n: v["metrics"]["LV"] for n, v in values.items()}
    u = {n: v["periodicity"]["LV"] for n, v in values.items()}
    frs = fractional_recoveries(study, lv, metrics=METRICS)
    h = study.healthy
    for n, v in values.items():
        ref = study.variants[n].reference
        for k in METRICS:
            if v["fr"].get(k) is None and frs.get(n, {}).get(k) is not None:
                v["fr"][k] = frs[n][k]
                v.setdefault("fr_uncertainty", {})[k] = fractional_recovery_uncertainty(
                    lv[n][k], lv[ref][k], lv[h][k], u[n][k], u[ref][k], u[h][k]
                )


def merged_findings(study, values: dict) -> list[dict]:
    """The findings of a level whose variants come partly from a record: recomputed from the values alone (each
    metric's periodicity uncertainty; an FR's where the values carry it, else unknown)."""
    record = {"variants": {}}
    for name, v in values.items():
        fr_u = v.get("fr_uncertainty") or {}
        record["variants"][name] = {
            "state": "done",
            "metrics": {
                c: {
                    k: {"value": x, "uncertainty": v["periodicity"][c][k], "periodicity": v["periodicity"][c][k]}
                    for k, x in v["metrics"][c].items()
                }
                for c in CHAMBERS
            },
            "fr": {k: {"value": x, "uncertainty": fr_u.get(k)} for k, x in v["fr"].items()},
        }
    return [
        {"key": f.key, "verdict": f.verdict, "margin": f.as_dict().get("margin"), "statement": f.statement}
        for f in findings_from_record(study, record)
    ]


def _value(v: dict, kind: str, chamber: str | None, key: str):
    """One number of a variant's level values: a chamber's metric or an FR."""
    return v["metrics"][chamber][key] if kind == "metrics" else v["fr"][key]


def _fmt(x, digits=3):
    return "" if x is None else f"{x:.{digits}g}" if abs(x) < 1e-2 else f"{x:.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="results directory (one study directory per level)")
    ap.add_argument(
        "--levels", default=",".join(DEFAULT_LEVELS), help=f"mesh levels, of {', '.join(LEVELS)} (default: %(default)s)"
    )
    ap.add_argument("--variants", default=",".join(VARIANTS), help="variants of the paper study")
    ap.add_argument(
        "--calibration",
        type=Path,
        help="the calibrated healthy case used on every mesh (default: the stored one of the default mesh, else coarse)",
    )
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--ranks-per-job", type=int, default=1)
    ap.add_argument(
        "--mode", choices=MODES, default="quasistatic", help="heartbeat mode on every mesh (default: %(default)s)"
    )
    ap.add_argument("--tol", type=float, default=0.02, help="FR tolerance of the chosen resolution")
    ap.add_argument(
        "--store",
        action="store_true",
        help="also store each level's table as the package's mesh uncertainty of that built-in heart "
        "(src/heartpatch/data/mesh_uncertainty/), which every study report on it then uses",
    )
    ap.add_argument(
        "--no-warm-start",
        action="store_true",
        help="every variant from its own start (PV prefit or start_from) instead of the periodic state of the same "
        "variant on the nearest coarser level (warm_starts)",
    )
    ap.add_argument(
        "--record",
        type=Path,
        help="a stored convergence record (e.g. benchmarks/results/convergence.json): a level's variant it holds "
        "and --out has not finished is taken from it, not run, and its periodic 0D state warm-starts the next level, "
        "so the study goes on across machines from the committed record (same mode and calibration)",
    )
    ap.add_argument(
        "--factor-precision",
        choices=("double", "single"),
        default="double",
        help="numerics.factor_precision of every run: 'single' factorizes faster in half the memory and converges to "
        "the same states (hash-neutral: the record's variants stay the same ones)",
    )
    ap.add_argument("--dry-run", action="store_true", help="print the plan and stop")
    ap.add_argument(
        "--no-run",
        action="store_true",
        help="run nothing: summarise the variants finished so far (e.g. while a level is still running)",
    )
    args = ap.parse_args()
    os.environ[MESH_UNCERTAINTY_DIR_ENV] = "none"  # this study measures the mesh error: no stored table enters it
    levels = [lv for lv in args.levels.split(",") if lv]
    variants = [v for v in args.variants.split(",") if v]
    unknown = [lv for lv in levels if lv not in LEVELS]
    if unknown:
        ap.error(f"unknown level(s) {unknown}; choose from {list(LEVELS)}")
    if args.calibration is None:  # one calibration on every mesh: the stored one of the default mesh, else coarse
        from heartpatch.calibration.store import default_calibration_dir, stored_resolutions

        ref = "default" if "default" in stored_resolutions() else "coarse"
        args.calibration = default_calibration_dir(ref) / "healthy.toml"
        print(f"calibration on every mesh: {args.calibration} (the stored '{ref}' calibration)")
    data, path = study_of(levels, args.calibration, args.mode)
    data["base"].setdefault("numerics", {})["factor_precision"] = args.factor_precision
    root = args.out / args.mode

    seed = read_seed(args.record, args.mode, args.calibration) if args.record else {}
    values, findings, warm, seeded = {}, {}, {}, {}
    for level in levels:
        out = root / level
        starts = (
            {}
            if args.no_warm_start
            else warm_starts(data, path, root, levels, level, variants, seeded, seed.get("unfinished"))
        )
        paths = {n: p for n, (p, _) in starts.items()}
        whole = level_study(data, path, level, variants, paths)
        seeded[level] = seeded_variants(seed, level, whole, out)
        to_run = [n for n in variants if n not in seeded[level]]
        took = f"; from the record: {', '.join(seeded[level])}" if seeded[level] else ""
        if args.dry_run:
            warm_of = ", ".join(f"{n} ({c})" for n, (_, c) in starts.items() if n in to_run)
            print(f"{level} ({args.mode}): run {', '.join(to_run) or 'nothing'} -> {out}{took}; warm: {warm_of}")
            continue
        print(f"=== level {level} ({args.mode}): {len(to_run)} variants -> {out}{took}", flush=True)
        if to_run and not args.no_run:
            run_level(data, path, level, to_run, out, args.jobs, args.ranks_per_job, paths)
        local, study = {}, whole.select(to_run)
        if to_run and (out / "study.json").is_file():
            local = level_values(out, to_run, study)
        elif not seeded[level]:
            print(f"    {level}: not started, left out")
            continue
        values[level] = {n: local.get(n) or seeded[level][n] for n in variants if n in local or n in seeded[level]}
        warm[level] = {n: c for n, (_, c) in starts.items() if n in local}
        warm[level] |= {n: c for n, c in seed.get("warm", {}).get(level, {}).items() if n in seeded[level]}
        if not seeded[level]:
            findings[level] = level_findings(out, study)
        elif not local:
            findings[level] = seed["findings"].get(level, [])
        else:
            merged_fr(whole, values[level])
            findings[level] = merged_findings(whole, values[level])
    if args.dry_run:
        return
    levels = [lv for lv in levels if lv in values]
    family = [lv for lv in UNIFORM if lv in levels]
    est = estimate_levels(values, family, variants)
    tables = mesh_uncertainty_tables(values, est, levels, family)
    degree = data["base"]["numerics"]["degree"]  # the paper study's, on every level
    for level, table in tables.items():
        table["source"] += (
            f" ({args.mode} beats, calibration {args.calibration.parent.name}, commit {_common.commit()})"
        )
        geometry = LEVELS[level]["geometry"]
        table["mesh"] = {"kind": "biv", "degree": degree, **geometry}
        text = json.dumps(table, indent=2) + "\n"
        root.mkdir(parents=True, exist_ok=True)
        (root / f"mesh_uncertainty_{level}.json").write_text(text)
        if args.store and set(geometry) != {"resolution"}:
            print(f"not stored: {level} is not a named resolution (a study on it names its own table)")
        elif args.store:
            target = stored_mesh_uncertainty_path(table["mesh"]["resolution"], degree)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(text)
            print(f"stored {target}")
    fr_levels = [lv for lv in family if values.get(lv)]  # the Richardson family
    # every mesh is a candidate (a graded one against the uniform family's estimate)
    cost = {lv: max(v["dofs"] for v in values[lv].values()) for lv in levels if values.get(lv)}
    fr = {lv: {n: values[lv][n]["fr"] for n in values[lv]} for lv in cost}
    fr_star = {n: e["fr"] for n, e in est.items() if e["levels"] == fr_levels}
    chosen, table = (
        pick_resolution(list(cost), cost, fr, fr_star, tol=args.tol, family=fr_levels) if cost else (None, {})
    )
    missing = {lv: [n for n in variants if n not in values.get(lv, {})] for lv in levels}
    missing = {lv: m for lv, m in missing.items() if m}
    record = {
        "benchmark": "mesh convergence of the paper study",
        "incomplete": missing,  # level -> the variants not finished on it (no pick until every FR is on every level)
        "machine": _common.machine(),
        "commit": _common.commit(),
        "mode": args.mode,
        "calibration": str(args.calibration),
        "calibration_digest": file_digest(args.calibration),
        # level -> the variants taken from an earlier record (--record; each value says its commit)
        "from_record": {lv: sorted(v) for lv, v in seeded.items() if v and lv in values},
        # level -> the variants not finished here, from the checkpoint of their last finished beat (--record resumes)
        "unfinished": {lv: u for lv in levels if (u := unfinished_states(root / lv, missing.get(lv, [])))},
        "levels": levels,
        "values": values,
        "estimates": {
            n: {
                "levels": e["levels"],
                "dofs": e["dofs"],
                "metrics": {c: {k: x.as_dict() for k, x in e["metrics"][c].items()} for c in CHAMBERS},
                "fr": {k: x.as_dict() for k, x in e["fr"].items()},
            }
            for n, e in est.items()
        },
        "resolution": {"tolerance": args.tol, "chosen": chosen, "levels": table},
        "findings": findings,
        "warm_starts": warm,  # level -> {variant: the coarser level whose periodic 0D state it started from}
    }
    lines = [
        "# Mesh convergence of the paper study\n",
        f"machine: {record['machine']}; commit {record['commit']}\n",
        f"mode: {args.mode}; levels: {', '.join(levels)}; Richardson on {', '.join(fr_levels)} (h = N^(-1/3), GCI F_s = 1.25 / 3)\n",
        f"cheapest mesh with every FR(SV), FR(SW) within {args.tol} of the converged value: {chosen or 'none'}\n",
        *(
            f"- {lv}: worst |FR - FR*| = {_fmt(t['worst'])} ({t['where']}) -> {'within' if t['within'] else 'not'}"
            for lv, t in table.items()
        ),
        *(
            f"- {lv} is incomplete ({len(variants) - len(m)} of {len(variants)} variants; not yet: {', '.join(m)}): "
            "an FR estimate needs every level of the family, so no mesh can be picked (inf) until these finish"
            for lv, m in missing.items()
        ),
        *(
            f"- {lv}: unfinished here, kept to resume elsewhere (--record): "
            + ", ".join(
                f"{n} after {u['cycles']} beats (errors {', '.join(f'{e:.2g}' for e in u['periodicity_errors'])})"
                for n, u in us.items()
            )
            for lv, us in record["unfinished"].items()
        ),
        *(
            f"- {lv}: taken from an earlier record (--record): "
            + ", ".join(f"{n} (commit {values[lv][n].get('commit')})" for n in names)
            for lv, names in record["from_record"].items()
        ),
        *(
            f"- {lv}: started from the periodic 0D state of a coarser level: "
            + ", ".join(f"{n} ({c})" for n, c in w.items())
            for lv, w in warm.items()
            if w
        ),
        "",
        "| variant | quantity | " + " | ".join(f"{lv}" for lv in levels) + " | converged | order | status | paper |",
        "|---|---|" + "---|" * len(levels) + "---|---|---|---|",
    ]
    for name, e in est.items():
        rows = [(f"LV {k}", e["metrics"]["LV"][k], ("metrics", "LV", k)) for k in METRICS]
        rows += [
            (f"FR {k}", e["fr"][k], ("fr", None, k))
            for k in ("sv_ml", "sw_j", "ef")
            if any(values[lv].get(name, {}).get("fr", {}).get(k) is not None for lv in levels)
        ]  # (a reference variant has no FR)
        for label, x, where in rows:
            cells = [_fmt(_value(values[lv][name], *where)) if name in values.get(lv, {}) else "" for lv in levels]
            paper = next((values[lv][name]["paper"] for lv in levels if name in values.get(lv, {})), {})
            kind, chamber, key = where
            ref = paper.get(key if kind == "metrics" else f"fr_{key}") if chamber in (None, "LV") else None
            lines.append(
                f"| {name} | {label} | " + " | ".join(cells) + f" | {_fmt(x.value)} | {_fmt(x.order, 2)} | {x.status} "
                f"| {_fmt(ref)} |"
            )
    lines += [
        "",
        "## Beats to the periodic state and their cost",
        "",
        "Periodicity error after each beat (SPEC 7), mean wall seconds per beat (on a shared machine: compare counts, "
        "not seconds), factorizations of the tangent and Newton iterations per solve over the whole run.",
        "",
        "| variant | level | start | errors after beat 1, 2, ... | s per beat | factorizations | its per solve |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in variants:
        for lv in levels:
            v = values[lv].get(name)
            if v is None or not v.get("periodicity_errors"):
                continue
            sol, spc = v["solver"], v["seconds_per_cycle"] or []
            its = sol.get("iterations", 0) / sol["solves"] if sol.get("solves") else None
            lines.append(
                f"| {name} | {lv} | {'warm (' + warm[lv][name] + ')' if name in warm.get(lv, {}) else 'own'} "
                f"| {', '.join(f'{e:.2g}' for e in v['periodicity_errors'])} "
                f"| {sum(spc) / len(spc):.0f} | {sol.get('factorizations', '')} | {_fmt(its, 2)} |"
                if spc
                else f"| {name} | {lv} | | {', '.join(f'{e:.2g}' for e in v['periodicity_errors'])} | | | |"
            )
    lines += [
        "",
        "## The paper's findings on each mesh (periodicity uncertainty; the mesh part is what this measures)",
        "",
    ]
    lines += ["| finding | " + " | ".join(levels) + " |", "|---|" + "---|" * len(levels)]
    by_level = {lv: {f["key"]: f for f in findings.get(lv, [])} for lv in levels}
    for f in findings.get(levels[0], []) if levels else []:
        cells = []
        for lv in levels:
            g = by_level[lv].get(f["key"])
            m = (g or {}).get("margin") or {}
            diff, u = m.get("difference"), m.get("uncertainty")
            margin = "" if diff is None else f" ({diff:+.3g}" + ("" if u is None else f" ± {u:.2g}") + ")"
            cells.append("" if g is None else g["verdict"] + margin)
        lines.append(f"| {f['statement']} | " + " | ".join(cells) + " |")
    # a run of some variants only writes its own record: the study's record (the one --record resumes from) keeps
    # every variant
    stem = "convergence" if set(VARIANTS) <= set(variants) else "convergence_" + "_".join(variants)
    if stem != "convergence":
        print(f"some variants only: recorded as {stem}, benchmarks/results/convergence.* left as it is")
    _common.write(stem, record, "\n".join(lines) + "\n")
    _plot(values, est, levels, stem)


def _plot(values, est, levels, stem: str = "convergence") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from heartpatch.output import save_figure

    quantities = [("LV sv_ml", "metrics"), ("LV edv_ml", "metrics"), ("LV sw_j", "metrics"), ("FR sv_ml", "fr")]
    fig, axes = plt.subplots(1, len(quantities), figsize=(4.2 * len(quantities), 3.6))
    for ax, (q, kind) in zip(axes, quantities, strict=True):
        key = q.split()[-1]
        for name, e in est.items():
            pts = [
                (
                    values[lv][name]["dofs"],
                    values[lv][name]["metrics"]["LV"][key] if kind == "metrics" else values[lv][name]["fr"][key],
                )
                for lv in levels
                if name in values.get(lv, {})
            ]
            if not pts:
                continue
            n, y = zip(*sorted(pts), strict=True)
            (line,) = ax.semilogx(n, y, "o-", label=name)
            star = e["metrics"]["LV"][key] if kind == "metrics" else e["fr"][key]
            if star.value is not None:
                ax.axhline(star.value, color=line.get_color(), ls=":", lw=0.8)
        ax.set_xlabel("unknowns")
        ax.set_title(q)
    axes[0].legend(fontsize=6)
    save_figure(fig, _common.RESULTS / f"{stem}.png")


if __name__ == "__main__":
    main()
