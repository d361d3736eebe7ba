"""Shared helpers of the benchmark scripts: run a worker under mpiexec, record the machine state, write results."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def commit() -> str:
    """The git commit of the code measured (``+dirty`` if the work tree differs), or "unknown"."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "src"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def machine() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (None, None, None)
    return {
        "host": platform.node(),
        "cpus": os.cpu_count(),
        "load_average_1_5_15min": load,
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def calibrated_healthy(resolution: str) -> Path:
    """The stored calibrated healthy case of the ``resolution`` mesh (``healthy.toml``); a mesh without one takes
    another resolution's, with the warning the paper study gives (``calibration.store.resolution_file``)."""
    from heartpatch.calibration import default_calibration_dir
    from heartpatch.calibration.store import resolution_file

    return resolution_file(default_calibration_dir("{resolution}") / "healthy.toml", resolution, "benchmark")


def run_worker(script: str, ranks: int, args: list[str], out: Path) -> dict:
    """Run ``script --worker ... --json out`` on ``ranks`` MPI ranks and return its JSON."""
    mpiexec = str(Path(sys.executable).with_name("mpiexec"))
    cmd = [sys.executable, script, "--worker", "--json", str(out), *args]
    if ranks > 1:
        cmd = [mpiexec, "-n", str(ranks), *cmd]
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env)
    data = json.loads(out.read_text())
    data["wall_seconds_total"] = time.perf_counter() - t0
    data["commit"] = commit()
    data["date"] = time.strftime("%Y-%m-%d %H:%M:%S")
    return data


def write(name: str, data: dict, markdown: str) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n")
    (RESULTS / f"{name}.md").write_text(markdown)
    print(markdown)
