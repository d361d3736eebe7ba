"""``heartpatch study``: run a study (the paper's 22 variants, or any study TOML) and build its report."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def study(
        name_or_toml: str = typer.Argument(
            ..., metavar="NAME_OR_TOML", help="A built-in study ('paper') or a study TOML file."
        ),
        out: Path = typer.Option(..., "--out", help="Results directory (re-running it recomputes only what changed)."),
        preset: str = typer.Option(None, "--preset", help="A preset of the study file, e.g. 'quick' (coarse heart)."),
        jobs: int = typer.Option(2, "--jobs", help="Variants run at a time (independent processes)."),
        ranks_per_job: int = typer.Option(1, "--ranks-per-job", help="MPI ranks of each variant (mpiexec)."),
        scheduler: str = typer.Option(
            None,
            "--scheduler",
            help="Dask scheduler address (tcp://host:8786), or 'slurm' for the study's "
            "[cluster] section (dask-jobqueue).",
        ),
        only: list[str] = typer.Option(None, "--only", help="Run only these variants (repeat, or comma-separate)."),
        report: bool = typer.Option(True, "--report/--no-report", help="Build the report when done."),
    ):
        """Run every variant of a study as an independent process, then write its report.

        Each finished variant lands atomically in OUT/variants/<name>/ and is cached by the hash of its resolved
        case and the package version: a re-run, or a run resumed after a crash or Ctrl-C, recomputes only what
        is missing or changed (an unfinished variant resumes from its checkpoint). Ctrl-C or SIGTERM stop the
        running variants at their next step and print the command that resumes; a killed runner's workers stop on
        their own; a second study on the same OUT leaves the variants the first one holds to it. A failed variant
        is marked in the table with its message while the others carry on; the exit code is 1 if any failed. The report
        (OUT/report.html, metrics.csv, figures/) checks the paper's findings; `heartpatch report OUT` rebuilds it.
        """
        import shlex

        from rich.console import Console

        from heartpatch.outdir import check_output_dir

        check_output_dir(out)  # first: loading the study modules and checking every variant take seconds
        from heartpatch.report import rebuild_and_summarise
        from heartpatch.study import StudyFailedError, load_study, run_study, validate_variants

        console = Console(stderr=True)
        names = [n.strip() for item in (only or []) for n in item.split(",") if n.strip()]
        # the command that resumes this one (printed on Ctrl-C / SIGTERM)
        again = ["heartpatch", "study", name_or_toml, "--out", str(out)] + (["--preset", preset] if preset else [])
        again += ["--jobs", str(jobs)] + (["--ranks-per-job", str(ranks_per_job)] if ranks_per_job != 1 else [])
        again += (["--scheduler", scheduler] if scheduler else []) + (["--only", ",".join(names)] if names else [])
        again += [] if report else ["--no-report"]
        s = load_study(name_or_toml, preset=preset)
        # unknown --only names fail here, and every case is checked as `heartpatch run` would, before anything runs
        validate_variants(s.select(names))
        console.print(
            f"study [bold]{s.name}[/]"
            + (f", preset {preset}" if preset else "")
            + f": {len(names) or len(s.variants)} of {len(s.variants)} variants -> {out}"
        )
        states = run_study(
            s,
            out,
            jobs=jobs,
            ranks_per_job=ranks_per_job,
            scheduler=scheduler,
            only=names or None,
            console=console,
            command=shlex.join(again),
        )
        if report:
            rebuild_and_summarise(out, console)
        failed = [n for n, v in states.items() if v.state == "failed"]
        if failed:
            raise StudyFailedError(
                f"{len(failed)} of {len(states)} variants failed: {', '.join(failed)} (messages in the report and in "
                f"{out}/variants/<name>.failed.json; logs in {out}/variants/<name>.tmp-*/run.log)"
            )
