"""The study report: metrics table, fractional recoveries, figures, the paper's findings, HTML (SPEC 9, 10).

``results``   the state of every variant in a results directory (finished, failed, outdated, missing)
``findings``  the paper's findings as plain data: metric values, fractional recoveries, the check, the table rows
``figures``   PV loops, metrics and recovery against activation (matplotlib), fiber stretch (pyvista)
``html``      ``report.html`` and the files next to it (:func:`build_report`), the console summary
"""

from heartpatch.report.figures import (
    plot_metrics_vs_activation,
    plot_pv_groups,
    plot_recovery_vs_activation,
    pv_loop,
    render_fiber_stretch,
)
from heartpatch.report.findings import (
    FINDINGS,
    FR_METRICS,
    LABELS,
    METRICS,
    PUMP_METRICS,
    UNITS,
    Finding,
    check_findings,
    fmt,
    fractional_recoveries,
    metrics_rows,
    model_values,
    paper_values,
    write_csv,
)
from heartpatch.report.html import build_report, print_findings, rebuild_and_summarise
from heartpatch.report.results import VariantResult, collect_results

__all__ = [
    "FINDINGS", "FR_METRICS", "LABELS", "METRICS", "PUMP_METRICS", "UNITS", "Finding", "VariantResult",
    "build_report", "check_findings", "collect_results", "fmt", "fractional_recoveries", "metrics_rows",
    "model_values", "paper_values", "plot_metrics_vs_activation", "plot_pv_groups", "plot_recovery_vs_activation",
    "print_findings", "pv_loop", "rebuild_and_summarise", "render_fiber_stretch", "write_csv",
]  # fmt: skip
