"""The numerical uncertainty of a study's metrics and the three-way verdict on a difference (issue 14).

Each variant's metric m carries an uncertainty u(m), the sum of

- the **periodicity part**, the larger of |m(last cycle) - m(previous cycle)| and the distance to the periodic
  state the run's fitted 0D surrogate predicts (:func:`heartpatch.metrics.uncertainty_record`, stored in
  ``metrics.json`` by the run; for results written before either was stored, the change alone, recomputed from
  ``traces.csv`` by :meth:`RunDirectory.uncertainty`); unknown (None) for a run without a previous cycle;
- the **mesh part**, from a table (:func:`read_mesh_uncertainty`): ``mesh_uncertainty.json`` in the study
  directory if there is one, else the table the mesh-convergence study (``benchmarks/convergence.py --store``)
  stored for the built-in heart the study runs on (:func:`mesh_uncertainty_for`); without either "mesh error not
  estimated", and the total is the periodicity part alone - a lower bound of the numerical error, never an
  invented number.

Two uncertainties are combined by :func:`heartpatch.metrics.add_uncertainties` (a sum: deterministic errors of
unknown sign, where only the worst case bounds the error). The paper's Table 3 has no uncertainties: its values
are treated as exact (u = 0).

A difference d that a finding predicts to be positive is *decisive* for it when d > u, *against* it when d < -u,
and *not resolved* when |d| <= u or u is unknown (:class:`Comparison`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from heartpatch.convergence import pair_key
from heartpatch.errors import ConfigError
from heartpatch.metrics import UNCERTAINTY_METHOD, REPORTED, add_uncertainties, fractional_recovery_uncertainty

MESH_UNCERTAINTY_FILE = "mesh_uncertainty.json"
"""The optional mesh-uncertainty table in a study results directory (see :func:`read_mesh_uncertainty`)."""

MESH_NOT_ESTIMATED = "mesh error not estimated"

CHAMBERS = ("LV", "RV")


# ---------------------------------------------------------------------------------------------------------------
# the mesh part (a hook for the mesh-convergence study, issue 15)
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MeshUncertainty:
    """Absolute mesh uncertainties (reported units) per chamber and metric: ``default`` for every variant,
    ``variants`` overriding it per variant; ``source`` says where the numbers come from."""

    source: str
    default: dict[str, dict[str, float]] = field(default_factory=dict)
    variants: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    fr: dict[str, dict[str, float]] = field(default_factory=dict)
    """variant -> metric -> the mesh uncertainty of its LV FR measured on the FR itself (the convergence study's
    Richardson on the FR sequence): the mesh errors of a patch heart and of its references share one mesh and
    largely cancel in the FR, which the worst-case propagation of their metrics' mesh parts cannot know."""

    def get(self, variant: str, chamber: str, metric: str) -> float | None:
        """The mesh uncertainty of one metric, None if the table does not give it."""
        for table in (self.variants.get(variant, {}), self.default):
            if metric in table.get(chamber, {}):
                return table[chamber][metric]
        return None

    pairs: dict[str, dict[str, float]] = field(default_factory=dict)
    """``"a|b"`` (names sorted) -> metric -> the mesh uncertainty of the LV difference X_a - X_b measured on the
    difference itself (Richardson on its sequence), for the findings that compare two variants."""

    def get_fr(self, variant: str, metric: str) -> float | None:
        """The measured mesh uncertainty of a variant's LV FR of ``metric``, None if the table does not give it."""
        return self.fr.get(variant, {}).get(metric)

    def get_pair(self, a: str, b: str, metric: str) -> float | None:
        """The measured mesh uncertainty of the LV difference of ``metric`` between variants ``a`` and ``b``."""
        return self.pairs.get(pair_key(a, b), {}).get(metric)

    def as_dict(self) -> dict:
        return {
            "source": self.source,
            "default": self.default,
            "variants": self.variants,
            "fr": self.fr,
            "pairs": self.pairs,
        }


def _chamber_table(x, where: str) -> dict[str, dict[str, float]]:
    if not isinstance(x, dict):
        raise ConfigError(f"{where}: expected a table of chambers ({', '.join(CHAMBERS)})")
    out = {}
    for c, ms in x.items():
        if c not in CHAMBERS or not isinstance(ms, dict):
            raise ConfigError(f"{where}.{c}: expected a chamber ({', '.join(CHAMBERS)}) with a table of metrics")
        for m, u in ms.items():
            if m not in REPORTED:
                raise ConfigError(f"{where}.{c}.{m}: unknown metric; allowed: {', '.join(REPORTED)}")
            if isinstance(u, bool) or not isinstance(u, int | float) or not math.isfinite(u) or u < 0:
                raise ConfigError(f"{where}.{c}.{m}: expected a finite uncertainty >= 0, got {u!r}")
        out[c] = {m: float(u) for m, u in ms.items()}
    return out


def read_mesh_uncertainty(path: str | Path) -> MeshUncertainty | None:
    """The mesh-uncertainty table at ``path``, None if there is no such file.

    Format (JSON; absolute values in the reported units, mL, J, mmHg, EF as a fraction)::

        {"source": "mesh study results/conv (coarse vs default vs fine)",
         "default": {"LV": {"sv_ml": 0.4, "edv_ml": 0.6}, "RV": {...}},
         "variants": {"surface": {"LV": {"sv_ml": 0.7}}}}
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except ValueError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or not isinstance(data.get("source"), str) or not data["source"].strip():
        raise ConfigError(f"{path}: needs a 'source' saying where the mesh uncertainties come from")
    unknown = set(data) - {"source", "default", "variants", "fr", "pairs", "mesh"}
    if unknown:
        raise ConfigError(
            f"{path}: unknown key(s) {', '.join(sorted(unknown))}; allowed: source, default, variants, fr, pairs, mesh"
        )
    variants, fr, pairs = data.get("variants", {}), data.get("fr", {}), data.get("pairs", {})
    if not isinstance(variants, dict):
        raise ConfigError(f"{path}: 'variants' must be a table of variant names")
    for key, x in (("fr", fr), ("pairs", pairs)):
        if not isinstance(x, dict):
            raise ConfigError(f"{path}: '{key}' must be a table of variant names")
    return MeshUncertainty(
        data["source"],
        _chamber_table(data.get("default", {}), f"{path.name}: default"),
        {n: _chamber_table(t, f"{path.name}: variants.{n}") for n, t in variants.items()},
        {n: _chamber_table({"LV": t}, f"{path.name}: fr.{n}")["LV"] for n, t in fr.items()},
        {n: _chamber_table({"LV": t}, f"{path.name}: pairs.{n}")["LV"] for n, t in pairs.items()},
    )


#: environment variable naming another directory of stored mesh-uncertainty tables, or "none" for no stored table
#: (the tests and the convergence study itself, whose numbers must not depend on a table stored in the package)
MESH_UNCERTAINTY_DIR_ENV = "HEARTPATCH_MESH_UNCERTAINTY"


def stored_mesh_uncertainty_path(resolution: str, degree: int, kind: str = "biv") -> Path:
    """Where the mesh-convergence study stores the table of a built-in heart: the package's
    ``data/mesh_uncertainty/`` or ``$HEARTPATCH_MESH_UNCERTAINTY``."""
    env = os.environ.get(MESH_UNCERTAINTY_DIR_ENV, "")
    package = Path(str(resources.files("heartpatch") / "data" / "mesh_uncertainty"))
    root = Path(env) if env and env.lower() != "none" else package
    return root / f"{kind}_{resolution}_p{degree}.json"


def study_mesh(configs: Iterable[dict]) -> tuple[str, str, int] | None:
    """(kind, resolution, degree) of the built-in heart every one of these case configurations runs on; None if
    they differ or any runs on a user mesh (kind "file") or on a graded mesh of its own (any grading key set)."""
    keys = set()
    for c in configs:
        g = c["geometry"]
        grading = ("infarct_size", "remote_size", "graded_radius", "grading_distance", "refine_centre")
        own_sizes = any(g.get(k) is not None for k in grading)
        if g["kind"] == "file" or own_sizes:
            return None
        keys.add((g["kind"], g["resolution"], int(c["numerics"]["degree"])))
    return keys.pop() if len(keys) == 1 else None


def mesh_uncertainty_for(
    out: str | Path, configs: Iterable[dict] = (), mesh_file: str | Path | None = None
) -> MeshUncertainty | None:
    """The mesh part of a study's uncertainties: ``mesh_file`` if given (a ConfigError if it does not exist),
    else ``<out>/mesh_uncertainty.json``, else the stored table of the built-in heart that all ``configs`` (the
    variants' case configurations) run on (:func:`stored_mesh_uncertainty_path`), else None."""
    if mesh_file is not None:
        if not Path(mesh_file).is_file():
            raise ConfigError(f"mesh-uncertainty table not found: {mesh_file}")
        return read_mesh_uncertainty(mesh_file)
    own = read_mesh_uncertainty(Path(out) / MESH_UNCERTAINTY_FILE)
    if own is not None:
        return own
    mesh = study_mesh(configs)
    if mesh is None:
        return None
    kind, resolution, degree = mesh
    if os.environ.get(MESH_UNCERTAINTY_DIR_ENV, "").lower() == "none":
        return None
    stored = read_mesh_uncertainty(stored_mesh_uncertainty_path(resolution, degree, kind))
    if stored is None:
        return None
    return MeshUncertainty(
        f"stored for the built-in {kind} '{resolution}' P{degree} heart: {stored.source}",
        stored.default,
        stored.variants,
        stored.fr,
        stored.pairs,
    )


def study_mesh_uncertainty(out: str | Path, study, mesh_file: str | Path | None = None) -> MeshUncertainty | None:
    """:func:`mesh_uncertainty_for` the variants of ``study`` (a :class:`heartpatch.study.spec.Study`)."""
    return mesh_uncertainty_for(out, (v.config for v in study.variants.values()), mesh_file)


# ---------------------------------------------------------------------------------------------------------------
# per-variant uncertainties
# ---------------------------------------------------------------------------------------------------------------
def total_uncertainty(
    periodic: dict | None, name: str, chamber: str, mesh: MeshUncertainty | None
) -> dict[str, float | None]:
    """metric -> u of one chamber: the periodicity part (None if unknown) plus the mesh part where the table
    gives one (a metric without a mesh entry keeps its periodicity part alone: mesh error not estimated)."""
    out = {}
    for m in REPORTED:
        u = None if periodic is None else periodic.get(m)
        um = None if mesh is None else mesh.get(name, chamber, m)
        out[m] = u if um is None else add_uncertainties(u, um)
    return out


def model_uncertainties(
    results: dict, mesh: MeshUncertainty | None = None, chamber: str = "LV"
) -> dict[str, dict[str, float | None]]:
    """name -> metric -> u of ``chamber`` of the finished variants (:class:`heartpatch.report.VariantResult`)."""
    return {
        n: total_uncertainty(r.periodic_uncertainty(chamber), n, chamber, mesh)
        for n, r in results.items()
        if r.state == "done"
    }


def periodicity_method(results) -> str | list[str]:
    """The method of the periodicity part (:data:`heartpatch.metrics.UNCERTAINTY_METHOD`) of the finished
    ``results``: one text if they share it, else the distinct ones (a study with runs from before and after the
    surrogate's prediction was stored)."""
    methods = sorted({r.uncertainty.get("method", UNCERTAINTY_METHOD) for r in results.values() if r.uncertainty})
    return methods[0] if len(methods) == 1 else (methods or UNCERTAINTY_METHOD)


def uncertainty_status(result) -> str:
    """How a finished variant's periodicity part was obtained ("last-cycle change and predicted distance", "last-cycle
    change", "... from traces.csv") or why it is unknown; empty for variants that are not finished."""
    rec = result.uncertainty
    if result.state != "done" or rec is None:
        return ""
    if rec.get("LV") is None:
        return f"unknown: {rec.get('unknown', 'no previous cycle')}"
    how = "last-cycle change" + (" and predicted distance" if rec.get("predicted_distance") else "")
    return how + (" (from traces.csv)" if rec.get("from") else "")


def fr_uncertainties(
    study,
    values: dict,
    unc: dict | None,
    metrics=REPORTED,
    mesh: MeshUncertainty | None = None,
    periodic: dict | None = None,
) -> dict[str, dict[str, float | None]]:
    """u(FR) of every variant with a reference (first-order propagation,
    :func:`heartpatch.metrics.fractional_recovery_uncertainty`), None where the FR or an uncertainty is unknown;
    ``unc`` None: exact values (u(FR) = 0 where the FR exists).

    Where ``mesh`` gives the measured mesh uncertainty of an FR (:meth:`MeshUncertainty.get_fr`), that FR's
    uncertainty is the propagation of the ``periodic`` parts alone (name -> metric -> u, the periodicity parts)
    plus the measured mesh part, instead of the propagation of the totals ``unc``."""
    out = {}
    h = study.healthy
    for name, v in study.variants.items():
        f = v.reference
        row = {}
        for m in metrics:
            if name not in values or f not in values or h not in values:
                row[m] = None
                continue
            direct = None if mesh is None or periodic is None else mesh.get_fr(name, m)
            source = periodic if direct is not None else unc
            u3 = (0.0, 0.0, 0.0) if source is None else tuple(source.get(n, {}).get(m) for n in (name, f, h))
            try:
                u = fractional_recovery_uncertainty(values[name][m], values[f][m], values[h][m], *u3)
            except ConfigError:  # FR undefined (healthy == fibrotic)
                u = None
            row[m] = u if direct is None else add_uncertainties(u, direct)
        out[name] = row
    return out


# ---------------------------------------------------------------------------------------------------------------
# one difference a finding rests on
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Comparison:
    """A difference a finding predicts: ``a`` > ``b`` (``expect`` ">") or ``a`` < ``b`` ("<"), with the
    uncertainties ``u_a``, ``u_b`` of the two sides (None: unknown; 0: exact)."""

    what: str
    metric: str
    a: float
    b: float
    u_a: float | None
    u_b: float | None
    expect: str = ">"

    @property
    def diff(self) -> float:
        """The difference in the predicted direction (> 0 supports the finding)."""
        return self.a - self.b if self.expect == ">" else self.b - self.a

    @property
    def u(self) -> float | None:
        """The uncertainty of the difference: u_a + u_b (:func:`add_uncertainties`)."""
        return add_uncertainties(self.u_a, self.u_b)

    @property
    def state(self) -> str:
        """ "supports" (d > u), "contradicts" (d < -u) or "unresolved" (|d| <= u, or u unknown)."""
        u = self.u
        if u is None or abs(self.diff) <= u:
            return "unresolved"
        return "supports" if self.diff > 0 else "contradicts"

    def strength(self) -> tuple[float, float]:
        """How firmly the difference decides (smaller = weaker): d / u, then d relative to the values."""
        d, u = self.diff, self.u
        scale = max(abs(self.a), abs(self.b), 1e-300)
        if u is None:
            return (-math.inf, d / scale)
        t = d / u if u > 0 else (math.copysign(math.inf, d) if d != 0 else 0.0)
        return (t, d / scale)

    def as_dict(self) -> dict:
        return {
            "comparison": self.what,
            "metric": self.metric,
            "a": self.a,
            "b": self.b,
            "expect": self.expect,
            "difference": self.diff,
            "uncertainty": self.u,
            "u_a": self.u_a,
            "u_b": self.u_b,
            "state": self.state,
        }


def verdict(comparisons: list[Comparison]) -> tuple[str, Comparison | None]:
    """The verdict on a finding from the differences it rests on, and the one that decides it.

    "does not hold" if one difference is against it beyond its uncertainty (decided by the clearest such);
    else "not resolved" if one is within its uncertainty or of unknown uncertainty (the weakest such);
    else "holds" (decided by the weakest difference: the margin the finding rests on).
    """
    if not comparisons:
        return "not checked", None
    against = [c for c in comparisons if c.state == "contradicts"]
    open_ = [c for c in comparisons if c.state == "unresolved"]
    if against:
        return "does not hold", min(against, key=Comparison.strength)
    if open_:
        return "not resolved", min(open_, key=Comparison.strength)
    return "holds", min(comparisons, key=Comparison.strength)
