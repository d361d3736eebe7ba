"""Benchmark: the time-discretisation error of the heartbeat (the phase steps ``dt_active`` / ``dt_passive``).

Every run beats the calibrated healthy heart of ``--resolution`` once from the same state (``--start``: a periodic
checkpoint of that heart; the default runs it first, quasi-static to periodicity with today's steps, in
``--out``/start), with the steps scaled by each ``--factors`` entry (1 = today's 5 ms / 20 ms). Same start, same
beat: the differences between the runs are the time-discretisation error alone (no periodicity part). For each
metric (LV and RV EDV, ESV, SV, EF, SW, peak pressure) it records the value per step size, the observed order
``p = log2(|m(2h) - m(h)| / |m(h) - m(h/2)|)`` where three factors halve, and the Richardson estimate of the error
of each step size against the extrapolated value. Written to ``benchmarks/results/time_step_<resolution>.{json,md}``.

    python benchmarks/time_step.py --resolution coarse --out results/time_step_coarse [--factors 0.5,1,2]
    python benchmarks/time_step.py --start results/x/variants/healthy/checkpoint.npz --out results/ts

This is the evidence for changing the steps: a coarser step is acceptable where its error is below what the study
resolves (the speed issue asks for every healthy metric within 1e-4 relative of today's path).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

from heartpatch.calibration import default_calibration_dir  # noqa: E402
from heartpatch.config import load_case  # noqa: E402
from heartpatch.config.base import read_toml  # noqa: E402
from heartpatch.calibration.store import toml_dumps  # noqa: E402

METRICS = ("edv_ml", "esv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg")
HEARTPATCH = str(Path(sys.executable).with_name("heartpatch"))


def case_file(resolution: str, factor: float | None, cycles: int, path: Path, events: str = "step") -> Path:
    """The calibrated healthy case of ``resolution`` with its steps times ``factor`` (None: today's steps,
    until periodic) and ``heartbeat.valve_events``, written to ``path`` (the activation table by absolute path)."""
    source = default_calibration_dir(resolution) / "healthy.toml"
    data = read_toml(source)
    data["activation"]["table"] = str((source.parent / data["activation"]["table"]).resolve())
    hb = data.setdefault("heartbeat", {})
    cfg = load_case(source)
    if factor is not None:
        hb.update(
            dt_active=cfg.heartbeat.dt_active * factor,
            dt_passive=cfg.heartbeat.dt_passive * factor,
            dt_min=min(cfg.heartbeat.dt_min, cfg.heartbeat.dt_active * factor),
            max_cycles=cycles,
            min_cycles=cycles,
            accelerate=False,
            output_times=[0.2],
            valve_events=events,
        )
    data["geometry"]["resolution"] = resolution
    data["name"] = f"healthy_dt_x{factor}_{events}" if factor is not None else "healthy_start"
    path.write_text(toml_dumps(data))
    return path


def run(case: Path, out: Path, restart: Path | None) -> subprocess.Popen:
    cmd = [HEARTPATCH, "run", str(case), "--out", str(out)] + (["--restart", str(restart)] if restart else [])
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    log = open(f"{out}.log", "w")  # noqa: SIM115 (closed with the process)
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)


def richardson(values: dict[float, float]) -> dict:
    """Observed order and extrapolated value from the three smallest factors that halve (h/2, h, 2h)."""
    f = sorted(values)
    for a, b, c in zip(f, f[1:], f[2:], strict=False):
        if math.isclose(b, 2 * a) and math.isclose(c, 2 * b):
            d1, d2 = values[b] - values[a], values[c] - values[b]
            if d1 == 0 or d2 == 0 or d1 * d2 < 0:
                return {"order": None, "extrapolated": None}
            p = math.log2(d2 / d1)
            return {"order": p, "extrapolated": values[a] - d1 / (2**p - 1)}
    return {"order": None, "extrapolated": None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", default="coarse")
    ap.add_argument("--factors", default="0.5,1,2", help="multipliers of today's dt_active and dt_passive")
    ap.add_argument("--cycles", type=int, default=1, help="beats of each run from the start state")
    ap.add_argument("--start", type=Path, help="periodic checkpoint of the calibrated healthy heart")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time (1 rank each)")
    ap.add_argument("--remark", action="append", default=[])
    ap.add_argument(
        "--valve-events",
        default="step",
        help="heartbeat.valve_events of the runs, one or both of step,land (both: side by side, recorded as "
        "time_step_<resolution>_events)",
    )
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    start = args.start
    if start is None:
        start_dir = args.out / "start"
        if not (start_dir / "metrics.json").is_file():
            p = run(case_file(args.resolution, None, 0, args.out / "start.toml"), start_dir, None)
            if p.wait() != 0:
                raise SystemExit(f"the start run failed: see {start_dir}.log")
        start = start_dir / "checkpoint.npz"
    factors = [float(x) for x in args.factors.split(",")]
    modes = [m for m in args.valve_events.split(",") if m]
    if not modes or set(modes) - {"step", "land"}:
        ap.error(f"--valve-events: step and/or land, got {args.valve_events!r}")

    def name(fct, mode):  # today's runs keep their directories
        return f"dt_x{fct:g}" + ("" if mode == "step" else f"_{mode}")

    todo = []
    for mode in modes:
        for fct in factors:
            out = args.out / name(fct, mode)
            if not (out / "metrics.json").is_file():
                case = case_file(args.resolution, fct, args.cycles, args.out / f"{name(fct, mode)}.toml", mode)
                todo.append(((fct, mode), case, out))
    running: list = []
    while todo or running:
        while todo and len(running) < args.jobs:
            fct, case, out = todo.pop(0)
            running.append((fct, run(case, out, start)))
        time.sleep(1.0)
        for item in list(running):
            if item[1].poll() is not None:
                running.remove(item)
                if item[1].returncode != 0:
                    raise SystemExit(f"the run {item[0]} failed: see {args.out}/{name(*item[0])}.log")
    record = {mode: analyse(args.out, factors, mode, name) for mode in modes}
    data = {
        "benchmark": "time-step error of the heartbeat",
        "resolution": args.resolution,
        "machine": _common.machine(),
        "commit": _common.commit(),
        "remarks": args.remark,
        "start": str(start),
        "seconds": time.perf_counter() - t0,
        "valve_events": record,
    }
    stem = f"time_step_{args.resolution}" + {("step",): "", ("land",): "_land"}.get(tuple(modes), "_events")
    _common.write(stem, data, to_markdown(data, factors))


def analyse(out: Path, factors: list[float], mode: str, name) -> dict:
    """The runs of one ``valve_events`` mode and their analysis (order, extrapolated error) per metric."""
    runs = {}
    for fct in factors:
        m = json.loads((out / name(fct, mode) / "metrics.json").read_text())
        st = m["solver"]
        runs[fct] = {
            "dt_active_s": m["provenance"]["config"]["heartbeat"]["dt_active"],
            "steps": m["steps_last_cycle"],
            "seconds_per_beat": sum(m["seconds_per_cycle"]) / len(m["seconds_per_cycle"]),
            "newton_iterations_per_step": m["newton_iterations_per_step_last_cycle"],
            "factorizations": st["factorizations"],
            "solves": st.get("solves"),
            "valve_landings": m.get("valve_landings", 0),
            "metrics": {c: {k: m["metrics"][c][k] for k in METRICS} for c in ("LV", "RV")},
        }
    ref = runs[min(factors)]["metrics"]
    analysis = {}
    for c in ("LV", "RV"):
        for k in METRICS:
            values = {f: runs[f]["metrics"][c][k] for f in factors}
            r = richardson(values)
            ex = r["extrapolated"]
            analysis[f"{c} {k}"] = {
                **r,
                "relative_difference_to_finest": {f: (v - ref[c][k]) / ref[c][k] for f, v in values.items()},
                "relative_error_estimate": None if ex is None else {f: (v - ex) / ex for f, v in values.items()},
            }
    return {"runs": {f"{f:g}": r for f, r in runs.items()}, "analysis": analysis}


def to_markdown(data: dict, factors: list[float]) -> str:
    modes = data.get("valve_events") or {"step": data}  # records before valve_events: one mode, at the top
    lines = [
        f"# Time-step error of the heartbeat ({data['resolution']} calibrated healthy heart, quasi-static)\n",
        f"machine: {data['machine']}; commit {data['commit']}\n",
        *(f"remark: {r}\n" for r in data["remarks"]),
        f"Every run beats once from the same periodic state ({data['start']}); factor 1 = today's steps "
        "(dt_active 5 ms, dt_passive 20 ms). Differences are the time-discretisation error alone. "
        "valve_events 'land': a step across a valve opening or closure is taken again, shorter, until it is at most "
        "dt_active / 8.\n",
    ]
    for i, (mode, rec) in enumerate(modes.items()):
        lines += (([""] if i else []) + [f"## valve_events = {mode}\n"]) if len(modes) > 1 else []
        lines += mode_tables(rec, factors)
    lines.append(f"\nwall time {data['seconds']:.0f} s")
    return "\n".join(lines) + "\n"


def mode_tables(rec: dict, factors: list[float]) -> list[str]:
    """The runs of one valve_events mode and the error of each metric, as markdown lines."""
    lines = [
        "| factor | dt_active ms | steps/beat | landings | s per beat | Newton its/step | factorizations |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in factors:
        r = rec["runs"][f"{f:g}"]
        lines.append(
            f"| {f:g} | {1e3 * r['dt_active_s']:.3g} | {r['steps']} | {r.get('valve_landings', 0)} "
            f"| {r['seconds_per_beat']:.1f} | {r['newton_iterations_per_step']:.2f} | {r['factorizations']} |"
        )
    head = " | ".join(f"x{f:g}" for f in factors)
    lines += [
        "",
        f"| metric | {head} | observed order | rel. error estimate {head} |",
        "|---|" + "---|" * (2 * len(factors) + 1),
    ]
    for name, a in rec["analysis"].items():
        c, k = name.split()
        vals = " | ".join(f"{rec['runs'][f'{f:g}']['metrics'][c][k]:.6g}" for f in factors)
        est = a["relative_error_estimate"]
        errs = " | ".join("-" if est is None else f"{est[f]:+.1e}" for f in factors)
        order = "-" if a["order"] is None else f"{a['order']:.2f}"
        lines.append(f"| {name} | {vals} | {order} | {errs} |")
    return lines


if __name__ == "__main__":
    main()
