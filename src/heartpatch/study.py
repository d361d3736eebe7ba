"""Studies: one base case, many variants, run as a sweep (SPEC section 10).

A *study* is a TOML file::

    [study]                       name, title, healthy (the healthy case of the fractional recovery), base_case
                                  (a case TOML that [base] starts from, e.g. the stored calibration),
                                  fiber_stretch (variants pictured at t = fiber_stretch_time * T), groups (titles)
    [base]                        a case (the sections of :class:`heartpatch.config.CaseConfig`)
    [variants.<name>]             label, group, reference, extends, paper, and case overrides
                                  (``patch = { kind = "transmural", activation = 0.1 }``, ``patch.fibers = "native"``)
    [grid] / [[grid]]             a cartesian product: ``"patch.activation" = [0.1, 0.5]`` (quoted dotted keys are
                                  the axes), with prefix, group, reference, extends and fixed case overrides
    [presets.<preset>]            case overrides applied last, to every variant (``--preset quick``); with
                                  ``start_from = false`` every variant starts from rest
    [cluster]                     a dask-jobqueue SLURM cluster for ``--scheduler slurm``

A variant's case is ``base_case <- base <- the variant it extends (recursively) <- its own overrides <- the preset``, each
step a deep merge of dicts (:func:`deep_merge`). ``reference`` names the comparable fibrotic case of the
fractional recovery FR = (X - X_f) / (X_h - X_f) (SPEC 9; thinned variants against the thinned fibrotic heart);
``paper`` holds the paper's LV values (Table 3) for comparison. The built-in ``paper`` study
(``data/studies/paper.toml``) holds the 22 variants of SPEC 10.

The runner (:func:`run_study`) runs every variant as an independent process (``python -m heartpatch.study``,
optionally under ``mpiexec -n M``), ``jobs`` at a time on this machine or on a Dask distributed cluster. Results
live in ``DIR/variants/<name>/``; a variant is computed in ``DIR/variants/<name>.tmp-<case hash>/`` and renamed
into place only when complete (with its ``variant.json`` record, which carries the hash of its resolved
configuration and the package version), so a directory without a valid record is never read, a re-run skips
every variant whose record matches (cached) and an interrupted variant resumes from its own checkpoint.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
import traceback
import uuid
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator

from heartpatch.config import CaseConfig, closest, validate
from heartpatch.errors import ConfigError, HeartpatchError
from heartpatch.output import atomic_write_json

VARIANTS_DIR = "variants"
RECORD = "variant.json"
STATUS = "status.json"
ERROR = "error.json"
JOB = "job.json"
LOG = "run.log"
STUDY_JSON = "study.json"
RUN_JSON = "run.json"

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class StudyFailedError(HeartpatchError):
    """Some variants of a study failed (the others finished); their messages are in the results table."""

    exit_code = 1


# ==============================================================================================================
# Schema of a study file
# ==============================================================================================================
class PaperValues(BaseModel):
    """The paper's LV values of one variant (its Table 3): SV [mL], SW [J], EF [-], peak systolic pressure [mmHg].

    The table has no EDV; ``edv_ml`` = SV / EF is derived from it.
    """

    model_config = ConfigDict(extra="forbid")

    sv_ml: float = Field(gt=0)
    sw_j: float
    ef: float = Field(gt=0, lt=1)
    p_peak_mmhg: float = Field(gt=0)

    @property
    def edv_ml(self) -> float:
        return self.sv_ml / self.ef

    def metrics(self) -> dict[str, float]:
        """LV metrics keyed like :class:`heartpatch.metrics.VentricleMetrics` (EDV derived)."""
        return {**self.model_dump(), "edv_ml": self.edv_ml}


class _VariantMeta(BaseModel):
    model_config = ConfigDict(extra="forbid")

    label: str | None = Field(None, description="display name (default: the variant's name)")
    group: str | list[str] = Field("other", description="figure group(s); the first is the variant's own group")
    reference: str | None = Field(None, description="the comparable fibrotic variant of the fractional recovery")
    extends: str | None = Field(None, description="start from this variant's case instead of [base]")
    start_from: str | None = Field(
        None, description="start the heartbeat from this variant's final state (same mesh) instead of from rest"
    )
    paper: PaperValues | None = None


CASE_SECTIONS = tuple(k for k in CaseConfig.model_fields if k != "name")
"""Case sections a variant may override (the variant's name is its case name)."""

VariantSpec = create_model(
    "VariantSpec",
    __base__=_VariantMeta,
    __doc__="``[variants.<name>]``: meta keys plus overrides of any case section (dicts, deep-merged).",
    **{k: (dict[str, Any] | None, None) for k in CASE_SECTIONS},
)

GridSpec = create_model(
    "GridSpec",
    __base__=VariantSpec,
    __doc__="``[grid]``: a variant template plus axes (quoted dotted keys -> lists of values).",
    prefix=(str, Field("grid", description="prefix of the generated variant names")),
    axes=(dict[str, list], Field(default_factory=dict)),
)


class StudyMeta(BaseModel):
    """``[study]``."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = None
    title: str = ""
    description: str = ""
    healthy: str | None = Field(None, description="the healthy variant of the fractional recovery")
    fiber_stretch: list[str] = Field(default_factory=list, description="variants pictured at fiber_stretch_time")
    fiber_stretch_time: float = Field(0.2, ge=0.0, lt=1.0, description="fraction of the period T")
    groups: dict[str, str] = Field(default_factory=dict, description="group name -> figure title")
    base_case: str | None = Field(
        None, description="a case TOML (relative to the study file) that [base] starts from, e.g. the calibration"
    )


class ClusterConfig(BaseModel):
    """``[cluster]``: a dask-jobqueue SLURM cluster (``--scheduler slurm``); one variant per worker at a time."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["slurm"] = "slurm"
    jobs: int = Field(2, ge=1, description="SLURM jobs (dask workers) to start")
    cores: int = Field(2, ge=1, description="CPUs per SLURM job (>= --ranks-per-job)")
    memory: str = "8GB"
    walltime: str = "04:00:00"
    queue: str | None = None
    account: str | None = None
    job_extra_directives: list[str] = Field(default_factory=list)
    job_script_prologue: list[str] = Field(default_factory=list, description="e.g. activating the venv")


class StudyFile(BaseModel):
    """A whole study file (before variant resolution)."""

    model_config = ConfigDict(extra="forbid")

    study: StudyMeta = Field(default_factory=StudyMeta)
    base: dict[str, Any] = Field(default_factory=dict)
    variants: dict[str, dict[str, Any]] = Field(default_factory=dict, description="each a VariantSpec")
    grid: list[dict[str, Any]] = Field(default_factory=list, description="each a GridSpec")
    presets: dict[str, dict[str, Any]] = Field(default_factory=dict)
    cluster: ClusterConfig | None = None

    @field_validator("grid", mode="before")
    @classmethod
    def _grid_table_or_array(cls, v):
        """``[grid]`` (one table) or ``[[grid]]`` (several); quoted dotted keys are the axes."""
        tables = [v] if isinstance(v, dict) else list(v)
        out = []
        for t in tables:
            if not isinstance(t, dict):
                out.append(t)
                continue
            t = dict(t)
            axes = dict(t.pop("axes", {}) or {})
            axes.update({k: t.pop(k) for k in [k for k in t if "." in k]})
            out.append({**t, "axes": axes})
        return out


# ==============================================================================================================
# Merging and grids
# ==============================================================================================================
def deep_merge(base: dict, override: dict) -> dict:
    """``base`` updated by ``override``: nested dicts are merged key by key, anything else is replaced.

    Neither input is modified; the result shares no mutable values with them.
    """
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def nested(path: str, value: Any) -> dict:
    """``nested("patch.activation", 0.5) == {"patch": {"activation": 0.5}}``."""
    keys = path.split(".")
    if not all(keys):
        raise ConfigError(f"grid axis '{path}': a dotted path like 'patch.activation' is needed")
    out: Any = value
    for k in reversed(keys):
        out = {k: out}
    return out


def _format_value(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:g}"
    return re.sub(r"[^A-Za-z0-9_.\-]+", "-", str(v)).strip("-") or "x"


def expand_grid(axes: dict[str, list], prefix: str = "grid") -> list[tuple[str, str, dict]]:
    """The cartesian product of ``axes`` as (name, label, overrides), the first axis varying slowest.

    ``expand_grid({"patch.activation": [0.1, 0.5], "patch.fibers": ["native"]}, "act")`` gives
    ``act_activation-0.1_fibers-native`` ({patch: {activation: 0.1, fibers: native}}) and
    ``act_activation-0.5_fibers-native``.
    """
    if not axes:
        raise ConfigError(f"grid '{prefix}' has no axes (quoted dotted keys such as \"patch.activation\" = [...])")
    for path, values in axes.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"grid '{prefix}': axis '{path}' needs a non-empty list of values")
    short = [p.split(".")[-1] for p in axes]
    keys = short if len(set(short)) == len(short) else [p.replace(".", "-") for p in axes]
    out = []
    for combo in itertools.product(*axes.values()):
        overrides: dict = {}
        for path, v in zip(axes, combo, strict=True):
            overrides = deep_merge(overrides, nested(path, v))
        name = "_".join([prefix] + [f"{k}-{_format_value(v)}" for k, v in zip(keys, combo, strict=True)])
        label = f"{prefix}: " + ", ".join(f"{k} = {v}" for k, v in zip(keys, combo, strict=True))
        out.append((name, label, overrides))
    return out


# ==============================================================================================================
# Resolved study
# ==============================================================================================================
@dataclass(frozen=True)
class VariantTraits:
    """What the findings check needs to know of a variant's heart (SPEC 4, 5).

    ``morphology``: None (no infarct), "acute" or "thinned"; ``patch``: None, "transmural" or "surface";
    ``activation`` (multiplier of the healthy alpha), ``stiffness`` (multiplier of the native b_ab) and ``fibers``
    ("native", "circumferential", "longitudinal"; "epicardial" for a surface patch) of the patch.
    """

    morphology: str | None = None
    patch: str | None = None
    activation: float | None = None
    stiffness: float | None = None
    fibers: str | None = None

    @classmethod
    def of(cls, case: CaseConfig) -> VariantTraits:
        inf, p = case.infarct, case.patch
        if p is None:
            return cls(morphology=None if inf is None else inf.morphology)
        return cls(inf.morphology, p.kind, p.activation, p.stiffness, p.fiber_orientation)


def variant_hash(config: dict, start_hash: str | None = None) -> str:
    """Hash of a variant's whole resolved case (its name excepted) and the package version: the cache key.

    A variant that starts from another one's final state (``start_from``) also hashes that variant's hash, so a
    change of the start state recomputes it.
    """
    import heartpatch

    data = {k: v for k, v in config.items() if k != "name"}
    start = {} if start_hash is None else {"start": start_hash}
    text = json.dumps({"case": data, "version": heartpatch.__version__, **start}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def mesh_key(config: dict) -> str:
    """What decides the mesh and the discretisation of a variant's heart: variants with the same key can start
    from each other's states (checkpoints are matched by dof coordinates). A thinned infarct and a surface patch
    change the mesh, so their sections count."""
    inf, patch = config.get("infarct"), config.get("patch")
    mesh_changing = {
        "infarct": inf if inf is not None and inf.get("morphology") == "thinned" else None,
        "patch": patch if patch is not None and patch.get("kind") == "surface" else None,
    }
    if mesh_changing["patch"] is not None:
        mesh_changing["infarct"] = inf
    key = {"geometry": config["geometry"], "degree": config["numerics"]["degree"],
           "mode": config["heartbeat"]["mode"], **mesh_changing}  # fmt: skip
    return json.dumps(key, sort_keys=True)


@dataclass(frozen=True)
class Variant:
    """One resolved variant: its case (``data`` as merged, ``config`` as validated), groups and references."""

    name: str
    label: str
    groups: tuple[str, ...]
    reference: str | None
    data: dict
    config: dict
    traits: VariantTraits
    case_hash: str
    paper: PaperValues | None = None
    start_from: str | None = None
    start_hash: str | None = None

    @property
    def group(self) -> str:
        return self.groups[0]

    @property
    def hash(self) -> str:
        return variant_hash(self.config, self.start_hash)

    def case(self) -> CaseConfig:
        return validate(CaseConfig, self.data, source=f"variant '{self.name}'")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["paper"] = None if self.paper is None else self.paper.model_dump()
        d["hash"] = self.hash
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Variant:
        paper = None if d.get("paper") is None else PaperValues(**d["paper"])
        return cls(d["name"], d["label"], tuple(d["groups"]), d.get("reference"), d["data"], d["config"],
                   VariantTraits(**d["traits"]), d["case_hash"], paper, d.get("start_from"),
                   d.get("start_hash"))  # fmt: skip


@dataclass(frozen=True)
class Study:
    """A resolved study: its variants in file order (grids after the named variants)."""

    name: str
    variants: dict[str, Variant]
    title: str = ""
    description: str = ""
    healthy: str | None = None
    groups: dict[str, str] = field(default_factory=dict)
    fiber_stretch: tuple[str, ...] = ()
    fiber_stretch_time: float = 0.2
    preset: str | None = None
    presets: tuple[str, ...] = ()
    source: str = ""
    text: str = ""
    cluster: ClusterConfig | None = None

    def select(self, only: list[str] | None) -> Study:
        """The study restricted to the variants ``only`` (all if empty); unknown names are a ConfigError."""
        if not only:
            return self
        for n in only:
            if n not in self.variants:
                raise ConfigError(_unknown(n, self.variants, f"--only: study '{self.name}' has no variant"))
        return dataclasses.replace(self, variants={n: v for n, v in self.variants.items() if n in only})

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("variants", "cluster")}
        d["fiber_stretch"], d["presets"] = list(self.fiber_stretch), list(self.presets)
        d["cluster"] = None if self.cluster is None else self.cluster.model_dump()
        d["variants"] = [v.to_dict() for v in self.variants.values()]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Study:
        variants = {v["name"]: Variant.from_dict(v) for v in d["variants"]}
        cluster = None if d.get("cluster") is None else ClusterConfig(**d["cluster"])
        return cls(d["name"], variants, d.get("title", ""), d.get("description", ""), d.get("healthy"),
                   d.get("groups", {}), tuple(d.get("fiber_stretch", ())), d.get("fiber_stretch_time", 0.2),
                   d.get("preset"), tuple(d.get("presets", ())), d.get("source", ""), d.get("text", ""),
                   cluster)  # fmt: skip


def _unknown(name: str, known, what: str) -> str:
    guess = closest(name, known)
    hint = f"; did you mean '{guess}'?" if guess else ""
    return f"{what} '{name}'{hint} (known: {', '.join(known) or 'none'})"


def validate_variants(study: Study) -> None:
    """Check every variant's case as ``heartpatch run`` would (:func:`heartpatch.validation.validate_case`: timing,
    activation table, geometry or mesh file and its tags, infarct and patch placement), before anything runs;
    the problems of all variants are reported together."""
    from heartpatch.validation import validate_case

    problems = []
    for v in study.variants.values():
        try:
            validate_case(v.case(), "run")
        except HeartpatchError as exc:
            problems.append(f"variant '{v.name}': " + str(exc).replace("\n", "\n  "))
    if problems:
        raise ConfigError(f"{len(problems)} of {len(study.variants)} variants of study '{study.name}' are invalid:\n"
                          + "\n".join(problems))  # fmt: skip


def builtin_studies() -> list[str]:
    """Names of the studies shipped in ``heartpatch/data/studies``."""
    root = resources.files("heartpatch") / "data" / "studies"
    return sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))


def study_path(name_or_path: str | Path) -> Path:
    """The TOML file of a study given by path or by the name of a built-in study."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if str(name_or_path) in builtin_studies():
        return Path(str(resources.files("heartpatch") / "data" / "studies" / f"{name_or_path}.toml"))
    raise ConfigError(_unknown(str(name_or_path), builtin_studies(), "no study file or built-in study"))


def load_study(name_or_path: str | Path, preset: str | None = None) -> Study:
    """Read, validate and resolve a study (a TOML path or a built-in name such as ``"paper"``)."""
    path = study_path(name_or_path)
    text = path.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    return parse_study(data, source=str(path), root=path.parent, preset=preset, text=text)


def _resolve_paths(data: dict, root: Path) -> dict:
    """Relative ``geometry.path`` and ``activation.table`` are taken relative to the study file."""
    for section, key in (("geometry", "path"), ("activation", "table")):
        sec = data.get(section)
        if isinstance(sec, dict) and isinstance(sec.get(key), str) and not Path(sec[key]).is_absolute():
            sec[key] = str((root / sec[key]).resolve())
    return data


def read_base_case(path: Path, source: str) -> dict:
    """The case TOML of ``[study] base_case`` as a dict (its relative paths taken relative to itself)."""
    if not path.is_file():
        raise ConfigError(f"{source}: study.base_case: file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: study.base_case {path}: invalid TOML: {exc}") from None
    data = _resolve_paths(data, path.parent)
    validate(CaseConfig, copy.deepcopy(data), source=f"{source}: study.base_case {path}")
    data.pop("name", None)
    return data


def _overrides(spec) -> dict:
    return {k: getattr(spec, k) for k in CASE_SECTIONS if getattr(spec, k) is not None}


def parse_study(data: dict, source: str = "study", root: Path | None = None, preset: str | None = None,
                text: str = "") -> Study:  # fmt: skip
    """Validate a study dict and resolve every variant's case (see the module docstring for the rules)."""
    spec: StudyFile = validate(StudyFile, data, source=source)
    root = Path(root) if root is not None else Path.cwd()
    meta = spec.study
    # one at a time, so that a misspelt key is reported as variants.<name>.<key> with a suggestion
    specs = {n: validate(VariantSpec, t, source=f"{source}: [variants.{n}]") for n, t in spec.variants.items()}
    grids = [validate(GridSpec, t, source=f"{source}: [grid] #{i + 1}") for i, t in enumerate(spec.grid)]
    generated: dict[str, tuple[str, Any, dict]] = {}
    for g in grids:
        for name, label, axis_overrides in expand_grid(g.axes, g.prefix):
            if name in specs or name in generated:
                raise ConfigError(f"{source}: grid variant '{name}' is defined twice")
            generated[name] = (label, g, axis_overrides)
    if preset is not None and preset not in spec.presets:
        raise ConfigError(_unknown(preset, spec.presets, f"{source}: --preset: no preset"))
    preset_overrides = dict(spec.presets.get(preset, {})) if preset else {}
    # a preset may set start_from = false: every variant then starts from rest (e.g. a fixed budget of cycles,
    # where variants with different histories would not compare like with like)
    use_starts = preset_overrides.pop("start_from", True)
    if not isinstance(use_starts, bool):
        raise ConfigError(f"{source}: presets.{preset}.start_from must be true or false, got {use_starts!r}")
    base = spec.base
    if meta.base_case is not None:
        base = deep_merge(read_base_case(root / meta.base_case, source), base)

    def overrides_of(name: str, chain: tuple[str, ...]) -> dict:
        """Case overrides of ``name`` including those of the variants it extends (base excluded)."""
        if name in chain:
            raise ConfigError(f"{source}: variants extend each other in a cycle: {' -> '.join(chain + (name,))}")
        if name in generated:
            _, s, axis = generated[name]
            own = deep_merge(_overrides(s), axis)
        elif name in specs:
            s = specs[name]
            own = _overrides(s)
        else:
            raise ConfigError(_unknown(name, list(specs) + list(generated), f"{source}: '{chain[-1]}' extends unknown variant"))
        parent = overrides_of(s.extends, chain + (name,)) if s.extends else {}
        return deep_merge(parent, own)

    variants: dict[str, Variant] = {}
    for name in list(specs) + list(generated):
        if not _NAME.match(name) or any(tag in name for tag in (".tmp-", ".old-", ".failed")):
            raise ConfigError(
                f"{source}: variant name '{name}' must start with a letter or digit and use only letters, digits, "
                "'_', '-' and '.' (it names a directory)"
            )
        label, s, _ = generated[name] if name in generated else (specs[name].label, specs[name], None)
        merged = deep_merge(base, overrides_of(name, ()))
        merged = deep_merge(merged, preset_overrides)
        merged["name"] = name
        merged = _resolve_paths(merged, root)
        case = validate(CaseConfig, merged, source=f"{source}: variant '{name}'")
        from heartpatch.run import case_hash

        groups = (s.group,) if isinstance(s.group, str) else tuple(s.group)
        if not groups:
            raise ConfigError(f"{source}: variant '{name}': group needs at least one name")
        variants[name] = Variant(
            name=name,
            label=label or name,
            groups=groups,
            reference=s.reference,
            data=merged,
            config=case.model_dump(mode="json"),
            traits=VariantTraits.of(case),
            case_hash=case_hash(case),
            paper=s.paper,
        )
    starts = {n: specs[n].start_from if n in specs else generated[n][1].start_from for n in variants}
    variants = _resolve_starts(variants, starts if use_starts else {}, source)
    for v in variants.values():
        if v.reference is not None and v.reference not in variants:
            raise ConfigError(_unknown(v.reference, variants, f"{source}: variant '{v.name}': reference"))
        if v.reference == v.name:
            raise ConfigError(f"{source}: variant '{v.name}' cannot be its own reference")
    if meta.healthy is not None and meta.healthy not in variants:
        raise ConfigError(_unknown(meta.healthy, variants, f"{source}: study.healthy"))
    for n in meta.fiber_stretch:
        if n not in variants:
            raise ConfigError(_unknown(n, variants, f"{source}: study.fiber_stretch"))
    return Study(
        name=meta.name or Path(source).stem,
        variants=variants,
        title=meta.title,
        description=meta.description,
        healthy=meta.healthy,
        groups=dict(meta.groups),
        fiber_stretch=tuple(meta.fiber_stretch),
        fiber_stretch_time=meta.fiber_stretch_time,
        preset=preset,
        presets=tuple(spec.presets),
        source=source,
        text=text,
        cluster=spec.cluster,
    )


def _resolve_starts(variants: dict[str, Variant], starts: dict[str, str | None], source: str) -> dict[str, Variant]:
    """Check every ``start_from`` (a known variant, the same mesh, no cycle) and fill in the start hashes."""
    for name, start in starts.items():
        if start is None:
            continue
        if start not in variants:
            raise ConfigError(_unknown(start, variants, f"{source}: variant '{name}': start_from"))
        if mesh_key(variants[name].config) != mesh_key(variants[start].config):
            raise ConfigError(
                f"{source}: variant '{name}': start_from = '{start}' needs the same mesh and discretisation "
                "(geometry, numerics.degree, heartbeat.mode; a thinned infarct or a surface patch changes the mesh)"
            )
    resolved: dict[str, Variant] = {}

    def resolve(name: str, chain: tuple[str, ...]) -> Variant:
        if name in resolved:
            return resolved[name]
        if name in chain:
            raise ConfigError(f"{source}: variants start from each other in a cycle: {' -> '.join(chain + (name,))}")
        v = variants[name]
        start = starts.get(name)
        if start is not None:
            s = resolve(start, chain + (name,))
            v = dataclasses.replace(v, start_from=start, start_hash=s.hash,
                                    case_hash=hashlib.sha256(f"{v.case_hash}:{s.hash}".encode()).hexdigest()[:16])
        resolved[name] = v
        return v

    for name in variants:
        resolve(name, ())
    return {n: resolved[n] for n in variants}


# ==============================================================================================================
# The result store: DIR/variants/<name>/ (finished), <name>.tmp-<case hash>/ (in progress), <name>.failed.json
# ==============================================================================================================
def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def finished_record(out: str | Path, name: str) -> dict | None:
    """The ``variant.json`` record of a finished variant, or None (missing, half-written or not a result)."""
    d = Path(out) / VARIANTS_DIR / name
    rec = _read_json(d / RECORD)
    if rec is None or rec.get("name") != name or not (d / "metrics.json").is_file():
        return None
    return rec


def failure_record(out: str | Path, name: str) -> dict | None:
    """The failure record ``variants/<name>.failed.json`` of the last failed attempt, or None."""
    return _read_json(Path(out) / VARIANTS_DIR / f"{name}.failed.json")


def work_dir(out: str | Path, variant: Variant) -> Path:
    """Where ``variant`` is computed (and resumed after an interruption): ``variants/<name>.tmp-<case hash>``."""
    return Path(out) / VARIANTS_DIR / f"{variant.name}.tmp-{variant.case_hash}"


def _cycles_done(directory: Path) -> int | None:
    """Cycles in a variant directory's checkpoint (None without one)."""
    if not (directory / "checkpoint.npz").is_file():
        return None
    from heartpatch.checkpoint import read_state

    return int(read_state(directory / "checkpoint.npz").get("cycles_done", 0))


def _can_continue(directory: Path, max_cycles: int) -> bool:
    """A run of the same physics in ``directory`` can be continued: it has not done more cycles than allowed."""
    done = _cycles_done(directory)
    return done is not None and done <= max_cycles


def plan_study(study: Study, out: str | Path) -> dict[str, str]:
    """What a run would do with each variant: "cached", "resume" (continue an unfinished or shorter run of the
    same physics from its checkpoint) or "run" (from the start)."""
    plan = {}
    for v in study.variants.values():
        rec = finished_record(out, v.name)
        max_cycles = v.config["heartbeat"]["max_cycles"]
        if rec is not None and rec.get("hash") == v.hash:
            plan[v.name] = "cached"
        elif _can_continue(work_dir(out, v), max_cycles) or (
            rec is not None and rec.get("case_hash") == v.case_hash
            and _can_continue(Path(out) / VARIANTS_DIR / v.name, max_cycles)
        ):  # fmt: skip
            plan[v.name] = "resume"
        else:
            plan[v.name] = "run"
    return plan


def write_study_json(study: Study, out: str | Path) -> Path:
    """The resolved study (every variant's case, hash, groups, references, paper values) for the report."""
    return atomic_write_json(Path(out) / STUDY_JSON, study.to_dict())


def read_study_json(out: str | Path) -> Study:
    """The study a results directory was computed for (see :func:`write_study_json`)."""
    path = Path(out) / STUDY_JSON
    d = _read_json(path)
    if d is None:
        raise ConfigError(f"{out} is not a study results directory (no readable {STUDY_JSON})")
    return Study.from_dict(d)


# ==============================================================================================================
# One variant in its own process
# ==============================================================================================================
def make_job(variant: Variant, out: str | Path, ranks: int = 1) -> dict:
    """Everything a worker needs to compute ``variant`` (JSON-able, so it can travel to a Dask worker)."""
    return {
        "name": variant.name,
        "label": variant.label,
        "data": variant.data,
        "hash": variant.hash,
        "case_hash": variant.case_hash,
        "max_cycles": variant.config["heartbeat"]["max_cycles"],
        "variants_dir": str((Path(out) / VARIANTS_DIR).resolve()),
        "ranks": int(ranks),
        "start_from": variant.start_from,
        "restart": None if variant.start_from is None
        else str((Path(out) / VARIANTS_DIR / variant.start_from / "checkpoint.npz").resolve()),
    }


def worker_command(job_file: Path, ranks: int = 1) -> list[str]:
    """``python -m heartpatch.study --worker JOB`` (under the venv's ``mpiexec -n ranks`` if ranks > 1)."""
    cmd = [sys.executable, "-m", "heartpatch.study", "--worker", str(job_file)]
    if ranks > 1:
        mpiexec = Path(sys.executable).parent / "mpiexec"
        if not mpiexec.exists():
            found = shutil.which("mpiexec")
            if found is None:
                raise ConfigError(f"--ranks-per-job {ranks} needs mpiexec (not found next to {sys.executable})")
            mpiexec = Path(found)
        cmd = [str(mpiexec), "-n", str(ranks), *cmd]
    return cmd


def _publish(tmp: Path, final: Path) -> None:
    """Move a complete work directory into place; an old result is moved aside first, then deleted."""
    old = None
    if final.exists():
        old = final.with_name(f"{final.name}.old-{uuid.uuid4().hex[:8]}")
        final.rename(old)
    tmp.rename(final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _error_message(tmp: Path, rc: int) -> str:
    err = _read_json(tmp / ERROR)
    if err is not None:
        return f"{err.get('type', 'Error')}: {err.get('message', '')}".strip()
    try:
        tail = (tmp / LOG).read_text().strip().splitlines()[-3:]
    except OSError:
        tail = []
    return f"worker exited with code {rc}" + (": " + " | ".join(tail) if tail else "")


def execute_job(job: dict, stop: threading.Event | None = None, on_start=None) -> dict:
    """Compute one variant in a child process and publish it atomically; returns its outcome.

    The work directory ``<name>.tmp-<case hash>`` survives a crash or an interruption, and the next attempt
    resumes from its checkpoint (:func:`heartpatch.run.run_case` with ``resume=True``). If the previous
    finished result has the same physics (only the cycle budget or the output times changed), the attempt starts
    from a copy of it. Runs in a thread of the local runner or in a Dask worker (no shared state but the files).

    Returns ``{"name", "state": "done" | "failed" | "interrupted", "seconds", "message"}``.
    """
    name = job["name"]
    vdir = Path(job["variants_dir"])
    vdir.mkdir(parents=True, exist_ok=True)
    final = vdir / name
    tmp = vdir / f"{name}.tmp-{job['case_hash']}"
    for stale in vdir.glob(f"{name}.tmp-*"):
        if stale != tmp and stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
    if tmp.exists() and (tmp / "checkpoint.npz").is_file() and not _can_continue(tmp, job["max_cycles"]):
        shutil.rmtree(tmp)  # it ran more cycles than now allowed: a fresh run is what this configuration gives
    if not tmp.exists():
        rec = finished_record(vdir.parent, name)
        if rec is not None and rec.get("case_hash") == job["case_hash"] and _can_continue(final, job["max_cycles"]):
            shutil.copytree(final, tmp, ignore=shutil.ignore_patterns(RECORD))
        else:
            tmp.mkdir()
    for f in (ERROR, STATUS, RECORD):
        (tmp / f).unlink(missing_ok=True)
    atomic_write_json(tmp / JOB, job)
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    t0 = time.perf_counter()
    with open(tmp / LOG, "a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(worker_command(tmp / JOB, job['ranks']))}\n")
        log.flush()
        proc = subprocess.Popen(worker_command(tmp / JOB, job["ranks"]), stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, start_new_session=True)  # fmt: skip
        if on_start is not None:
            on_start(name, proc)
        rc = proc.wait()
    seconds = time.perf_counter() - t0
    if stop is not None and stop.is_set():
        return {"name": name, "state": "interrupted", "seconds": seconds, "message": "interrupted"}
    if rc == 0 and (tmp / "metrics.json").is_file():
        import heartpatch

        record = {
            "name": name,
            "label": job["label"],
            "hash": job["hash"],
            "case_hash": job["case_hash"],
            "heartpatch_version": heartpatch.__version__,
            "wall_seconds": seconds,
            "ranks": job["ranks"],
            "host": os.uname().nodename,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        atomic_write_json(tmp / RECORD, record)
        (tmp / STATUS).unlink(missing_ok=True)
        _publish(tmp, final)
        (vdir / f"{name}.failed.json").unlink(missing_ok=True)
        return {"name": name, "state": "done", "seconds": seconds, "message": ""}
    message = _error_message(tmp, rc)
    atomic_write_json(vdir / f"{name}.failed.json", {
        "name": name, "hash": job["hash"], "message": message, "returncode": rc, "log": str(tmp / LOG),
        "wall_seconds": seconds, "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
    })  # fmt: skip
    return {"name": name, "state": "failed", "seconds": seconds, "message": message}


class _StatusFile:
    """The worker's progress (stage, cycle, phase) in ``status.json``, rewritten at most once a second."""

    def __init__(self, path: Path, active: bool, max_cycles: int):
        self.path, self.active, self.max_cycles = path, active, max_cycles
        self.state = {"stage": "starting", "cycle": 0, "max_cycles": max_cycles, "phase": "", "started": time.time()}
        self._last = 0.0
        self._lock = threading.Lock()

    def update(self, force: bool = True, **kw) -> None:
        with self._lock:
            self.state.update(kw)
            now = time.monotonic()
            if self.active and (force or now - self._last > 1.0):
                self._last = now
                atomic_write_json(self.path, self.state)

    def progress(self, k: int, t: float, phase: str) -> None:
        """run_case's progress callback: cycle index k (from 0), time t [s], phase label."""
        self.update(force=False, stage="running", cycle=k + 1, phase=phase)


def worker_main(job_file: str | Path) -> int:
    """Entry point of a variant's process: run its case in its work directory; errors go to ``error.json``."""
    from mpi4py import MPI

    from heartpatch.run import run_case

    job_file = Path(job_file)
    tmp = job_file.parent
    comm = MPI.COMM_WORLD
    job = json.loads(job_file.read_text())
    status = _StatusFile(tmp / STATUS, comm.rank == 0, int(job["data"].get("heartbeat", {}).get("max_cycles", 0)))
    try:
        cfg = validate(CaseConfig, job["data"], source=f"variant '{job['name']}'")
        status.update(stage="building", max_cycles=cfg.heartbeat.max_cycles)
        run_case(cfg, tmp, comm, restart=job.get("restart"), resume=True, progress=status.progress)
        return 0
    except BaseException as exc:  # every failure is recorded for the study table
        if comm.rank == 0:
            user = isinstance(exc, HeartpatchError)
            atomic_write_json(tmp / ERROR, {
                "type": type(exc).__name__,
                "message": str(exc) if user or str(exc) else repr(exc),
                "traceback": None if user else traceback.format_exc(),
            })  # fmt: skip
        traceback.print_exc()
        if isinstance(exc, KeyboardInterrupt):
            return 130
        if isinstance(exc, HeartpatchError):
            return exc.exit_code
        if comm.size > 1:
            comm.Abort(1)
        return 1


# ==============================================================================================================
# The sweep
# ==============================================================================================================
@dataclass
class VariantState:
    """What the progress display shows of one variant."""

    name: str
    label: str
    group: str
    state: str = "queued"  # queued | running | done | failed | cached | interrupted
    detail: str = ""
    seconds: float | None = None
    message: str = ""
    started: float | None = None


_STYLE = {"queued": "dim", "running": "bold blue", "done": "green", "cached": "cyan", "failed": "bold red",
          "interrupted": "yellow"}  # fmt: skip


def progress_table(states: dict[str, VariantState], title: str = ""):
    """The rich table of every variant's state."""
    from rich.table import Table

    table = Table(title=title, expand=False)
    for col in ("variant", "group", "state", "progress", "time"):
        table.add_column(col, no_wrap=col != "progress")
    for s in states.values():
        secs = s.seconds if s.seconds is not None else (time.time() - s.started if s.started else None)
        detail = s.message[:90] if s.state == "failed" else s.detail
        table.add_row(s.label, s.group, f"[{_STYLE.get(s.state, '')}]{s.state}[/]", detail,
                      "" if secs is None else f"{secs:6.0f} s")  # fmt: skip
    return table


def _refresh_running(st: VariantState, work: Path) -> None:
    s = _read_json(work / STATUS)
    if s is None:
        return
    st.state = "running"
    st.started = s.get("started", st.started)
    if s.get("stage") == "running":
        mc = s.get("max_cycles")
        st.detail = f"cycle {s.get('cycle')}" + (f"/{mc}" if mc else "") + (f", {s['phase']}" if s.get("phase") else "")
    else:
        st.detail = str(s.get("stage", ""))


def _dask_client(scheduler: str, study: Study, ranks: int):
    """A Dask client for ``--scheduler ADDRESS`` or, with ``--scheduler slurm``, a dask-jobqueue SLURM cluster."""
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError(
            "--scheduler needs Dask distributed, which is not installed: pip install 'dask[distributed]'"
        ) from None
    if scheduler != "slurm":
        return Client(scheduler, timeout="30s"), None
    if study.cluster is None:
        raise ConfigError(f"--scheduler slurm needs a [cluster] section in the study file {study.source}")
    try:
        from dask_jobqueue import SLURMCluster
    except ImportError:
        raise ConfigError(
            "--scheduler slurm needs dask-jobqueue, which is not installed: pip install dask-jobqueue"
        ) from None
    c = study.cluster
    if ranks > c.cores:
        raise ConfigError(f"--ranks-per-job {ranks} exceeds cluster.cores = {c.cores}")
    # one worker thread per SLURM job: one variant at a time, its MPI ranks on the job's cores
    cluster = SLURMCluster(cores=1, processes=1, job_cpu=c.cores, memory=c.memory, walltime=c.walltime,
                           queue=c.queue, account=c.account, job_extra_directives=c.job_extra_directives,
                           job_script_prologue=c.job_script_prologue)  # fmt: skip
    cluster.scale(jobs=c.jobs)
    return Client(cluster), cluster


def run_study(study: Study, out: str | Path, jobs: int = 2, ranks_per_job: int = 1, scheduler: str | None = None,
              only: list[str] | None = None, console=None) -> dict[str, VariantState]:  # fmt: skip
    """Run every variant of ``study`` (or of ``only``) that is not cached in ``out``; returns their final states.

    ``jobs`` variants run at a time as child processes (each on ``ranks_per_job`` MPI ranks), or, with
    ``scheduler`` (a Dask scheduler address or "slurm"), as tasks of a Dask cluster that share ``out`` through
    the file system. A failed variant is recorded (``variants/<name>.failed.json``) and the others carry on.
    Ctrl-C stops the running variants (their checkpoints stay for the next run) and re-raises.
    """
    from concurrent.futures import ThreadPoolExecutor

    from rich.console import Console
    from rich.live import Live

    if jobs < 1 or ranks_per_job < 1:
        raise ConfigError(f"--jobs ({jobs}) and --ranks-per-job ({ranks_per_job}) must be at least 1")
    console = console or Console(stderr=True)
    out = Path(out)
    (out / VARIANTS_DIR).mkdir(parents=True, exist_ok=True)
    write_study_json(study, out)  # the whole study, for the report; ``only`` restricts what is run
    study = study.select(only)
    plan = plan_study(study, out)
    states = {n: VariantState(n, v.label, v.group) for n, v in study.variants.items()}
    for n, p in plan.items():
        if p == "cached":
            rec = finished_record(out, n)
            states[n].state, states[n].seconds, states[n].detail = "cached", rec.get("wall_seconds"), "up to date"
        elif p == "resume":
            states[n].detail = "will resume"
    todo = [study.variants[n] for n, p in plan.items() if p != "cached"]
    for v in todo:
        (work_dir(out, v) / STATUS).unlink(missing_ok=True)
    t_start = time.time()
    title = f"study {study.name}" + (f" (preset {study.preset})" if study.preset else "")
    stop = threading.Event()
    procs: dict[str, subprocess.Popen] = {}
    lock = threading.Lock()

    def on_start(name, proc):
        with lock:
            procs[name] = proc
        states[name].state, states[name].started, states[name].detail = "running", time.time(), "starting"

    client = cluster = pool = None
    futures = {}
    if scheduler is None:
        pool = ThreadPoolExecutor(max_workers=jobs)
    else:
        client, cluster = _dask_client(scheduler, study, ranks_per_job)

    def submit(v: Variant) -> None:
        job = make_job(v, out, ranks_per_job)
        if pool is not None:
            futures[v.name] = pending[v.name] = pool.submit(execute_job, job, stop, on_start)
        else:
            futures[v.name] = pending[v.name] = client.submit(execute_job, job, key=f"{v.name}-{v.hash}", pure=False)

    # a variant that starts from another one's final state waits until that one is finished
    pending: dict = {}
    todo_names = {v.name for v in todo}
    waiting = {v.name: v for v in todo if v.start_from is not None and v.start_from in todo_names}
    for v in todo:
        if v.name in waiting:
            states[v.name].detail = f"waits for {study.variants[v.start_from].label}"
            continue
        start = finished_record(out, v.start_from) if v.start_from is not None else None
        if v.start_from is not None and (start is None or start.get("hash") != v.start_hash):
            states[v.name].state = "failed"
            states[v.name].message = (f"its start state, variant '{v.start_from}', is not computed (run it too, or "
                                      "drop it from --only)")  # fmt: skip
            continue
        submit(v)
    try:
        with Live(progress_table(states, title), console=console, refresh_per_second=2, transient=False) as live:
            while pending or waiting:
                if not pending:  # only variants whose start failed are left
                    for name, v in list(waiting.items()):
                        del waiting[name]
                        states[name].state, states[name].detail = "failed", ""
                        states[name].message = f"its start state, variant '{v.start_from}', failed"
                        live.console.print(f"[red]failed[/] {states[name].label}: {states[name].message}")
                    break
                for name, fut in list(pending.items()):
                    st = states[name]
                    if not fut.done():
                        _refresh_running(st, work_dir(out, study.variants[name]))
                        continue
                    del pending[name]
                    try:
                        res = fut.result()
                    except Exception as exc:  # the job itself broke (not the variant's solve)
                        res = {"state": "failed", "seconds": None, "message": f"{type(exc).__name__}: {exc}"}
                    st.state, st.seconds, st.message = res["state"], res["seconds"], res["message"]
                    st.detail = "" if st.state != "done" else _done_detail(out, name)
                    colour = _STYLE.get(st.state, "")
                    live.console.print(f"[{colour}]{st.state}[/] {st.label}" + (f": {st.message}" if st.message else ""))
                    for w in [w for w in waiting.values() if w.start_from == name]:
                        if st.state == "done":
                            del waiting[w.name]
                            states[w.name].detail = ""
                            submit(w)
                        elif st.state == "failed":
                            del waiting[w.name]
                            states[w.name].state, states[w.name].detail = "failed", ""
                            states[w.name].message = f"its start state, variant '{name}', failed"
                            live.console.print(f"[red]failed[/] {states[w.name].label}: {states[w.name].message}")
                live.update(progress_table(states, title))
                if pending:
                    time.sleep(0.5)
            live.update(progress_table(states, title))
    except KeyboardInterrupt:
        stop.set()
        _stop_processes(procs, lock)
        for name in [*pending, *waiting]:
            states[name].state = "interrupted"
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if client is not None:
            if stop.is_set():
                client.cancel(list(futures.values()))
            client.close()
        if cluster is not None:
            cluster.close()
        _write_run_json(out, study, states, time.time() - t_start, jobs, ranks_per_job, scheduler)
    return states


def _done_detail(out: Path, name: str) -> str:
    m = _read_json(out / VARIANTS_DIR / name / "metrics.json") or {}
    cycles, periodic = m.get("cycles"), m.get("periodic")
    err = (m.get("periodicity_errors") or [None])[-1]
    return f"{cycles} cycles" + ("" if err is None else f", periodicity {err:.1e}") + ("" if periodic else " (not periodic)")


def _stop_processes(procs: dict, lock: threading.Lock, grace: float = 10.0) -> None:
    """SIGINT to each running variant's process group (its own session), SIGKILL after ``grace`` seconds."""
    with lock:
        running = [p for p in procs.values() if p.poll() is None]
    for p in running:
        try:
            os.killpg(p.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
    deadline = time.time() + grace
    for p in running:
        try:
            p.wait(timeout=max(0.1, deadline - time.time()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _write_run_json(out: Path, study: Study, states: dict[str, VariantState], seconds: float, jobs: int, ranks: int,
                    scheduler: str | None) -> None:  # fmt: skip
    atomic_write_json(out / RUN_JSON, {
        "study": study.name, "preset": study.preset, "jobs": jobs, "ranks_per_job": ranks, "scheduler": scheduler,
        "wall_seconds": seconds,
        "variants": {n: {"state": s.state, "seconds": s.seconds, "message": s.message} for n, s in states.items()},
    })  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        sys.exit(worker_main(sys.argv[2]))
    sys.exit("usage: python -m heartpatch.study --worker JOB_JSON (started by `heartpatch study`)")
