"""Base class and YAML loading shared by every typed configuration.

Every config and message in the project is a frozen pydantic v2 model that
rejects unknown fields, so a typo in a YAML file is an error rather than a
silently ignored setting.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Self, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

ConfigT = TypeVar("ConfigT", bound="FrozenModel")


class FrozenModel(BaseModel):
    """Immutable, strict pydantic model: unknown fields are rejected."""

    # Schemas are built at a model's first use, not at import: an agent process imports modules
    # defining many configs but validates only its run config, and each schema costs memory.
    model_config = ConfigDict(extra="forbid", frozen=True, defer_build=True)

    def replace(self, **changes: Any) -> Self:
        """A validated copy with some fields changed (``model_copy`` would skip validation)."""
        return self.model_validate({**self.model_dump(), **changes})


class ConfigError(ValueError):
    """A configuration file could not be read or did not validate."""


def load_yaml_config(path: str | Path, model: type[ConfigT]) -> ConfigT:
    """Read ``path`` as YAML and validate it as ``model``, with a readable error."""
    path = Path(path)
    try:
        raw: Any = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path} is not valid YAML: {exc}") from exc
    if raw is None:
        raw = {}
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {validation_problems(exc)}") from exc


def validation_problems(exc: ValidationError) -> str:
    """Each problem as ``field.path: reason`` (a model-wide validator's own sentence alone), ``; ``-joined."""
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"])
        message = str(err["msg"]).removeprefix("Value error, ")  # a validator's own sentence
        parts.append(f"{where}: {message}" if where else message)
    return "; ".join(parts)


def dump_yaml_config(config: BaseModel) -> str:
    """Serialize a config back to YAML (the inverse of :func:`load_yaml_config`)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
