"""``heartpatch show``: pictures of a case's heart before spending compute (regions, patch, fibers)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def show(
        case: Path = typer.Argument(None, help="Case TOML file (optional: the built-in default heart otherwise)."),
        out: Path = typer.Option(Path("show_out"), "--out", help="Output directory."),
        resolution: str = typer.Option(None, "--resolution", help="coarse | default | fine (overrides the case)."),
    ):
        """Render the case's geometry, infarct / border zone / patch regions and fiber field (offscreen PNG).

        Writes regions.png, patch.png (with a patch), fibers.png, and tissue.vtu / tissue.xdmf for ParaView.
        """
        from rich.console import Console

        from heartpatch.config import CaseConfig, load_case, with_overrides
        from heartpatch.heart import build_anatomy
        from heartpatch.outdir import check_output_dir
        from heartpatch.render import render_tissue
        from heartpatch.tissue import build_tissue

        cfg = load_case(case) if case is not None else CaseConfig()
        # nodal fibers for the glyphs
        cfg = with_overrides(cfg, {"geometry.resolution": resolution, "fibers.space": "P1"}, "show options")
        check_output_dir(out)
        console = Console(stderr=True)
        with console.status("building the anatomy"):
            geo, ms, tissue = build_anatomy(cfg)
            if tissue is None:
                tissue = build_tissue(geo, ms, None, None)
        with console.status("rendering"):
            paths = render_tissue(geo, tissue, ms, out)
        for p in paths:
            console.print(f"wrote {p}")
