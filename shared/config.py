"""One configuration for every service: documented defaults, a user file, env vars, CLI flags.

Precedence (later wins): ``shared/airint.toml`` (the documented defaults) < the file given by
``--config``/``AIRINT_CONFIG`` < ``AIRINT__SECTION__KEY`` environment variables < CLI flags.
Unknown sections/keys and values of the wrong type are rejected with a message naming them,
so a typo never silently falls back to a default.
"""
from __future__ import annotations

import copy
import os
import tomllib
from pathlib import Path
from typing import Any, Mapping

DEFAULTS_FILE = Path(__file__).with_name("airint.toml")
ENV_PREFIX = "AIRINT__"


class ConfigError(ValueError):
    """A configuration value or file is wrong; the message names it."""


def _check_type(where: str, default: Any, value: Any) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(default, list):
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return value
    if type(value) is not type(default):
        raise ConfigError(f"{where}: expected {type(default).__name__}, got {value!r}")
    return value


def _merge(base: dict, overlay: Mapping, origin: str) -> None:
    for section, values in overlay.items():
        if section not in base:
            raise ConfigError(f"{origin}: unknown section [{section}] (known: {', '.join(base)})")
        if not isinstance(values, Mapping):
            raise ConfigError(f"{origin}: [{section}] must be a table")
        for key, value in values.items():
            if key not in base[section]:
                raise ConfigError(f"{origin}: unknown key {section}.{key}")
            base[section][key] = _check_type(f"{origin}: {section}.{key}", base[section][key], value)


def _parse_env_value(raw: str) -> Any:
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw  # a bare word is a string: AIRINT__BUS__ROBOT_ID=ugv2


class Config:
    """Nested ``section -> key -> value`` settings. ``cfg["filter"]["threshold"]``."""

    def __init__(self, data: dict[str, dict[str, Any]]):
        self._data = data

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self._data[section]

    def as_dict(self) -> dict[str, dict[str, Any]]:
        return copy.deepcopy(self._data)

    def override(self, values: Mapping[tuple[str, str], Any]) -> "Config":
        """Apply CLI flags: ``{("filter", "threshold"): 0.4}``; ``None`` values are ignored."""
        overlay: dict[str, dict[str, Any]] = {}
        for (section, key), value in values.items():
            if value is not None:
                overlay.setdefault(section, {})[key] = value
        _merge(self._data, overlay, "command line")
        return self


def load_config(path: str | os.PathLike | None = None, env: Mapping[str, str] | None = None) -> Config:
    """Defaults, then the user's file (``path`` or ``$AIRINT_CONFIG``), then the environment."""
    env = os.environ if env is None else env
    with open(DEFAULTS_FILE, "rb") as f:
        data = tomllib.load(f)
    path = path or env.get("AIRINT_CONFIG") or None
    if path:
        try:
            with open(path, "rb") as f:
                user = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {path}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML: {e}") from None
        _merge(data, user, str(path))
    overlay: dict[str, dict[str, Any]] = {}
    for name, raw in env.items():
        if not name.startswith(ENV_PREFIX):
            continue
        parts = name[len(ENV_PREFIX):].lower().split("__")
        if len(parts) != 2:
            raise ConfigError(f"{name}: expected AIRINT__SECTION__KEY")
        overlay.setdefault(parts[0], {})[parts[1]] = _parse_env_value(raw)
    _merge(data, overlay, "environment")
    return Config(data)
