"""The study report page: tables, figures and the paper's findings in ``report.html`` (SPEC 9, 10).

:func:`build_report` reads a study results directory (``study.json`` and the finished ``variants/<name>/``) and
writes, without recomputing anything,

``metrics.csv``        one row per variant: LV and RV EDV, ESV, SV, EF, SW, peak pressure, the LV fractional
                       recoveries FR = (X - X_f) / (X_h - X_f) of each of them against the variant's reference f
                       and the healthy case h, each with its numerical uncertainty ``u_*``
                       (:mod:`heartpatch.report.uncertainty`), the paper's Table 3 values and their FR (exact),
                       cycles, periodicity, wall time, or the failure message;
``findings.json``      the paper's findings checked on this study (holds / does not hold / not resolved, with the
                       difference each verdict rests on and its uncertainty) and on the paper's own table;
``figures/``           LV/RV PV loops by group, metrics and FR against the patch activation, fiber stretch
                       lambda_f at t = 0.2 T of selected variants (pyvista, off screen);
``report.html``        all of it with the study configuration and provenance.
"""

from __future__ import annotations

import datetime as _dt
import html
from pathlib import Path

import numpy as np

import heartpatch
from heartpatch.output import atomic_write_json, atomic_write_text
from heartpatch.report.figures import (
    plot_metrics_vs_activation,
    plot_pv_groups,
    plot_recovery_vs_activation,
    render_fiber_stretch,
)
from heartpatch.report.findings import (
    FR_METRICS,
    METRICS,
    PUMP_METRICS,
    Finding,
    check_findings,
    fmt,
    margin_text,
    metrics_rows,
    model_values,
    paper_values,
    study_fr_uncertainties,
    write_csv,
)
from heartpatch.report.results import VariantResult, collect_results
from heartpatch.report.uncertainty import (
    MESH_NOT_ESTIMATED,
    MeshUncertainty,
    study_mesh_uncertainty,
    model_uncertainties,
    periodicity_method,
)
from heartpatch.study.spec import Study
from heartpatch.study.store import read_run_json, read_study_json

_CSS = """
body { font-family: -apple-system, Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1300px; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 3px 7px; text-align: right; vertical-align: top; }
th { background: #f0f0f0; } td.l, th.l { text-align: left; }
tr.failed td { background: #fde2e2; } tr.missing td, tr.outdated td { background: #f7f7f7; color: #888; }
.holds { color: #1e7d32; font-weight: bold; } .nothold { color: #b71c1c; font-weight: bold; }
.unres { color: #a15c00; font-weight: bold; }
.na { color: #888; } img { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; }
pre { background: #f7f7f7; padding: 1em; overflow-x: auto; font-size: 0.8em; } .small { font-size: 0.8em; color: #555; }
"""


def _e(x) -> str:
    return html.escape(str(x))


def page_start(kind: str, spec) -> str:
    """The start of a report page for ``spec`` (a study or a design: its name, title, source and preset): the
    head with the style, the heading and the first paragraph up to its first line break, "Study <b>name</b>
    (source), preset ...; heartpatch version; report built <now>.<br>"; the caller continues the paragraph."""
    return (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{_e(spec.name)} {kind.lower()}</title>"
        f"<style>{_CSS}</style></head><body>\n"
        f"<h1>{_e(spec.title or spec.name)}</h1>\n"
        f"<p>{kind} <b>{_e(spec.name)}</b> ({_e(spec.source)})"
        + (f", preset <b>{_e(spec.preset)}</b>" if spec.preset else "")
        + f"; heartpatch {_e(heartpatch.__version__)}; report built "
        f"{_dt.datetime.now().isoformat(timespec='seconds')}.<br>"
    )


_CLASS = {"holds": "holds", "does not hold": "nothold", "not resolved": "unres", "not checked": "na"}


def _verdict(f: Finding | None) -> str:
    if f is None:
        return '<span class="na">-</span>'
    margin = margin_text(f)
    margin = f"<br>rests on {_e(margin)}" if margin else ""
    return f'<span class="{_CLASS[f.verdict]}">{f.verdict}</span>{margin}<br><span class="small">{_e(f.detail)}</span>'


def _pm(metric: str, x, u, digits=None) -> str:
    """A table cell's value with its uncertainty below it (± ? when unknown)."""
    if x is None:
        return "-"
    v = fmt(metric, x, False) if digits is None else f"{x:.{digits}f}"
    us = "± ?" if u is None else f"± {u:.2g}"
    return f'{v}<br><span class="small">{us}</span>'


def _img(path: Path | None, out: Path, caption: str = "") -> str:
    if path is None:
        return ""
    rel = path.relative_to(out).as_posix()
    return f'<figure><img src="{_e(rel)}" alt="{_e(caption)}"><figcaption class="small">{_e(caption)}</figcaption></figure>'


def _metrics_table(rows: list[dict]) -> str:
    head = [
        "variant",
        "group",
        "state",
        "EDV",
        "ESV",
        "SV",
        "EF",
        "SW",
        "peak p",
        "FR SV",
        "FR SW",
        "FR EF",
        "FR peak",
        "paper SV",
        "paper SW",
        "paper EF",
        "paper peak",
        "paper FR SV",
        "paper FR SW",
    ]
    units = ["", "", "", "mL", "mL", "mL", "", "J", "mmHg", "", "", "", "", "mL", "J", "", "mmHg", "", ""]
    h = "".join(
        f'<th class="{"l" if i < 3 else ""}">{_e(c)}{"<br>[" + u + "]" if u else ""}</th>'
        for i, (c, u) in enumerate(zip(head, units, strict=True))
    )
    body = []
    for r in rows:
        cells = [
            f'<td class="l">{_e(r["label"])}</td>',
            f'<td class="l">{_e(r["group"])}</td>',
            f'<td class="l">{_e(r["state"])}</td>',
        ]
        if r["state"] != "done":
            cells.append(f'<td class="l" colspan="10">{_e(r["message"])}</td>')
        else:
            cells += [f"<td>{_pm(k, r[f'lv_{k}'], r[f'u_lv_{k}'])}</td>" for k in METRICS]
            cells += [f"<td>{_pm(k, r[f'fr_{k}'], r[f'u_fr_{k}'], 3)}</td>" for k in FR_METRICS]
        cells += [f"<td>{fmt(k, r[f'paper_{k}'], False)}</td>" for k in FR_METRICS]
        cells += [
            "<td>-</td>" if r[f"paper_fr_{k}"] is None else f"<td>{r[f'paper_fr_{k}']:.3f}</td>"
            for k in ("sv_ml", "sw_j")
        ]
        body.append(f'<tr class="{_e(r["state"])}">{"".join(cells)}</tr>')
    return f"<table><tr>{h}</tr>{''.join(body)}</table>"


def _rv_table(rows: list[dict]) -> str:
    h = "".join(
        f"<th>{c}</th>" for c in ("variant", "EDV [mL]", "ESV [mL]", "SV [mL]", "EF", "SW [J]", "peak p [mmHg]")
    )
    body = "".join(
        f'<tr><td class="l">{_e(r["label"])}</td>'
        + "".join(f"<td>{_pm(k, r[f'rv_{k}'], r[f'u_rv_{k}'])}</td>" for k in METRICS)
        + "</tr>"
        for r in rows
        if r["state"] == "done"
    )
    return f"<table><tr>{h}</tr>{body}</table>"


def _mesh_table(rows: list[dict], mesh: MeshUncertainty | None) -> str:
    """The mesh part of each finished variant's LV SV and SW and of their FRs, as the table gives them: how far
    this heart's answers are from the mesh-converged ones; empty without a table."""
    if mesh is None:
        return ""
    keys = ("sv_ml", "sw_j")
    h = "".join(f"<th>{c}</th>" for c in ("variant", "SV [mL]", "SW [J]", "FR(SV)", "FR(SW)"))
    body = []
    for r in rows:
        if r["state"] != "done":
            continue
        n = r["variant"]
        cells = [fmt(k, mesh.get(n, "LV", k), unit=False) for k in keys]
        cells += ["-" if (u := mesh.get_fr(n, k)) is None else f"{u:.3f}" for k in keys]
        body.append(
            f'<tr><td class="l">{_e(r["label"])}</td>'
            + "".join(f"<td>{c if c == '-' else '± ' + c}</td>" for c in cells)
            + "</tr>"
        )
    return (
        "<h3>Mesh error of this heart</h3><p class='small'>The mesh part of each uncertainty above: "
        f"{_e(mesh.source)}. '-': not measured (an FR without one propagates its metrics' mesh parts).</p>"
        f"<table><tr>{h}</tr>{''.join(body)}</table>"
    )


def _provenance_table(study: Study, results: dict[str, VariantResult]) -> str:
    head = (
        "variant",
        "hash",
        "mesh hash",
        "dofs",
        "P",
        "quad.",
        "dt active/passive [s]",
        "Newton rtol / max it.",
        "linear solver",
        "MPI ranks",
        "cycles",
        "periodicity error",
        "s / cycle",
        "wall time [s]",
        "version",
    )
    body = []
    for n, r in results.items():
        c = r.variant.config
        num, hb = c["numerics"], c["heartbeat"]
        s, rec = r.summary or {}, r.record or {}
        prov = s.get("provenance", {})
        spc = s.get("seconds_per_cycle") or []
        err = (s.get("periodicity_errors") or [None])[-1]
        cells = [
            r.variant.label,
            r.variant.hash,
            prov.get("mesh_hash") or "-",
            s.get("dofs", "-"),
            num["degree"],
            num["quadrature_degree"],
            f"{hb['dt_active']:g} / {hb['dt_passive']:g}",
            f"{num['rtol']:g} / {num['max_iterations']}",
            num["linear_solver"],
            prov.get("mpi_size", "-"),
            s.get("cycles", "-"),
            "-" if err is None else f"{err:.2e}",
            f"{np.mean(spc):.1f}" if spc else "-",
            "-" if rec.get("wall_seconds") is None else f"{rec['wall_seconds']:.0f}",
            prov.get("heartpatch_version", "-"),
        ]
        body.append(
            "<tr>"
            + "".join(f'<td class="{"l" if i in (0, 1, 2) else ""}">{_e(x)}</td>' for i, x in enumerate(cells))
            + "</tr>"
        )
    return "<table><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>" + "".join(body) + "</table>"


def _findings_table(model: list[Finding], paper: list[Finding] | None) -> str:
    rows = []
    for i, f in enumerate(model):
        p = paper[i] if paper else None
        rows.append(
            f'<tr><td class="l">{_e(f.statement)}</td><td class="l">{_verdict(f)}</td>'
            f'<td class="l">{_verdict(p)}</td></tr>'
        )
    return (
        '<table><tr><th class="l">finding (SPEC 10)</th><th class="l">this study</th>'
        '<th class="l">paper, Table 3 (same check)</th></tr>' + "".join(rows) + "</table>"
    )


LABELS_FR = {"sv_ml": "SV", "sw_j": "SW"}

UNCERTAINTY_NOTE = (
    "Each value carries a numerical uncertainty u: the change of the metric over the last cycle, "
    "|m(last cycle) - m(previous cycle)|, which is what the periodicity tolerance lets through (unknown, '± ?', "
    "for a run with a single cycle), plus the mesh error where a mesh-convergence table gives it. FR uncertainties "
    "are propagated to first order from those of the patch, fibrotic and healthy values; where the table measures "
    "an FR's mesh error on the FR itself, or that of a difference between two variants on the difference itself, "
    "that is its mesh part instead. Two uncertainties are "
    "added (not in quadrature): they are deterministic errors of unknown sign, so only the sum bounds the error "
    "of a difference. A finding holds when every difference it rests on goes the predicted way by more than its "
    "uncertainty, does not hold when one goes the other way by more than its uncertainty, and is not resolved "
    "when one is within it (or its uncertainty is unknown); 'rests on' names the deciding difference. The "
    "paper's Table 3 has no uncertainties and is taken as exact."
)


def study_findings(
    study: Study, results: dict[str, VariantResult], mesh: MeshUncertainty | None
) -> tuple[list[Finding], list[Finding] | None]:
    """The findings on this study's values with their uncertainties, and on the paper's table (exact)."""
    paper = paper_values(study)
    findings = check_findings(
        study,
        model_values(results),
        model_uncertainties(results, mesh, "LV"),
        study_fr_uncertainties(study, results, mesh),
        mesh,
        model_uncertainties(results, None, "LV"),  # the periodicity parts, for differences of measured mesh error
    )
    return findings, (check_findings(study, paper) if paper else None)


def build_report(out: str | Path, mesh_file: str | Path | None = None) -> Path:
    """Rebuild ``metrics.csv``, ``findings.json``, ``figures/`` and ``report.html`` of a study directory.

    Reads only what the runner wrote (``study.json``, ``variants/<name>/``); computes nothing but tables and
    pictures, so it can be rerun at any time, e.g. while a study is still running. ``mesh_file``: a mesh-
    uncertainty table (default ``<out>/mesh_uncertainty.json`` if present, else the one stored for the study's
    built-in heart: :func:`heartpatch.report.uncertainty.study_mesh_uncertainty`).
    """
    out = Path(out)
    study = read_study_json(out)
    results = collect_results(out, study)
    mesh = study_mesh_uncertainty(out, study, mesh_file)
    fig_dir = out / "figures"
    rows = metrics_rows(study, results, mesh)
    write_csv(rows, out / "metrics.csv")
    values, paper = model_values(results), paper_values(study)
    findings, findings_paper = study_findings(study, results, mesh)
    atomic_write_json(
        out / "findings.json",
        {
            "pump_metrics": list(PUMP_METRICS),
            "uncertainty": {
                "method": periodicity_method(results),
                "combination": "sum (worst case; errors of unknown sign)",
                "mesh": mesh.source if mesh else MESH_NOT_ESTIMATED,
                "paper": "exact: Table 3 gives no uncertainties",
            },
            "model": [f.as_dict() for f in findings],
            "paper": None if findings_paper is None else [f.as_dict() for f in findings_paper],
        },
    )
    pv = plot_pv_groups(study, results, fig_dir)
    act = plot_metrics_vs_activation(
        study, values, fig_dir / "metrics_vs_activation.png", model_uncertainties(results, mesh, "LV")
    )
    rec = plot_recovery_vs_activation(study, values, fig_dir / "recovery_vs_activation.png", paper or None)
    try:
        stretch, notes = render_fiber_stretch(study, results, fig_dir)
    except Exception as exc:  # a broken offscreen renderer must not take the report down
        stretch, notes = {}, [f"fiber-stretch rendering failed: {type(exc).__name__}: {exc}"]
    run = read_run_json(out) or {}
    counts = {s: sum(r.state == s for r in results.values()) for s in ("done", "failed", "outdated", "missing")}
    total = sum((r.record or {}).get("wall_seconds") or 0.0 for r in results.values() if r.state == "done")
    parts = [
        page_start("Study", study)
        + ", ".join(f"{v} {k}" for k, v in counts.items() if v)
        + f"; variant wall time {total:.0f} s in total"
        + (
            f", last run {run['wall_seconds']:.0f} s with {run.get('jobs')} jobs x {run.get('ranks_per_job')} ranks"
            if run.get("wall_seconds")
            else ""
        )
        + ".</p>",
        f"<p>{_e(study.description)}</p>" if study.description else "",
        "<h2>The paper's findings</h2>",
        "<p class='small'>Pump function = LV stroke volume and stroke work (both must agree); the same check is "
        "applied to the paper's Table 3 (its EDV derived as SV / EF). The geometry is not the paper's patient: "
        "absolute values differ, the findings are what should carry over.</p>",
        f"<p class='small'>{_e(UNCERTAINTY_NOTE)} Mesh part: "
        f"<b>{_e(mesh.source if mesh else MESH_NOT_ESTIMATED)}</b>"
        + ("" if mesh else " (the uncertainties are the periodicity part alone, a lower bound)")
        + ".</p>",
        _findings_table(findings, findings_paper),
        "<h2>Metrics (LV) and fractional recovery</h2>",
        "<p class='small'>FR = (X - X<sub>f</sub>) / (X<sub>h</sub> - X<sub>f</sub>) against each variant's "
        f"reference f and the healthy case h = {_e(study.healthy)} (SPEC 9). Full table: "
        "<a href='metrics.csv'>metrics.csv</a>.</p>",
        _metrics_table(rows),
        "<h3>RV</h3>",
        _rv_table(rows),
        _mesh_table(rows, mesh),
        "<h2>Pressure-volume loops</h2>",
        *[_img(p, out, study.groups.get(g, g)) for g, p in pv.items()],
        "<h2>Function and recovery against activation</h2>",
        _img(
            act,
            out,
            "LV metrics against patch activation (error bars: the numerical uncertainty u, none where unknown)",
        ),
        _img(rec, out, "fractional recovery against patch activation (this model; the paper's Table 3)"),
        f"<h2>Fiber stretch at t = {study.fiber_stretch_time:g} T</h2>",
        *[_img(p, out, study.variants[n].label) for n, p in stretch.items()],
        "".join(f"<p class='small'>{_e(x)}</p>" for x in notes),
        "<h2>Provenance</h2>",
        _provenance_table(study, results),
        "<h2>Configuration</h2>",
        "<p class='small'>Resolved case of every variant: <code>study.json</code>; the study file as run"
        + (f" (with preset {_e(study.preset)} applied to every variant)" if study.preset else "")
        + ":</p>",
        f"<pre>{_e(study.text)}</pre>",
        "</body></html>",
    ]
    return atomic_write_text(out / "report.html", "\n".join(parts))


def rebuild_and_summarise(out: str | Path, console, mesh_file: str | Path | None = None) -> Path:
    """Rebuild the report of ``out`` (:func:`build_report`) and print the variant counts and the findings."""
    path = build_report(out, mesh_file)
    out = Path(out)
    st = read_study_json(out)
    results = collect_results(out, st)
    mesh = study_mesh_uncertainty(out, st, mesh_file)
    counts = {s: sum(r.state == s for r in results.values()) for s in ("done", "failed", "outdated", "missing")}
    console.print(f"study [bold]{st.name}[/]: " + ", ".join(f"{v} {k}" for k, v in counts.items() if v))
    console.print(
        "[dim]uncertainties: last-cycle change of each metric, added for a difference; "
        f"{mesh.source if mesh else MESH_NOT_ESTIMATED}; the paper's table taken as exact[/]"
    )
    if mesh is not None:  # how far this heart is from the mesh-converged answers
        done = [n for n, r in results.items() if r.state == "done"]
        worst = {k: [u for n in done if (u := mesh.get_fr(n, k)) is not None] for k in ("sv_ml", "sw_j")}
        if any(worst.values()):
            console.print(
                "mesh error of this heart (largest over the variants): "
                + ", ".join(f"FR({LABELS_FR[k]}) ± {max(v):.3f}" for k, v in worst.items() if v)
            )
    findings, paper = study_findings(st, results, mesh)
    print_findings(findings, console, paper)
    console.print(f"report: {path}")
    return path


def print_findings(findings: list[Finding], console, paper: list[Finding] | None = None) -> None:
    """Per finding on the console: holds / does not hold / not resolved (and the paper's verdict), the
    difference the verdict rests on with its uncertainty, and the numbers."""
    style = {"holds": "green", "does not hold": "red", "not resolved": "yellow", "not checked": "dim"}
    for i, f in enumerate(findings):
        p = f" [dim](paper: {paper[i].verdict})[/]" if paper else ""
        margin = margin_text(f)
        margin = f"\n               rests on {margin}" if margin else ""
        console.print(
            f"[{style[f.verdict]}]{f.verdict:>13}[/]  {f.statement}{p}{margin}\n               [dim]{f.detail}[/]",
            highlight=False,
        )
