"""``heartpatch circulation``: run the 0D-only heart (syspul with elastance ventricles, SPEC 7) and report SPEC 9
metrics of the last cycle: a table on screen; traces.csv, metrics.json and pv_loops.png in ``--out``
(:class:`heartpatch.rundir.RunDirectory`; the traces keep the 0D model's names: ``p_v_l_mmHg``, ``V_v_l_mL``, ...)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer


class ValveChoice(str, Enum):
    diode = "diode"
    smooth = "smooth"


def register(app: typer.Typer) -> None:
    @app.command("circulation")
    def circulation(
        cycles: int = typer.Option(20, "--cycles", min=1, help="Cycles to run (the maximum with --until-periodic)."),
        until_periodic: bool = typer.Option(
            False, "--until-periodic", help="Stop as soon as the cycle-to-cycle change is below --tol (SPEC 7)."
        ),
        dt: float = typer.Option(1.0e-3, "--dt", help="Time step (s); must divide the cycle length T."),
        valve: ValveChoice = typer.Option(ValveChoice.diode, "--valve", help="Valve law: diode or smooth (tanh)."),
        valve_eps: float = typer.Option(1.0e-3, "--valve-eps", help="Smooth valve transition width (kPa)."),
        tol: float = typer.Option(1.0e-3, "--tol", help="Periodicity tolerance (relative)."),
        out: Path = typer.Option(Path("circulation_out"), "--out", help="Output directory."),
    ):
        """Run the closed-loop 0D circulation with 0D elastance ventricles and report LV/RV function."""
        from heartpatch.outdir import check_output_dir

        check_output_dir(out)
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        from heartpatch.circulation import SysPulModel, ValveLaw, integrate
        from heartpatch.rundir import RunDirectory

        console = Console()
        model = SysPulModel(valve=ValveLaw(valve.value, valve_eps), ventricles="elastance")
        with Progress(
            TextColumn("[bold]0D circulation[/bold] cycle {task.completed:.0f}/{task.total:.0f}"),
            BarColumn(),
            TextColumn("{task.fields[err]}"),
            TimeElapsedColumn(),
            console=console,
            transient=True,
        ) as progress:
            task = progress.add_task("cycles", total=cycles, err="")

            def on_cycle(k: int, err: float) -> None:
                progress.update(task, completed=k, err=f"periodicity error {err:.2e}")

            result = integrate(
                model,
                model.initial_state(),
                0.0,
                dt,
                n_cycles=cycles,
                until_periodic=until_periodic,
                tol=tol,
                on_cycle=on_cycle,
            )

        metrics = result.ventricle_metrics()
        _print_table(console, result, metrics)
        rd = RunDirectory(out)
        rd.path.mkdir(parents=True, exist_ok=True)
        rd.write_traces(traces(result))
        rd.write_metrics(metrics_record(result, metrics, dt=dt, valve=model.valve))
        p, V = result.pressures(), result.volumes()
        loops = {"p_LV": p["p_v_l"], "V_LV": V["V_v_l"], "p_RV": p["p_v_r"], "V_RV": V["V_v_r"]}
        rd.write_pv_loops(loops, result.cycle_slice(-1), title=f"0D heart, cycle {result.n_cycles}")
        console.print(f"wrote {rd.traces}, {rd.metrics}, {rd.pv_loops}")


def _print_table(console, result, metrics: dict) -> None:
    from rich.table import Table

    table = Table(title=f"0D heart, last cycle (cycle {result.n_cycles})")
    table.add_column("metric")
    table.add_column("LV", justify="right")
    table.add_column("RV", justify="right")
    lv, rv = metrics["LV"], metrics["RV"]
    table.add_row("EDV (mL)", f"{lv.edv_ml:.2f}", f"{rv.edv_ml:.2f}")
    table.add_row("ESV (mL)", f"{lv.esv_ml:.2f}", f"{rv.esv_ml:.2f}")
    table.add_row("SV (mL)", f"{lv.sv_ml:.2f}", f"{rv.sv_ml:.2f}")
    table.add_row("EF (%)", f"{100 * lv.ef:.1f}", f"{100 * rv.ef:.1f}")
    table.add_row("stroke work (J)", f"{lv.sw_j:.4f}", f"{rv.sw_j:.4f}")
    table.add_row("peak pressure (mmHg)", f"{lv.p_peak_mmhg:.1f}", f"{rv.p_peak_mmhg:.1f}")
    console.print(table)
    err = result.periodicity_errors[-1]
    if result.periodic:
        console.print(f"periodic after {result.n_cycles} cycles (error {err:.2e} < tol {result.tol:g})")
    else:
        console.print(
            f"[yellow]not periodic after {result.n_cycles} cycles (error {err:.2e} >= tol {result.tol:g})[/yellow]"
        )


def traces(result) -> dict:
    """Every trace of the 0D run in solver units (keys as the model names them: ``p_v_l``, ``V_v_l``, ``q_av``, ...)."""
    return {"t": result.t, **result.pressures(), **result.volumes(), **result.flows()}


def metrics_record(result, metrics: dict, dt: float, valve) -> dict:
    """The ``metrics.json`` of the 0D run: periodicity, time step, valve law, SPEC 9 metrics, parameters."""
    return {
        "cycles": result.n_cycles,
        "periodic": result.periodic,
        "periodicity_tol": result.tol,
        "periodicity_error": float(result.periodicity_errors[-1]),
        "periodicity_errors": [float(e) for e in result.periodicity_errors],
        "dt_s": dt,
        "valve_law": {"kind": valve.kind, "eps_kPa": valve.eps},
        "LV": metrics["LV"].as_dict(),
        "RV": metrics["RV"].as_dict(),
        "parameters": result.model.params.as_dict(),
    }
