"""The results of a study directory: each variant finished, failed, outdated or missing (SPEC 10)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from heartpatch.rundir import RunDirectory
from heartpatch.study.spec import Study, Variant
from heartpatch.study.store import failure_record, finished_record, variant_run


@dataclass
class VariantResult:
    """One variant's outcome: "done" (metrics), "failed" (message), "outdated" or "missing"."""

    variant: Variant
    state: str
    summary: dict | None = None
    record: dict | None = None
    message: str = ""
    path: Path | None = None
    uncertainty: dict | None = None
    """The periodicity part of the metrics' uncertainty (:meth:`RunDirectory.uncertainty`) of a finished variant."""

    @property
    def run(self) -> RunDirectory | None:
        """The run directory of a finished variant (its metrics, traces and field snapshots)."""
        return None if self.path is None else RunDirectory(self.path)

    def lv(self) -> dict | None:
        return None if self.summary is None else self.summary["metrics"]["LV"]

    def rv(self) -> dict | None:
        return None if self.summary is None else self.summary["metrics"]["RV"]

    def periodic_uncertainty(self, chamber: str) -> dict[str, float] | None:
        """metric -> |m(last cycle) - m(previous cycle)| of ``chamber``, None if unknown (no previous cycle)."""
        return None if self.uncertainty is None else self.uncertainty.get(chamber)


def collect_results(out: str | Path, study: Study) -> dict[str, VariantResult]:
    """The finished, failed or missing state of every variant of ``study`` in the directory ``out``.

    A result counts only if its directory holds a ``variant.json`` record whose hash matches the variant's
    resolved configuration; a half-written or stale directory is ignored ("missing" / "outdated").
    """
    out = Path(out)
    results = {}
    for name, v in study.variants.items():
        rec = finished_record(out, name)
        fail = failure_record(out, name)
        if rec is not None and rec.get("hash") == v.hash:
            run = variant_run(out, name)
            results[name] = VariantResult(
                v, "done", run.read_metrics(), rec, path=run.path, uncertainty=run.uncertainty()
            )
        elif fail is not None and fail.get("hash") == v.hash:
            results[name] = VariantResult(v, "failed", message=fail.get("message", ""), record=fail)
        elif rec is not None:
            results[name] = VariantResult(v, "outdated", message="result of an older configuration; re-run")
        else:
            results[name] = VariantResult(v, "missing", message="not computed")
    return results
