"""``heartpatch calibrate``: calibration of the healthy heart (SPEC 8).

``heartpatch calibrate passive``     Klotz fit of the passive multipliers (linear_scale, rv_scale, exponential_scale)
``heartpatch calibrate activation``  alpha_LV(t), alpha_RV(t) reproducing target pressure and volume traces
``heartpatch calibrate paper``       the healthy heart calibrated to the paper's healthy heart (Table 3): the passive
                                    fit, a systolic twitch and the circulation, through coupled 3D beats
"""

from __future__ import annotations

from pathlib import Path

import typer


def _case(case: Path | None, resolution: str | None, degree: int | None, material: Path | None = None):
    """The case of CASE (or the built-in default heart) with the command-line overrides applied."""
    from heartpatch.calibration import read_material_snippet
    from heartpatch.config import CaseConfig, load_case, with_overrides

    cfg = load_case(case) if case is not None else CaseConfig()
    overrides = {"geometry.resolution": resolution, "numerics.degree": degree}
    if material is not None:
        overrides.update({f"material.{k}": v for k, v in read_material_snippet(material).items()})
    return with_overrides(cfg, overrides, "calibrate options")


def _command(name: str, case: Path | None, options: dict) -> str:
    """The command line that reproduces a run (for the provenance record)."""
    parts = ["heartpatch", "calibrate", name] + ([str(case)] if case is not None else [])
    for flag, value in options.items():
        if value is None or value is False:
            continue
        parts.append(flag if value is True else f"{flag} {value}")
    return " ".join(parts)


def register(app: typer.Typer) -> None:
    calibrate = typer.Typer(
        name="calibrate",
        help="Calibrate the healthy heart (SPEC 8): passive Klotz fit, then the activation inverse.",
        no_args_is_help=True,
    )

    @calibrate.command("passive")
    def passive(
        case: Path = typer.Argument(None, help="Case TOML file (optional: the built-in default heart otherwise)."),
        lv_edv: float = typer.Option(200.0, "--lv-edv", help="LV end-diastolic volume, mL (dilated post-MI LV)."),
        lv_edp: float = typer.Option(12.0, "--lv-edp", help="LV end-diastolic pressure, mmHg."),
        rv_edv: float = typer.Option(160.0, "--rv-edv", help="RV end-diastolic volume, mL (normal adult RV)."),
        rv_edp: float = typer.Option(5.0, "--rv-edp", help="RV end-diastolic pressure, mmHg."),
        out: Path = typer.Option(Path("calibration_passive"), "--out", help="Output directory."),
        resolution: str = typer.Option(None, "--resolution", help="coarse | default | fine (overrides the case)."),
        degree: int = typer.Option(None, "--degree", help="Displacement degree 1 or 2 (overrides the case)."),
        max_evaluations: int = typer.Option(10, "--max-evaluations", help="Budget of LV curve evaluations."),
        xtol: float = typer.Option(2e-3, "--xtol", help="Convergence: step in ln(exponential_scale) below this."),
    ):
        """Fit the passive stiffness to the Klotz EDPVR by quasi-static BiV inflation (SPEC 8).

        Unknowns: material.linear_scale (LV, all b_ab and a), material.rv_scale (RV free wall, the same) and
        material.exponential_scale (b1, b2, both ventricles). Both ventricles pass exactly through their ED
        points; the exponential multiplier fits the LV curve below ED to the Klotz EDPVR through the LV ED point.
        The case's material section is the starting point. Writes in --out: material.toml (the material
        table to merge into a case),
        passive.json (targets, residuals, provenance), klotz_fit.csv and klotz_fit.png.
        """
        from heartpatch.calibration import EDPoint, PassiveFitOptions, PassiveTargets, run_passive_calibration
        from heartpatch.outdir import check_output_dir

        cfg = _case(case, resolution, degree)
        targets = PassiveTargets.klotz(EDPoint(lv_edv, lv_edp), EDPoint(rv_edv, rv_edp))
        check_output_dir(out)
        options = PassiveFitOptions(max_evaluations=max_evaluations, xtol=xtol)
        cmd = _command(
            "passive",
            case,
            {
                "--lv-edv": lv_edv,
                "--lv-edp": lv_edp,
                "--rv-edv": rv_edv,
                "--rv-edp": rv_edp,
                "--resolution": resolution,
                "--degree": degree,
                "--out": out,
            },
        )
        run_passive_calibration(cfg, targets, out, options, command=cmd)

    @calibrate.command("activation")
    def activation(
        case: Path = typer.Argument(None, help="Case TOML file (optional: the built-in default heart otherwise)."),
        material: Path = typer.Option(
            None, "--material", help="TOML file with a material table, e.g. material.toml of 'calibrate passive'."
        ),
        targets: Path = typer.Option(
            None,
            "--targets",
            help="Target traces CSV: t, p_LV, V_LV, p_RV, V_RV (s, mmHg, mL). Default: the 0D-only heart at its "
            "periodic state, volume-shifted to the 3D heart.",
        ),
        dt: float = typer.Option(
            None, "--dt", help="Sample step of the default 0D targets, s (default heartbeat.dt_active)."
        ),
        out: Path = typer.Option(Path("calibration_activation"), "--out", help="Output directory."),
        resolution: str = typer.Option(None, "--resolution", help="coarse | default | fine (overrides the case)."),
        degree: int = typer.Option(None, "--degree", help="Displacement degree 1 or 2 (overrides the case)."),
        check: bool = typer.Option(
            False,
            "--check/--no-check",
            help="Run one coupled cycle with the table and record how well it reproduces "
            "the targets (0D targets only).",
        ),
    ):
        """Find alpha_LV(t), alpha_RV(t) so that the 3D heart reproduces target pressure and volume traces.

        At every sample the target pressures are prescribed and the activations are the Lagrange multipliers of
        the target volumes; where an activation would be negative it is clamped at 0 and the volume mismatch is
        recorded. Writes in --out: activation.csv (the table for the case key activation.table), activation.json,
        activation.png, targets.csv, inverse.csv and, for the default 0D targets, initial_state.npz (restart
        checkpoint on the calibrated cycle) and healthy.toml (a case using all of it).
        """
        from heartpatch.calibration import run_activation_calibration
        from heartpatch.outdir import check_output_dir

        cfg = _case(case, resolution, degree, material)
        check_output_dir(out)
        cmd = _command(
            "activation",
            case,
            {
                "--material": material,
                "--targets": targets,
                "--dt": dt,
                "--resolution": resolution,
                "--degree": degree,
                "--out": out,
                "--check": check,
            },
        )
        run_activation_calibration(cfg, out, targets_csv=targets, dt=dt, check=check, command=cmd)

    @calibrate.command("paper")
    def paper(
        case: Path = typer.Argument(None, help="Case TOML file (optional: the built-in default heart otherwise)."),
        resolution: str = typer.Option(None, "--resolution", help="coarse | default | fine (overrides the case)."),
        degree: int = typer.Option(None, "--degree", help="Displacement degree 1 or 2 (overrides the case)."),
        passive: Path = typer.Option(
            None, "--passive", help="Directory of an earlier 'calibrate passive' (passive.json) to reuse."
        ),
        max_runs: int = typer.Option(6, "--max-runs", help="Budget of coupled 3D periodic beats."),
        max_cycles: int = typer.Option(8, "--max-cycles", help="Cycle budget of each 3D beat (until periodic)."),
        warm: bool = typer.Option(
            False,
            "--warm/--no-warm",
            help="Start each design after the first from the previous periodic state (at the new blood volume) "
            "instead of from rest with the PV prefit.",
        ),
        out: Path = typer.Option(Path("calibration_paper"), "--out", help="Output directory."),
        store: bool = typer.Option(
            False, "--store/--no-store", help="Also store the result as the packaged default of this resolution."
        ),
    ):
        """Calibrate the healthy heart to the paper's healthy heart (Table 3: LV SV 66.82 mL, EF 0.3119, peak
        126.2 mmHg, SW 0.8948 J; RV peak 25-35 mmHg) over a periodic coupled beat (SPEC 8).

        The passive Klotz fit goes through the paper's EDV (SV / EF) at 12 mmHg; alpha(t) is a systolic twitch,
        exactly zero from its end to the next onset; the peaks of alpha, the systemic arterial resistance
        and compliance, the pulmonary arterial resistance and the blood volume are solved on a 0D surrogate of the 3D ventricles, corrected by coupled 3D
        beats until the 3D metrics meet the targets (SV, peak, SW within 3 %, EF within 0.01). Writes in --out:
        calibration.json (method, targets, achieved metrics and errors, alpha during filling, history),
        activation.csv, material.toml, healthy.toml, passive/ and design_<k>/ (every 3D beat).
        """
        from heartpatch.calibration import run_paper_calibration, store_paper_calibration
        from heartpatch.outdir import check_output_dir

        cfg = _case(case, resolution, degree)
        check_output_dir(out)
        cmd = _command(
            "paper",
            case,
            {
                "--resolution": resolution,
                "--degree": degree,
                "--passive": passive,
                "--max-runs": max_runs,
                "--max-cycles": max_cycles,
                "--warm": warm,
                "--out": out,
                "--store": store,
            },
        )
        run_paper_calibration(cfg, out, passive, max_runs=max_runs, max_cycles=max_cycles, warm=warm, command=cmd)
        if store:
            from mpi4py import MPI

            if MPI.COMM_WORLD.rank == 0:  # one copy (the files exist on every rank's return)
                dest = store_paper_calibration(out)
                typer.echo(f"stored as the default calibration of resolution '{cfg.geometry.resolution}': {dest}")
            MPI.COMM_WORLD.Barrier()

    app.add_typer(calibrate, name="calibrate")
