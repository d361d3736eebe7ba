"""The study file: its TOML schema, variant resolution, grids and the cache hashes (SPEC section 10).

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

Each resolved :class:`Variant` carries two hashes: :func:`variant_hash` of its whole case (the cache key of a
finished result) and the case hash of its physics (:func:`heartpatch.run.case_hash`; the key of its work
directory, which a longer cycle budget resumes).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator

import heartpatch
from heartpatch.calibration.store import resolution_file
from heartpatch.config import CaseConfig, closest, read_toml_text, resolve_paths, validate, without_neutral_keys
from heartpatch.errors import ConfigError, HeartpatchError
from heartpatch.run import case_hash
from heartpatch.validation import validate_case

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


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
    change of the start state recomputes it. Keys added since at their neutral value are left out, as in
    :func:`heartpatch.run.case_hash` (:data:`heartpatch.config.HASH_NEUTRAL`).
    """
    data = without_neutral_keys({k: v for k, v in config.items() if k != "name"})
    start = {} if start_hash is None else {"start": start_hash}
    text = json.dumps({"case": data, "version": heartpatch.__version__, **start}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def mesh_key(config: dict) -> str:
    """What decides the mesh and the discretisation of a variant's heart: variants with the same key can start
    from each other's states (checkpoints are matched by dof coordinates). A thinned infarct and a surface patch
    change the mesh, so their sections count; the mode does not (a dynamic run starts from a quasi-static state
    with the wall at rest, :meth:`heartpatch.heartbeat.CoupledHeartbeat.load`)."""
    inf, patch = config.get("infarct"), config.get("patch")
    mesh_changing = {
        "infarct": inf if inf is not None and inf.get("morphology") == "thinned" else None,
        "patch": patch if patch is not None and patch.get("kind") == "surface" else None,
    }
    if mesh_changing["patch"] is not None:
        mesh_changing["infarct"] = inf
    key = {
        "geometry": config["geometry"],
        "degree": config["numerics"]["degree"],
        **mesh_changing,
    }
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
        return cls(
            d["name"],
            d["label"],
            tuple(d["groups"]),
            d.get("reference"),
            d["data"],
            d["config"],
            VariantTraits(**d["traits"]),
            d["case_hash"],
            paper,
            d.get("start_from"),
            d.get("start_hash"),
        )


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
        return cls(
            d["name"],
            variants,
            d.get("title", ""),
            d.get("description", ""),
            d.get("healthy"),
            d.get("groups", {}),
            tuple(d.get("fiber_stretch", ())),
            d.get("fiber_stretch_time", 0.2),
            d.get("preset"),
            tuple(d.get("presets", ())),
            d.get("source", ""),
            d.get("text", ""),
            cluster,
        )


def _unknown(name: str, known, what: str) -> str:
    guess = closest(name, known)
    hint = f"; did you mean '{guess}'?" if guess else ""
    return f"{what} '{name}'{hint} (known: {', '.join(known) or 'none'})"


def validate_variants(study: Study) -> None:
    """Check every variant's case as ``heartpatch run`` would (:func:`heartpatch.validation.validate_case`: timing,
    activation table, geometry or mesh file and its tags, infarct and patch placement), before anything runs;
    the problems of all variants are reported together."""
    problems = []
    for v in study.variants.values():
        try:
            validate_case(v.case(), "run")
        except HeartpatchError as exc:
            problems.append(f"variant '{v.name}': " + str(exc).replace("\n", "\n  "))
    if problems:
        raise ConfigError(
            f"{len(problems)} of {len(study.variants)} variants of study '{study.name}' are invalid:\n"
            + "\n".join(problems)
        )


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
    data, text = read_toml_text(path, "study", example=None)
    return parse_study(data, source=str(path), root=path.parent, preset=preset, text=text)


def read_base_case(path: Path, source: str) -> dict:
    """The case TOML of ``[study] base_case`` as a dict (its relative paths taken relative to itself)."""
    if not path.is_file():
        raise ConfigError(f"{source}: study.base_case: file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: study.base_case {path}: invalid TOML: {exc}") from None
    data = resolve_paths(data, path.parent)
    validate(CaseConfig, copy.deepcopy(data), source=f"{source}: study.base_case {path}")
    data.pop("name", None)
    return data


def base_case_path(base_case: str, root: Path, base: dict, preset: dict, source: str) -> Path:
    """The file of ``[study] base_case``; a ``{resolution}`` in it is the resolution the study runs on (the preset's,
    else ``[base]``'s ``geometry.resolution``; :func:`heartpatch.calibration.store.resolution_file`)."""
    res = (preset.get("geometry") or {}).get("resolution") or (base.get("geometry") or {}).get("resolution")
    return resolution_file(root / base_case, res or CaseConfig().geometry.resolution, f"{source}: study.base_case")


def _overrides(spec) -> dict:
    return {k: getattr(spec, k) for k in CASE_SECTIONS if getattr(spec, k) is not None}


def parse_study(
    data: dict, source: str = "study", root: Path | None = None, preset: str | None = None, text: str = ""
) -> Study:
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
        base = deep_merge(
            read_base_case(base_case_path(meta.base_case, root, base, preset_overrides, source), source), base
        )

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
            raise ConfigError(
                _unknown(name, list(specs) + list(generated), f"{source}: '{chain[-1]}' extends unknown variant")
            )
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
        merged = resolve_paths(merged, root)
        case = validate(CaseConfig, merged, source=f"{source}: variant '{name}'")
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
    # a variant with its own heartbeat.start_state (another run's 0D state, e.g. a coarser mesh's) starts from that
    starts = {n: None if variants[n].config["heartbeat"].get("start_state") else s for n, s in starts.items()}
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
                "(geometry, numerics.degree; a thinned infarct or a surface patch changes the mesh)"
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
            v = dataclasses.replace(
                v,
                start_from=start,
                start_hash=s.hash,
                case_hash=hashlib.sha256(f"{v.case_hash}:{s.hash}".encode()).hexdigest()[:16],
            )
        resolved[name] = v
        return v

    for name in variants:
        resolve(name, ())
    return {n: resolved[n] for n in variants}
