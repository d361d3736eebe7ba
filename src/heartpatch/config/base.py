"""The validation machinery every schema shares: sections that forbid unknown keys, one readable line per
problem with a did-you-mean, TOML files read with clear errors."""

from __future__ import annotations

import difflib
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from heartpatch.errors import ConfigError


class Section(BaseModel):
    """Base of every configuration section: unknown keys are errors, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


def _model_at(model: type[BaseModel], loc: tuple) -> type[BaseModel] | None:
    """The pydantic model class reached by following ``loc`` (for did-you-mean suggestions)."""
    current: Any = model
    for key in loc:
        if not (isinstance(current, type) and issubclass(current, BaseModel)):
            return None
        fld = current.model_fields.get(str(key))
        if fld is None:
            return None
        current = fld.annotation
        # an optional section (``PatchSpec | None``): the model inside the union
        models = [a for a in getattr(current, "__args__", ()) if isinstance(a, type) and issubclass(a, BaseModel)]
        if len(models) == 1:
            current = models[0]
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


def closest(name: str, known) -> str | None:
    """The known name closest to a misspelt ``name`` (for "did you mean ...?"), or None."""
    guess = difflib.get_close_matches(name, sorted(known), n=1)
    return guess[0] if guess else None


def format_validation_error(exc: ValidationError, model: type[BaseModel], source: str = "config") -> str:
    """One readable line per problem: ``source: field.path: message``."""
    lines = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        where = ".".join(str(x) for x in loc) or "(top level)"
        if err["type"] == "extra_forbidden":
            parent = _model_at(model, loc[:-1])
            allowed = sorted(parent.model_fields) if parent is not None else []
            guess = closest(str(loc[-1]), allowed)
            hint = f"; did you mean '{guess}'?" if guess else ""
            lines.append(f"{source}: unknown key '{where}'{hint} (allowed: {', '.join(allowed)})")
        elif err["type"] == "value_error":
            # our own validators: their message names the field(s) and the allowed values already
            msg = err["msg"].removeprefix("Value error, ")
            value = err.get("input")
            if not isinstance(value, dict | list) and str(value) not in msg:
                msg += f" (got {value!r})"
            named = loc and (msg.startswith(f"{where}") or msg.startswith(f"{loc[0]}"))
            lines.append(f"{source}: {msg}" if named or not loc else f"{source}: {where}: {msg}")
        else:
            msg = err["msg"]
            if "input" in err and err["type"] not in ("missing",):
                msg += f" (got {err['input']!r})"
            lines.append(f"{source}: {where}: {msg}")
    return "\n".join(lines)


def validate(model: type[BaseModel], data: dict, source: str = "config"):
    """Validate ``data`` into ``model`` or raise :class:`ConfigError` with every problem listed."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, model, source)) from None


def read_toml(path: str | Path) -> dict:
    """Read a case TOML file, with a clear error for a missing file or a syntax error."""
    return read_toml_text(path)[0]


def read_toml_text(
    path: str | Path, what: str = "case", example: str | None = "examples/healthy_coarse.toml"
) -> tuple[dict, str]:
    """A TOML file's table and its text, with a clear error for a missing file, a binary file or a syntax error.

    ``what`` names the kind of file in the errors ("case", "study", "design"), ``example`` one to look at.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{what} file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not a text file (byte {exc.start} is not UTF-8); a {what} is a TOML text file"
            + (f", e.g. {example}" if example else "")
        ) from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None


def reject_unknown_names(section: str, given, allowed, what: str) -> None:
    """ConfigError naming every key of ``given`` not in ``allowed``, each with a did-you-mean."""
    unknown = sorted(set(given) - set(allowed))
    if unknown:

        def hint(name: str) -> str:
            guess = closest(name, allowed)
            return f" (did you mean '{guess}'?)" if guess else ""

        names = "; ".join(f"'{k}'{hint(k)}" for k in unknown)
        raise ConfigError(f"{section}: unknown {what} {names}; allowed: {', '.join(sorted(allowed))}")
