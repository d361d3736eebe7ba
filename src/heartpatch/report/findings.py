"""The paper's findings as plain data: metric values, fractional recoveries, the findings check, the metrics table
(SPEC 9, 10).

The findings (:func:`check_findings`) compare *pump function* - LV stroke volume and stroke work
(:data:`PUMP_METRICS`) - except "surface patches restrict filling", which compares LV EDV. They select variants
by what they are (:class:`heartpatch.study.VariantTraits`: patch kind, activation, fibers, stiffness, morphology),
not by name, so they apply to any study that contains the comparisons; a finding without a comparison in the
study is "not checked". Nothing is tuned to make them hold.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from heartpatch.errors import ConfigError
from heartpatch.metrics import fractional_recovery
from heartpatch.output import atomic_write_text
from heartpatch.report.results import VariantResult
from heartpatch.study.spec import Study, Variant

METRICS = ("edv_ml", "esv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg")
FR_METRICS = ("sv_ml", "sw_j", "ef", "p_peak_mmhg")
PUMP_METRICS = ("sv_ml", "sw_j")
"""The metrics a finding about pump function is checked on (each must agree for the finding to hold)."""

LABELS = {"edv_ml": "EDV", "esv_ml": "ESV", "sv_ml": "SV", "ef": "EF", "sw_j": "SW", "p_peak_mmhg": "peak p"}
UNITS = {"edv_ml": "mL", "esv_ml": "mL", "sv_ml": "mL", "ef": "", "sw_j": "J", "p_peak_mmhg": "mmHg"}
_FMT = {"edv_ml": "{:.2f}", "esv_ml": "{:.2f}", "sv_ml": "{:.2f}", "ef": "{:.4f}", "sw_j": "{:.4f}",
        "p_peak_mmhg": "{:.1f}"}  # fmt: skip


def fmt(metric: str, x: float | None, unit: bool = True) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    s = _FMT.get(metric, "{:.4g}").format(x)
    return f"{s} {UNITS[metric]}".rstrip() if unit and UNITS.get(metric) else s


def model_values(results: dict[str, VariantResult]) -> dict[str, dict[str, float]]:
    """LV metrics of the finished variants (the input of :func:`check_findings`)."""
    return {n: {m: r.lv()[m] for m in METRICS} for n, r in results.items() if r.state == "done"}


def paper_values(study: Study) -> dict[str, dict[str, float]]:
    """The paper's LV values stored with the study (EDV derived as SV / EF)."""
    return {n: v.paper.metrics() for n, v in study.variants.items() if v.paper is not None}


def fractional_recoveries(study: Study, values: dict[str, dict[str, float]]) -> dict[str, dict[str, float | None]]:
    """FR of SV, SW, EF and peak pressure of each variant with a reference (SPEC 9), None where undefined."""
    out = {}
    h = values.get(study.healthy) if study.healthy else None
    for name, v in study.variants.items():
        x, f = values.get(name), values.get(v.reference) if v.reference else None
        fr = {}
        for m in FR_METRICS:
            try:
                fr[m] = None if x is None or f is None or h is None else fractional_recovery(x[m], f[m], h[m], m)
            except ConfigError:
                fr[m] = None
        out[name] = fr
    return out


# ==============================================================================================================
# The paper's findings
# ==============================================================================================================
@dataclass(frozen=True)
class Finding:
    """One of the paper's findings checked on a set of values: ``holds`` is None if the study cannot check it."""

    key: str
    statement: str
    holds: bool | None
    detail: str

    @property
    def verdict(self) -> str:
        return {True: "holds", False: "does not hold", None: "not checked"}[self.holds]


@dataclass
class _Data:
    """The study seen by a finding: who is who (traits, references) and the values that exist."""

    study: Study
    values: dict[str, dict[str, float]]
    fr: dict[str, dict[str, float | None]] = field(default_factory=dict)

    def have(self, pred: Callable[[Variant], bool]) -> list[Variant]:
        return [v for n, v in self.study.variants.items() if n in self.values and pred(v)]

    def x(self, v: Variant, m: str) -> float:
        return self.values[v.name][m]

    def healthy(self) -> Variant | None:
        h = self.study.healthy
        if h is not None:
            return self.study.variants[h] if h in self.values else None
        found = self.have(lambda v: v.traits.morphology is None and v.traits.patch is None)
        return found[0] if found else None

    def reference(self, v: Variant) -> Variant | None:
        """The comparable fibrotic case: the variant's reference, else the unpatched one of its morphology."""
        if v.reference is not None:
            return self.study.variants[v.reference] if v.reference in self.values else None
        found = self.have(lambda r: r.traits.patch is None and r.traits.morphology == v.traits.morphology)
        return found[0] if found else None


def _compare(d: _Data, pairs: list[tuple[Variant, Variant]], metrics=PUMP_METRICS, greater: bool = True
             ) -> tuple[bool, list[str]]:  # fmt: skip
    """Each pair (a, b) must have X_a > X_b (``greater``; else X_a < X_b) for every metric; the lines of numbers."""
    ok, lines = True, []
    for a, b in pairs:
        parts = []
        for m in metrics:
            good = d.x(a, m) > d.x(b, m) if greater else d.x(a, m) < d.x(b, m)
            ok &= good
            sign = (">" if good else "<=") if greater else ("<" if good else ">=")
            parts.append(f"{LABELS[m]} {fmt(m, d.x(a, m), False)} {sign} {fmt(m, d.x(b, m))}")
        lines.append(f"{a.label} vs {b.label}: " + ", ".join(parts))
    return ok, lines


def _series(vs: list[Variant], key: Callable[[Variant], tuple]) -> dict[tuple, list[Variant]]:
    groups: dict[tuple, list[Variant]] = {}
    for v in vs:
        groups.setdefault(key(v), []).append(v)
    return groups


def _transmural(d: _Data) -> list[Variant]:
    return d.have(lambda v: v.traits.patch == "transmural")


def _pct(a: float | None) -> str:
    return "-" if a is None else f"{100 * a:g} %"


def _fibrotic_pumps_less(d: _Data):
    h = d.healthy()
    fib = d.have(lambda v: v.traits.morphology is not None and v.traits.patch is None)
    if h is None or not fib:
        return None, "needs a healthy and a fibrotic variant"
    ok, lines = _compare(d, [(h, f) for f in fib])
    return ok, "; ".join(lines)


def _monotone_in_activation(d: _Data):
    series = _series(_transmural(d), lambda v: (v.traits.morphology, v.traits.fibers, v.traits.stiffness))
    series = {k: sorted(s, key=lambda v: v.traits.activation) for k, s in series.items()
              if len({v.traits.activation for v in s}) >= 2}  # fmt: skip
    if not series:
        return None, "needs transmural patches differing only in activation"
    ok, lines = True, []
    for (morph, fibers, stiff), s in series.items():
        parts = []
        for m in PUMP_METRICS:
            xs = [d.x(v, m) for v in s]
            inc = all(b > a for a, b in zip(xs, xs[1:], strict=False))
            ok &= inc
            parts.append(f"{LABELS[m]} " + " < ".join(fmt(m, x, False) for x in xs) + ("" if inc else " (not monotonic)"))
        acts = ", ".join(_pct(v.traits.activation) for v in s)
        lines.append(f"{fibers}, stiffness x{stiff:g} ({acts}): " + "; ".join(parts))
    return ok, "; ".join(lines)


_FIBER_RANK = ("native", "circumferential", "longitudinal")


def _fiber_order(d: _Data):
    groups = _series(_transmural(d), lambda v: (v.traits.morphology, v.traits.activation, v.traits.stiffness))
    pairs = []
    for g in groups.values():
        by = {v.traits.fibers: v for v in g}
        present = [by[f] for f in _FIBER_RANK if f in by]
        pairs += list(zip(present, present[1:], strict=False))
    if not pairs:
        return None, "needs transmural patches differing only in fiber orientation"
    ok, lines = _compare(d, pairs)
    return ok, "; ".join(lines)


def _alignment_benefit_grows(d: _Data):
    groups = _series(_transmural(d), lambda v: (v.traits.morphology, v.traits.stiffness))
    ok, lines, checked = True, [], False
    for g in groups.values():
        by = {(v.traits.activation, v.traits.fibers): v for v in g}
        acts = sorted({a for a, f in by if f == "native" and (a, "circumferential") in by})
        if len(acts) < 2:
            continue
        checked = True
        for m in PUMP_METRICS:
            gain = [d.x(by[a, "native"], m) - d.x(by[a, "circumferential"], m) for a in acts]
            inc = all(b > a for a, b in zip(gain, gain[1:], strict=False))
            ok &= inc
            lines.append(f"native - circumferential {LABELS[m]} at " + ", ".join(
                f"{_pct(a)}: {fmt(m, x)}" for a, x in zip(acts, gain, strict=True)) + ("" if inc else " (not growing)"))
    if not checked:
        return None, "needs native and circumferential patches at two or more activations"
    return ok, "; ".join(lines)


def _softer_helps_stiffer_hurts(d: _Data):
    groups = _series(_transmural(d), lambda v: (v.traits.morphology, v.traits.activation, v.traits.fibers))
    pairs = []
    for g in groups.values():
        native = [v for v in g if v.traits.stiffness == 1.0]
        if not native:
            continue
        pairs += [(s, native[0]) for s in g if s.traits.stiffness < 1.0]
        pairs += [(native[0], s) for s in g if s.traits.stiffness > 1.0]
    if not pairs:
        return None, "needs transmural patches differing only in stiffness"
    ok, lines = _compare(d, pairs)
    soft = [(a, b) for a, b in pairs if a.traits.stiffness < 1.0]
    for a, b in soft:  # how much the softer patch helps, in fractional recovery of SV
        fa, fb = d.fr.get(a.name, {}).get("sv_ml"), d.fr.get(b.name, {}).get("sv_ml")
        if fa is not None and fb is not None:
            lines.append(f"FR(SV) {a.label} {fa:.3f} vs {b.label} {fb:.3f} (gain {fa - fb:+.3f})")
    return ok, "; ".join(lines)


def _transmural_beats_surface(d: _Data):
    trans = _transmural(d)
    pairs = []
    for s in d.have(lambda v: v.traits.patch == "surface"):
        t = s.traits
        pairs += [(v, s) for v in trans if (v.traits.morphology, v.traits.activation, v.traits.stiffness)
                  == (t.morphology, t.activation, t.stiffness)]  # fmt: skip
    if not pairs:
        return None, "needs a transmural and a surface patch of equal activation and stiffness"
    ok, lines = _compare(d, pairs)
    return ok, "; ".join(lines)


def _surface_restricts_filling(d: _Data):
    pairs = []
    for s in d.have(lambda v: v.traits.patch == "surface"):
        r = d.reference(s)
        if r is not None:
            pairs.append((s, r))
    if not pairs:
        return None, "needs a surface patch and its fibrotic reference"
    ok, lines = _compare(d, pairs, metrics=("edv_ml",), greater=False)
    return ok, "; ".join(lines)


def _surface_better_thinned(d: _Data):
    surf = d.have(lambda v: v.traits.patch == "surface")
    by = {(v.traits.morphology, v.traits.activation, v.traits.stiffness): v for v in surf}
    pairs = [(by["thinned", a, s], v) for (morph, a, s), v in by.items() if morph == "acute" and ("thinned", a, s) in by]
    pairs = [(t, a) for t, a in pairs if all(d.fr.get(n.name, {}).get(m) is not None for n in (t, a) for m in PUMP_METRICS)]
    if not pairs:
        return None, "needs surface patches on both morphologies with their references and the healthy case"
    ok, lines = True, []
    for thin, acute in pairs:
        parts = []
        for m in PUMP_METRICS:
            ft, fa = d.fr[thin.name][m], d.fr[acute.name][m]
            ok &= ft > fa
            parts.append(f"FR({LABELS[m]}) {ft:.3f} {'>' if ft > fa else '<='} {fa:.3f}")
        lines.append(f"{thin.label} vs {acute.label}: " + ", ".join(parts))
    return ok, "; ".join(lines)


FINDINGS: tuple[tuple[str, str, Callable], ...] = (
    ("fibrotic_pumps_less", "The fibrotic heart pumps less than the healthy one", _fibrotic_pumps_less),
    ("monotone_in_activation", "Transmural patch function rises monotonically with activation",
     _monotone_in_activation),
    ("fiber_order", "At equal activation, native fibers beat circumferential, which beat longitudinal", _fiber_order),
    ("alignment_benefit_grows", "The benefit of native fiber alignment grows with activation",
     _alignment_benefit_grows),
    ("softer_helps_stiffer_hurts", "A softer transmural patch helps slightly, a stiffer one hurts",
     _softer_helps_stiffer_hurts),
    ("transmural_beats_surface", "Transmural patches beat surface patches at equal activation",
     _transmural_beats_surface),
    ("surface_restricts_filling", "Surface patches restrict filling (LV EDV below the fibrotic heart's)",
     _surface_restricts_filling),
    ("surface_better_thinned", "Surface patches help more on the thinned morphology (higher fractional recovery)",
     _surface_better_thinned),
)  # fmt: skip
"""(key, statement, check) of each finding of the paper's Highlights and Discussion (SPEC 10)."""


def check_findings(study: Study, values: dict[str, dict[str, float]]) -> list[Finding]:
    """Check every finding of :data:`FINDINGS` on LV ``values`` (variant name -> metric -> value).

    ``values`` may cover only some variants (failed ones are left out); a finding whose comparisons are all
    missing is "not checked" (``holds = None``).
    """
    d = _Data(study, values, fractional_recoveries(study, values))
    out = []
    for key, statement, check in FINDINGS:
        holds, detail = check(d)
        out.append(Finding(key, statement, None if holds is None else bool(holds), detail))
    return out


# ==============================================================================================================
# Tables
# ==============================================================================================================
def metrics_rows(study: Study, results: dict[str, VariantResult]) -> list[dict]:
    """One row per variant: state, LV and RV metrics, LV fractional recoveries, paper values, run facts."""
    values, paper = model_values(results), paper_values(study)
    fr, fr_paper = fractional_recoveries(study, values), fractional_recoveries(study, paper)
    rows = []
    for name, r in results.items():
        v = r.variant
        row = {"variant": name, "label": v.label, "group": v.group, "reference": v.reference or "",
               "state": r.state}  # fmt: skip
        for c, m in (("lv", r.lv()), ("rv", r.rv())):
            for k in METRICS:
                row[f"{c}_{k}"] = None if m is None else m[k]
        for k in FR_METRICS:
            row[f"fr_{k}"] = fr[name][k]
        for k in FR_METRICS:
            row[f"paper_{k}"] = paper.get(name, {}).get(k)
        for k in FR_METRICS:
            row[f"paper_fr_{k}"] = fr_paper[name][k]
        s = r.summary or {}
        errs = s.get("periodicity_errors") or [None]
        row.update(cycles=s.get("cycles"), periodic=s.get("periodic"), periodicity_error=errs[-1],
                   wall_seconds=(r.record or {}).get("wall_seconds"), message=r.message)  # fmt: skip
        rows.append(row)
    return rows


def write_csv(rows: list[dict], path: Path) -> Path:
    """``metrics.csv``: the rows of :func:`metrics_rows`, floats to 8 significant digits, None as empty."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else ["variant"], lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if x is None else f"{x:.8g}" if isinstance(x, float) else x) for k, x in row.items()})
    return atomic_write_text(path, buf.getvalue())

