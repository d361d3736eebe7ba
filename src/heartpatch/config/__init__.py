"""Configuration as data: TOML case files validated into typed objects.

A *case* is one heart (geometry, fibers, material) with its loading; every section is a pydantic model that
forbids unknown keys. :func:`load_case` turns every validation problem into one :class:`ConfigError` whose
message names the field (``material.b_ff``), says what is allowed and, for a misspelt key, suggests the
closest valid one ("did you mean 'b_ff'?").

``base``  the machinery: :class:`Section`, :func:`validate`, :func:`closest`, :func:`read_toml`,
          :func:`read_toml_text`
``case``  every section of a case file and :class:`CaseConfig`, :func:`load_case`, :func:`with_overrides`
``hashing`` the keys the hashes leave out at their neutral value (:data:`HASH_NEUTRAL`) or hash as one value
          (:data:`HASH_AS`): :func:`without_neutral_keys`

Units are those of the solver unless a key says otherwise: mm, s, kPa; ``*_mmHg`` and ``*_mL`` keys are
converted on use. Nothing here imports finite-element code.
"""

from heartpatch.config.base import (
    Section,
    closest,
    format_validation_error,
    read_toml,
    read_toml_text,
    reject_unknown_names,
    validate,
)
from heartpatch.config.case import (
    ActivationConfig,
    BoundaryConfig,
    CaseConfig,
    CirculationConfig,
    FiberConfig,
    GeometryConfig,
    HeartbeatConfig,
    InfarctConfig,
    InfarctSpec,
    InflationConfig,
    LandmarksConfig,
    MaterialConfig,
    NumericsConfig,
    PatchSpec,
    SpringConfig,
    load_case,
    resolve_paths,
    with_overrides,
)
from heartpatch.config.hashing import HASH_AS, HASH_NEUTRAL, without_neutral_keys

__all__ = [
    "Section",
    "closest",
    "format_validation_error",
    "read_toml",
    "read_toml_text",
    "reject_unknown_names",
    "validate",
    "ActivationConfig",
    "BoundaryConfig",
    "CaseConfig",
    "CirculationConfig",
    "FiberConfig",
    "GeometryConfig",
    "HASH_AS",
    "HASH_NEUTRAL",
    "HeartbeatConfig",
    "InfarctConfig",
    "InfarctSpec",
    "InflationConfig",
    "LandmarksConfig",
    "MaterialConfig",
    "NumericsConfig",
    "PatchSpec",
    "SpringConfig",
    "load_case",
    "resolve_paths",
    "with_overrides",
    "without_neutral_keys",
]
