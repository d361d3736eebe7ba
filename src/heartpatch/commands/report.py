"""``heartpatch report``: rebuild a study's report from its finished results, without recomputing."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def report(
        out: Path = typer.Argument(..., metavar="DIR", help="A results directory of `heartpatch study`."),
    ):
        """Rebuild DIR/report.html, metrics.csv, findings.json and figures/ from the finished variants.

        Nothing is recomputed: missing or failed variants show as such. Works on a study that is still running.
        """
        from rich.console import Console

        from heartpatch.outdir import check_output_dir

        check_output_dir(out, "DIR")
        from heartpatch.report import rebuild_and_summarise

        rebuild_and_summarise(out, Console(stderr=True))
