"""``heartpatch report``: rebuild a study's report from its finished results, without recomputing."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def report(
        out: Path = typer.Argument(..., metavar="DIR", help="A results directory of `heartpatch study`."),
        mesh_uncertainty: Path | None = typer.Option(
            None,
            "--mesh-uncertainty",
            metavar="FILE",
            help="A mesh-uncertainty table (JSON; default DIR/mesh_uncertainty.json if present). Without one the "
            "report says 'mesh error not estimated' and the uncertainties are the periodicity part alone.",
        ),
    ):
        """Rebuild DIR/report.html, metrics.csv, findings.json and figures/ from the finished variants.

        Nothing is recomputed: missing or failed variants show as such. Works on a study that is still running.
        Each finding is reported as holds / does not hold / not resolved against the numerical uncertainty of the
        values it compares, with the difference it rests on.
        """
        from rich.console import Console

        from heartpatch.outdir import check_output_dir

        check_output_dir(out, "DIR")
        from heartpatch.report import rebuild_and_summarise

        if mesh_uncertainty is not None and not mesh_uncertainty.is_file():
            from heartpatch.errors import ConfigError

            raise ConfigError(f"--mesh-uncertainty: no such file {mesh_uncertainty}")
        rebuild_and_summarise(out, Console(stderr=True), mesh_uncertainty)
