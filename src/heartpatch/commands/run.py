"""``heartpatch run``: one coupled 3D-0D case from a TOML file."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def run(
        case: Path = typer.Argument(
            ..., help="Case TOML file (geometry, material, activation, circulation, numerics)."
        ),
        out: Path = typer.Option(Path("run_out"), "--out", help="Output directory."),
        restart: Path = typer.Option(None, "--restart", help="Start from a checkpoint.npz of an earlier run."),
        cycles: int = typer.Option(None, "--cycles", help="Override heartbeat.max_cycles."),
        resolution: str = typer.Option(None, "--resolution", help="coarse | default | fine (overrides the case)."),
    ):
        """Beat the heart of CASE against the closed-loop circulation until periodic; report the last cycle.

        Writes metrics.json (EDV, ESV, SV, EF, stroke work, peak pressure per ventricle), traces.csv,
        pv_loops.png, 3D fields for ParaView (fields/*.bp) and checkpoint.npz for restarts.
        """
        from heartpatch.config import load_case, with_overrides
        from heartpatch.outdir import check_output_dir
        from heartpatch.run import run_case

        cfg = load_case(case)
        cfg = with_overrides(
            cfg,
            {
                "heartbeat.max_cycles": cycles,
                "heartbeat.min_cycles": None if cycles is None else min(cfg.heartbeat.min_cycles, cycles),
                "geometry.resolution": resolution,
            },
            "run options",
        )
        from heartpatch.validation import validate_case

        validate_case(cfg, "run", restart=restart)  # every input, before any mesh is built
        check_output_dir(out)  # then the output
        run_case(cfg, out, restart=restart)
