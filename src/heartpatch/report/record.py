"""A study's record: every metric of every variant with its uncertainty, and the findings recomputed from it.

:func:`study_record` is what ``benchmarks/study.py`` keeps in ``benchmarks/results/study_<preset>.json`` (the
same numbers as the report's ``metrics.csv``): per variant LV and RV EDV, ESV, SV, EF, SW, peak pressure, the
periodicity error, the LV fractional recovery of each metric, each ``{"value": x, "uncertainty": u}`` (u None if
unknown), the paper's Table 3 values and their FR beside them (exact), and the findings' verdicts.
:func:`findings_from_record` recomputes the verdicts from a record alone (with the study file for who is who), so a
stored record can be checked without the result directories.
"""

from __future__ import annotations

from pathlib import Path

from heartpatch.report.findings import FR_METRICS, METRICS, Finding, check_findings, metrics_rows
from heartpatch.report.html import study_findings
from heartpatch.report.results import collect_results
from heartpatch.report.uncertainty import (
    CHAMBERS,
    MESH_NOT_ESTIMATED,
    MeshUncertainty,
    model_uncertainties,
    periodicity_method,
    study_mesh_uncertainty,
)
from heartpatch.study.spec import Study
from heartpatch.study.store import read_study_json


def study_record(out: str | Path, mesh_file: str | Path | None = None, study: Study | None = None) -> dict:
    """The record of the study in the results directory ``out`` (module docstring); ``study``: of these variants
    (default: the study the last runner in ``out`` wrote, ``study.json``; runners of different subsets of one
    study share a directory)."""
    out = Path(out)
    study = read_study_json(out) if study is None else study
    results = collect_results(out, study)
    mesh = study_mesh_uncertainty(out, study, mesh_file)
    periodic = {c: model_uncertainties(results, None, c) for c in CHAMBERS}
    variants = {}
    for row in metrics_rows(study, results, mesh):
        rec = {
            "state": row["state"],
            "cycles": row["cycles"],
            "periodicity_error": row["periodicity_error"],
            "uncertainty": row["uncertainty"],
            # the paper's Table 3 (LV) and its FR, exact; None where the paper has no value
            "paper": {k: row[f"paper_{k}"] for k in FR_METRICS} | {f"fr_{k}": row[f"paper_fr_{k}"] for k in FR_METRICS},
        }
        if row["state"] == "done":
            name = row["variant"]
            rec["metrics"] = {
                c: {
                    k: {
                        "value": row[f"{c.lower()}_{k}"],
                        "uncertainty": row[f"u_{c.lower()}_{k}"],
                        "periodicity": periodic[c].get(name, {}).get(k),
                    }
                    for k in METRICS
                }
                for c in CHAMBERS
            }
            rec["fr"] = {k: {"value": row[f"fr_{k}"], "uncertainty": row[f"u_fr_{k}"]} for k in METRICS}
        else:
            rec["message"] = row["message"]
        variants[row["variant"]] = rec
    findings, paper = study_findings(study, results, mesh)
    return {
        "study": study.name,
        "preset": study.preset,
        "uncertainty": {
            "method": periodicity_method(results),
            "mesh": mesh.source if mesh else MESH_NOT_ESTIMATED,
            "mesh_table": mesh.as_dict() if mesh else None,
            "paper": "exact: Table 3 gives no uncertainties",
        },
        "variants": variants,
        "findings": [f.as_dict() for f in findings],
        "findings_paper": None if paper is None else [f.as_dict() for f in paper],
    }


def findings_from_record(study: Study, record: dict, chamber: str = "LV") -> list[Finding]:
    """The findings recomputed from a :func:`study_record` (e.g. read back from JSON) and the study's file."""
    values, unc, fr_u, periodic = {}, {}, {}, {}
    for name, rec in record["variants"].items():
        if rec["state"] == "done":
            values[name] = {k: x["value"] for k, x in rec["metrics"][chamber].items()}
            unc[name] = {k: x["uncertainty"] for k, x in rec["metrics"][chamber].items()}
            periodic[name] = {k: x.get("periodicity") for k, x in rec["metrics"][chamber].items()}
            fr_u[name] = {k: x["uncertainty"] for k, x in rec.get("fr", {}).items()}
    table = record.get("uncertainty", {}).get("mesh_table")
    mesh = MeshUncertainty(**table) if table and chamber == "LV" else None
    # the record's own FR uncertainties (their mesh part may be measured on the FR itself) and the measured mesh
    # errors of differences (LV only)
    return check_findings(study, values, unc, fr_u if chamber == "LV" else None, mesh, periodic)
