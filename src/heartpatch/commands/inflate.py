"""``heartpatch inflate``: quasi-static passive inflation of the heart (pressure- or volume-driven)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def inflate(
        case: Path = typer.Argument(None, help="Case TOML file (optional: the built-in default heart otherwise)."),
        lv_pressure: float = typer.Option(None, "--lv-pressure", help="Final LV endocardial pressure, mmHg."),
        rv_pressure: float = typer.Option(None, "--rv-pressure", help="Final RV endocardial pressure, mmHg."),
        lv_volume: float = typer.Option(None, "--lv-volume", help="Final LV cavity volume, mL (pressure solved)."),
        rv_volume: float = typer.Option(None, "--rv-volume", help="Final RV cavity volume, mL (pressure solved)."),
        steps: int = typer.Option(None, "--steps", help="Load increments (default 10)."),
        out: Path = typer.Option(Path("inflation_out"), "--out", help="Output directory."),
        resolution: str = typer.Option(None, "--resolution", help="coarse | default | fine (overrides the case)."),
        degree: int = typer.Option(None, "--degree", help="Displacement degree 1 or 2 (overrides the case)."),
    ):
        """Inflate the ventricles quasi-statically; write the pressure-volume curves and deformed fields.

        With pressures, each endocardial follower pressure is ramped to its final value. With volumes, the
        cavity volumes are ramped and the pressures solved as Lagrange multipliers. Outputs in --out:
        pv.csv, pv.png, summary.json and displacement/lambda_f fields for ParaView (.bp, ADIOS2 VTX reader).
        """
        from heartpatch.config import CaseConfig, load_case, with_overrides
        from heartpatch.outdir import check_output_dir

        cfg = load_case(case) if case is not None else CaseConfig()
        cfg = with_overrides(
            cfg,
            {
                "geometry.resolution": resolution,
                "numerics.degree": degree,
                "inflation.lv_pressure_mmHg": lv_pressure,
                "inflation.rv_pressure_mmHg": rv_pressure,
                "inflation.lv_volume_mL": lv_volume,
                "inflation.rv_volume_mL": rv_volume,
                "inflation.steps": steps,
            },
            "inflate options",
        )
        from heartpatch.run import run_inflation
        from heartpatch.validation import validate_case

        validate_case(cfg, "inflate")  # every input (one kind of target, the tags it needs), before any mesh
        check_output_dir(out)  # then the output

        run_inflation(cfg, out)
