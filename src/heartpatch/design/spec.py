"""The design file: its TOML schema, its outputs, and the resolved :class:`Design` (issue 17).

A *design* asks continuous questions of the patched heart. Its TOML file::

    [design]          name, title, description, base_case (a case TOML [base] starts from, e.g. the
                      calibration), seed, start_from_healthy (points start from the healthy heart's final state),
                      outputs (outputs to model besides those the questions below name)
    [base]            the patched heart: a case with [base.infarct] and [base.patch]
    [[variable]]      a design variable: key (any numeric case key, e.g. "patch.activation",
                      "patch.fiber_angle"), bounds = [lo, hi], label
    [[uncertain]]     an uncertain property: key (e.g. "infarct.kappa"), dist = "uniform" | "normal" | "lognormal",
                      bounds / mean, sd / median, sigma (see :mod:`heartpatch.design.sampling`), label
    [[objective]]     output (an output or a variable key, e.g. the activation as a cost), sense = "max" | "min";
                      the first two span the Pareto front
    [[constraint]]    output, min and/or max (e.g. "D(EDV)" min = 0: no restricted filling)
    [inverse]         minimize = a variable key, target = an output, at_least / at_most
    [sampling]        method (sobol | lhs), initial, batch, budget (runs), tolerance, candidates, sobol_n,
                      bootstrap, confidence
    [[check]]         name, label, at = {key = value, ...}: a point run directly and compared with the surrogate
                      (the paper's variants' coordinates)
    [presets.<name>]  case overrides applied to every run, and ``sampling = {...}`` overrides

An *output* is ``M`` (a metric of the point: EDV, ESV, SV, EF, SW, P (peak systolic pressure), or their field
names ``sv_ml`` ...; LV unless prefixed ``RV.``), ``FR(M)``, the fractional recovery (M - M_f) / (M_h - M_f)
against the fibrotic heart f with the point's infarct and the healthy heart h (SPEC 9), or ``D(M)`` = M - M_f.

Every run of a design is a variant of a generated study (:mod:`heartpatch.design.runner`): the healthy heart
(the base without infarct and patch), the fibrotic heart of each infarct (the base without patch) and the points.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from heartpatch.config import CaseConfig, read_toml_text, resolve_paths, validate
from heartpatch.design.sampling import Input, Space
from heartpatch.errors import ConfigError
from heartpatch.study.spec import base_case_path, deep_merge, nested, read_base_case

ALIASES = {
    "EDV": "edv_ml",
    "ESV": "esv_ml",
    "SV": "sv_ml",
    "EF": "ef",
    "SW": "sw_j",
    "P": "p_peak_mmhg",
}
METRIC_NAMES = ("edv_ml", "esv_ml", "sv_ml", "ef", "sw_j", "p_peak_mmhg")
_OUTPUT = re.compile(r"^\s*(?:(FR|D)\s*\(\s*(.+?)\s*\)|(.+?))\s*$")


# ==============================================================================================================
# Outputs
# ==============================================================================================================
@dataclass(frozen=True)
class Output:
    """A modelled output: ``kind`` "value" (M), "fr" (FR(M)) or "diff" (D(M)) of ``metric`` in ``chamber``."""

    name: str
    kind: str
    chamber: str
    metric: str

    def evaluate(self, point: dict, fibrotic: dict | None, healthy: dict | None) -> tuple[float | None, float | None]:
        """(value, numerical uncertainty) from the metrics of the point, its fibrotic and the healthy heart.

        Each argument is {chamber: {metric: value}} with ``u`` = {chamber: {metric: u or None}}; the uncertainty
        is propagated as in the study report (a sum for D, first order for FR; :mod:`heartpatch.metrics`)."""
        from heartpatch.metrics import add_uncertainties, fractional_recovery, fractional_recovery_uncertainty

        def get(m):
            return None if m is None else m["values"][self.chamber][self.metric]

        def unc(m):
            return None if m is None else (m.get("u") or {}).get(self.chamber, {}).get(self.metric)

        x = get(point)
        if self.kind == "value":
            return x, unc(point)
        f = get(fibrotic)
        if x is None or f is None:
            return None, None
        if self.kind == "diff":
            return x - f, add_uncertainties(unc(point), unc(fibrotic))
        h = get(healthy)
        if h is None:
            return None, None
        try:
            value = float(fractional_recovery(x, f, h, self.metric))
            u = fractional_recovery_uncertainty(x, f, h, unc(point), unc(fibrotic), unc(healthy))
        except ConfigError:
            return None, None
        return value, u


def parse_output(text: str, where: str = "output") -> Output:
    """``"FR(SW)"``, ``"D(EDV)"``, ``"RV.SV"``, ``"sw_j"`` -> :class:`Output` (canonical name ``FR(SW)``)."""
    m = _OUTPUT.match(str(text))
    if not m:
        raise ConfigError(f"{where}: '{text}' is not an output (e.g. SW, FR(SW), D(EDV), RV.SV)")
    fn, inner = (m.group(1), m.group(2)) if m.group(1) else (None, m.group(3))
    chamber, metric = ("LV", inner)
    if "." in inner:
        chamber, metric = inner.split(".", 1)
        chamber = chamber.upper()
        if chamber not in ("LV", "RV"):
            raise ConfigError(f"{where}: '{text}': chamber must be LV or RV")
    key = ALIASES.get(metric.upper(), metric.lower() if metric.lower() in METRIC_NAMES else None)
    if key is None:
        known = ", ".join(list(ALIASES) + list(METRIC_NAMES))
        raise ConfigError(f"{where}: '{text}': unknown metric '{metric}' (known: {known})")
    short = {v: k for k, v in ALIASES.items()}[key]
    base = short if chamber == "LV" else f"RV.{short}"
    name = base if fn is None else f"{fn}({base})"
    return Output(name, {"FR": "fr", "D": "diff", None: "value"}[fn], chamber, key)


# ==============================================================================================================
# Schema
# ==============================================================================================================
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DesignMeta(_Strict):
    """``[design]``."""

    name: str | None = None
    title: str = ""
    description: str = ""
    base_case: str | None = Field(None, description="a case TOML (relative to the design file) [base] starts from")
    seed: int = Field(0, ge=0, description="seed of the scrambled Sobol' / Latin hypercube samples")
    start_from_healthy: bool = Field(True, description="points on the healthy mesh start from its final state")
    outputs: list[str] = Field(default_factory=list, description="outputs to model besides the questions' own")


class VariableSpec(_Strict):
    """``[[variable]]``: a design variable, any numeric case key with bounds."""

    key: str
    bounds: tuple[float, float]
    label: str = ""

    @model_validator(mode="after")
    def _ordered(self):
        if not self.bounds[0] < self.bounds[1]:
            raise ValueError(f"variable '{self.key}': bounds must be [lo, hi] with lo < hi, got {list(self.bounds)}")
        return self


class UncertainSpec(_Strict):
    """``[[uncertain]]``: an uncertain property with a distribution (truncated to ``bounds``)."""

    key: str
    dist: Literal["uniform", "normal", "lognormal"]
    bounds: tuple[float, float] | None = None
    mean: float | None = None
    sd: float | None = Field(None, gt=0)
    median: float | None = Field(None, gt=0)
    sigma: float | None = Field(None, gt=0)
    label: str = ""

    @model_validator(mode="after")
    def _parameters(self):
        need = {"uniform": ("bounds",), "normal": ("mean", "sd"), "lognormal": ("median", "sigma")}[self.dist]
        missing = [k for k in need if getattr(self, k) is None]
        if missing:
            raise ValueError(f"uncertain '{self.key}': a {self.dist} distribution needs {', '.join(need)}")
        extra = {"mean", "sd", "median", "sigma"} - set(need) - {"bounds"}
        given = [k for k in sorted(extra) if getattr(self, k) is not None]
        if given:
            raise ValueError(f"uncertain '{self.key}': {', '.join(given)} do not apply to a {self.dist} distribution")
        lo, hi = self.support()
        centre = {"normal": self.mean, "lognormal": self.median}.get(self.dist)
        if not lo < hi or (centre is not None and not lo <= centre <= hi):
            raise ValueError(f"uncertain '{self.key}': bounds [{lo:g}, {hi:g}] must be ordered and hold the centre")
        if self.dist == "lognormal" and lo <= 0:
            raise ValueError(f"uncertain '{self.key}': a lognormal distribution needs bounds > 0")
        return self

    def support(self) -> tuple[float, float]:
        """The bounds, by default mean +- 3 sd (normal) or median * exp(+-3 sigma) (lognormal)."""
        import math

        if self.bounds is not None:
            return float(self.bounds[0]), float(self.bounds[1])
        if self.dist == "normal":
            return self.mean - 3 * self.sd, self.mean + 3 * self.sd
        return self.median * math.exp(-3 * self.sigma), self.median * math.exp(3 * self.sigma)


class ObjectiveSpec(_Strict):
    """``[[objective]]``."""

    output: str
    sense: Literal["max", "min"] = "max"


class ConstraintSpec(_Strict):
    """``[[constraint]]``: ``min <= output <= max``."""

    output: str
    min: float | None = None
    max: float | None = None

    @model_validator(mode="after")
    def _a_bound(self):
        if self.min is None and self.max is None:
            raise ValueError(f"constraint on '{self.output}' needs min and/or max")
        return self


class InverseSpec(_Strict):
    """``[inverse]``: the design of least ``minimize`` with ``target`` >= at_least (and/or <= at_most)."""

    minimize: str
    target: str
    at_least: float | None = None
    at_most: float | None = None

    @model_validator(mode="after")
    def _a_bound(self):
        if self.at_least is None and self.at_most is None:
            raise ValueError(f"inverse: target '{self.target}' needs at_least and/or at_most")
        return self


class SamplingSpec(_Strict):
    """``[sampling]``: the initial design, the adaptive loop and the analysis sample sizes."""

    method: Literal["sobol", "lhs"] = "sobol"
    initial: int = Field(16, ge=2, description="points of the initial space-filling design")
    batch: int = Field(4, ge=1, description="points added per adaptive round")
    budget: int = Field(32, ge=2, description="design points in all (initial + adaptive)")
    tolerance: float = Field(0.05, gt=0, description="leave-one-out RMSE / observed range of every output")
    candidates: int = Field(2048, ge=16, description="candidate points searched per adaptive pick / optimisation")
    sobol_n: int = Field(4096, ge=64, description="base sample N of the Sobol' indices (N (d + 2) evaluations)")
    bootstrap: int = Field(200, ge=10, description="bootstrap resamples of the Sobol' confidence intervals")
    confidence: float = Field(0.95, gt=0, lt=1)

    @model_validator(mode="after")
    def _budget(self):
        if self.budget < self.initial:
            raise ValueError(f"sampling.budget = {self.budget} is below sampling.initial = {self.initial}")
        return self


class CheckSpec(_Strict):
    """``[[check]]``: a point run directly and compared with the surrogate's prediction."""

    name: str
    label: str = ""
    at: dict[str, float]


class DesignFile(_Strict):
    """A whole design file (before resolution)."""

    design: DesignMeta = Field(default_factory=DesignMeta)
    base: dict[str, Any] = Field(default_factory=dict)
    variable: list[VariableSpec]
    uncertain: list[UncertainSpec] = Field(default_factory=list)
    objective: list[ObjectiveSpec] = Field(default_factory=list)
    constraint: list[ConstraintSpec] = Field(default_factory=list)
    inverse: InverseSpec | None = None
    sampling: SamplingSpec = Field(default_factory=SamplingSpec)
    check: list[CheckSpec] = Field(default_factory=list)
    presets: dict[str, dict[str, Any]] = Field(default_factory=dict)


# ==============================================================================================================
# The resolved design
# ==============================================================================================================
@dataclass(frozen=True)
class Design:
    """A validated design: the base case (base_case <- [base] <- preset), its input space and its questions."""

    name: str
    base: dict
    space: Space
    outputs: tuple[Output, ...]
    objectives: tuple[ObjectiveSpec, ...]
    constraints: tuple[ConstraintSpec, ...]
    inverse: InverseSpec | None
    sampling: SamplingSpec
    checks: tuple[CheckSpec, ...]
    title: str = ""
    description: str = ""
    seed: int = 0
    start_from_healthy: bool = True
    preset: str | None = None
    source: str = ""
    text: str = ""
    data: dict = field(default_factory=dict)

    def output(self, name: str) -> Output:
        return next(o for o in self.outputs if o.name == name)

    def case_of(self, point: dict[str, float]) -> dict:
        """The case dict of a point (the base with the point's values set)."""
        case = copy.deepcopy(self.base)
        for key, value in point.items():
            case = deep_merge(case, nested(key, value))
        return case

    def to_dict(self) -> dict:
        """What the report needs of the design (JSON-able)."""
        return {
            "name": self.name,
            "title": self.title,
            "description": self.description,
            "preset": self.preset,
            "source": self.source,
            "seed": self.seed,
            "inputs": [
                {"key": i.key, "label": i.name, "kind": i.kind, "lo": i.lo, "hi": i.hi, "nominal": i.nominal}
                | {"distribution": i.describe()}
                for i in self.space.inputs
            ],
            "outputs": [o.name for o in self.outputs],
            "sampling": self.sampling.model_dump(),
        }


def _value_at(data: dict, key: str):
    out: Any = data
    for k in key.split("."):
        if not isinstance(out, dict) or k not in out:
            return None
        out = out[k]
    return out


def _leaf_kind(key: str) -> str:
    """ "float", "integer", "other" or "unknown" (not a field: left to the validation's did-you-mean) of the case
    field ``key``."""
    import typing

    current: Any = CaseConfig
    ann: Any = None
    for part in key.split("."):
        models = [current] if isinstance(current, type) else list(getattr(current, "__args__", ()))
        models = [m for m in models if isinstance(m, type) and issubclass(m, BaseModel)]
        if len(models) != 1 or part not in models[0].model_fields:
            return "unknown"
        ann = current = models[0].model_fields[part].annotation
    args = [a for a in typing.get_args(ann) if a is not type(None)] or [ann]
    if typing.get_origin(ann) is Literal:
        args = [type(a) for a in typing.get_args(ann)]
    if all(a is int for a in args):
        return "integer"
    if any(a is float for a in args):
        return "float"
    return "other"


def _check_key(base: dict, key: str, values: tuple[float, ...], where: str) -> float | None:
    """Validate the case with ``key`` set to each of ``values`` (an unknown key or a value out of the case's own
    range is an error naming it); returns the base's value of the key (None if the base does not set it)."""
    nested(key, 0.0)  # a dotted path
    section = key.split(".")[0]
    if section == "name" or section not in CaseConfig.model_fields:
        raise ConfigError(f"{where}: '{key}' is not a case key (sections: {', '.join(CaseConfig.model_fields)})")
    if section in ("infarct", "patch") and not isinstance(base.get(section), dict):
        raise ConfigError(f"{where}: '{key}' needs a [base.{section}] section in the design's base case")
    kind = _leaf_kind(key)
    if kind == "integer":
        raise ConfigError(f"{where}: '{key}' is an integer case key; a design input must be continuous")
    if kind == "other":
        raise ConfigError(f"{where}: '{key}' is not a numeric case key (a design input is a number)")
    for v in values:
        case = validate(CaseConfig, deep_merge(base, nested(key, float(v))), source=f"{where} at {v:g}")
        value = _value_at(case.model_dump(), key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: '{key}' is not a numeric case key (its value is {value!r})")
    v = _value_at(base, key)
    return None if v is None else float(v)


def load_design(path: str | Path, preset: str | None = None) -> Design:
    """Read, validate and resolve a design TOML file."""
    path = Path(path)
    data, text = read_toml_text(path, "design", example="designs/patch_activation_fiber.toml")
    return parse_design(data, source=str(path), root=path.parent, preset=preset, text=text)


def parse_design(
    data: dict, source: str = "design", root: Path | None = None, preset: str | None = None, text: str = ""
) -> Design:
    """Validate a design dict and resolve its base case, inputs, outputs and questions."""
    spec: DesignFile = validate(DesignFile, data, source=source)
    root = Path(root) if root is not None else Path.cwd()
    meta = spec.design
    base = copy.deepcopy(spec.base)
    if preset is not None and preset not in spec.presets:
        known = ", ".join(spec.presets) or "none"
        raise ConfigError(f"{source}: --preset: no preset '{preset}' (known: {known})")
    overrides = copy.deepcopy(spec.presets.get(preset, {})) if preset else {}
    if meta.base_case is not None:  # a {resolution} in it: the calibration of the mesh the design runs on
        path = base_case_path(meta.base_case, root, base, overrides, source)
        base = deep_merge(read_base_case(path, source), base)
    sampling_over = overrides.pop("sampling", {})
    start_from = overrides.pop("start_from", meta.start_from_healthy)
    if not isinstance(start_from, bool):
        raise ConfigError(f"{source}: presets.{preset}.start_from must be true or false")
    sampling = validate(
        SamplingSpec, {**spec.sampling.model_dump(), **sampling_over}, source=f"{source}: sampling (preset {preset})"
    )
    base = resolve_paths(deep_merge(base, overrides), root)
    base.pop("name", None)
    base_case = validate(CaseConfig, base, source=f"{source}: [base]")
    if base_case.infarct is None:
        raise ConfigError(f"{source}: [base] needs an [base.infarct] (the fractional recovery is against it)")
    if base_case.patch is None:
        raise ConfigError(f"{source}: [base] needs a [base.patch] (the design varies the patch)")

    inputs, seen = [], set()
    for i, v in enumerate(spec.variable):
        where = f"{source}: variable #{i + 1}"
        if v.key in seen:
            raise ConfigError(f"{where}: '{v.key}' is given twice")
        seen.add(v.key)
        b = _check_key(base, v.key, v.bounds, where)
        nominal = b if b is not None and v.bounds[0] <= b <= v.bounds[1] else 0.5 * (v.bounds[0] + v.bounds[1])
        inputs.append(Input(v.key, *map(float, v.bounds), "variable", "uniform", {}, nominal, v.label))
    for i, u in enumerate(spec.uncertain):
        where = f"{source}: uncertain #{i + 1}"
        if u.key in seen:
            raise ConfigError(f"{where}: '{u.key}' is given twice")
        seen.add(u.key)
        lo, hi = u.support()
        _check_key(base, u.key, (lo, hi), where)
        params = {k: getattr(u, k) for k in ("mean", "sd", "median", "sigma") if getattr(u, k) is not None}
        inp = Input(u.key, lo, hi, "uncertain", u.dist, params, float("nan"), u.label)
        inputs.append(Input(u.key, lo, hi, "uncertain", u.dist, params, inp.median(), u.label))
    space = Space(tuple(inputs))
    if not space.variable_index():
        raise ConfigError(f"{source}: a design needs at least one [[variable]]")

    outputs: dict[str, Output] = {}

    def out(name: str, where: str, variable_ok: bool = False) -> str:
        if variable_ok and name in space.keys:
            return name
        o = parse_output(name, f"{source}: {where}")
        outputs.setdefault(o.name, o)
        return o.name

    for i, name in enumerate(meta.outputs):
        out(name, f"design.outputs #{i + 1}")
    objectives = tuple(
        ObjectiveSpec(output=out(o.output, f"objective #{i + 1}", True), sense=o.sense)
        for i, o in enumerate(spec.objective)
    )
    constraints = tuple(
        c.model_copy(update={"output": out(c.output, f"constraint #{i + 1}")}) for i, c in enumerate(spec.constraint)
    )
    inverse = spec.inverse
    if inverse is not None:
        if inverse.minimize not in [space.keys[k] for k in space.variable_index()]:
            raise ConfigError(
                f"{source}: inverse.minimize = '{inverse.minimize}' must be a design variable "
                f"({', '.join(space.keys[k] for k in space.variable_index())})"
            )
        inverse = inverse.model_copy(update={"target": out(inverse.target, "inverse.target")})
    if not outputs:
        raise ConfigError(f"{source}: nothing to model: give outputs, an [[objective]], [[constraint]] or [inverse]")
    checks = []
    for c in spec.check:
        for key in c.at:
            if key not in space.keys:
                raise ConfigError(f"{source}: check '{c.name}': '{key}' is not an input ({', '.join(space.keys)})")
            k = space.index(key)
            if not space.lo[k] <= c.at[key] <= space.hi[k]:
                raise ConfigError(f"{source}: check '{c.name}': {key} = {c.at[key]:g} is outside its bounds")
        checks.append(c)
    return Design(
        name=meta.name or Path(source).stem,
        base=base,
        space=space,
        outputs=tuple(outputs.values()),
        objectives=objectives,
        constraints=constraints,
        inverse=inverse,
        sampling=sampling,
        checks=tuple(checks),
        title=meta.title,
        description=meta.description,
        seed=meta.seed,
        start_from_healthy=start_from,
        preset=preset,
        source=source,
        text=text,
        data=data,
    )
