"""One configuration for every service: documented defaults, a user file, env vars, CLI flags.

Precedence (later wins): ``shared/airint.toml`` (the documented defaults) < the file given by
``--config``/``AIRINT_CONFIG`` < ``AIRINT__SECTION__KEY`` environment variables < CLI flags.
Unknown sections/keys and values of the wrong type are rejected with a message naming them,
so a typo never silently falls back to a default.

Each ``[section]`` of ``airint.toml`` is a frozen dataclass below that declares its keys' types
only: the values (the defaults) and their documentation live in ``airint.toml`` alone, and
loading fails if the two ever disagree on the set of keys. Read settings as attributes:
``cfg.filter.threshold``, ``cfg.link.priority_bands``.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

DEFAULTS_FILE = Path(__file__).with_name("airint.toml")
ENV_PREFIX = "AIRINT__"


class ConfigError(ValueError):
    """A configuration value or file is wrong; the message names it."""


# ---------------------------------------------------------------------------------------------
# The sections: types here, defaults and their meaning in airint.toml
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BusSection:
    prefix: str
    robot_id: str


@dataclass(frozen=True)
class ZenohSection:
    mode: str
    connect: list[str]
    listen: list[str]
    router_listen: list[str]
    shared_memory: bool
    lease_ms: int
    keep_alive: int
    connect_retry_ms: int
    connect_timeout_ms: int


@dataclass(frozen=True)
class RuntimeSection:
    torch_threads: int
    log_level: str
    state_dir: str
    status_period_s: float


@dataclass(frozen=True)
class CameraSection:
    source: str
    fps: float
    loop: bool
    jpeg_quality: int
    width: int
    height: int


@dataclass(frozen=True)
class ReplaySection:
    dataset: str
    seed: int
    boring: list[str]
    interesting: list[str]
    max_images: int


@dataclass(frozen=True)
class BackboneSection:
    weights: str
    input_size: int
    keep_aspect: bool
    layer: str


@dataclass(frozen=True)
class MemorySection:
    size: int
    gamma_w: float
    gamma_v: float
    seed: int
    init_std: float
    prefill: str


@dataclass(frozen=True)
class FilterSection:
    smoothing: int
    threshold_mode: str
    threshold: float
    target_ratio: float
    ratio_window: int
    warmup_frames: int
    feedback_writes: int
    feedback_buffer: int
    feature_store: int
    snapshot_period_s: float
    inbox_recheck_s: float


@dataclass(frozen=True)
class OutboxSection:
    max_count: int
    max_bytes: int
    in_flight: int
    resend_timeout_s: float
    max_jpeg_bytes: int


@dataclass(frozen=True)
class BaseSection:
    data_dir: str
    scene_queue: int


@dataclass(frozen=True)
class UiSection:
    host: str
    port: int
    live_poll_s: float
    redeliver: int
    feedback_resend_s: float
    link_controls: list[str]


@dataclass(frozen=True)
class DetectorSection:
    checkpoint: str
    score_thresh: float
    proposals: int
    fuse: bool
    fuse_thresh: float
    fuse_max_lag_frames: int
    head_query_timeout_s: float
    head_requery_s: float
    head_put_grace_s: float


@dataclass(frozen=True)
class TrainerSection:
    checkpoint: str
    base_dataset: str
    base_splits: list[str]
    base_shots: int
    calibration_images: int
    calibration_false_alarms: float
    calibration_floor: float
    image_root: str
    ratio: float
    lr: float
    imprint: str
    fixed: str
    regression: str
    mirror_shots: bool
    imprint_blend: float
    batch: int
    idle_after_iters: int
    head_period_s: float
    head_period_max_s: float
    first_head_iters: int
    head_dtype: str
    status_period_s: float


@dataclass(frozen=True)
class LinkSection:
    enabled: bool
    base_router_listen: str
    base_link_listen: str
    relay_listen: str
    robot_peers: list[str]
    control: str
    priority_bands: list[str]
    lease_ms: int
    keep_alive: int
    block_close_ms: int
    robot_block_ms: int
    connect_retry_ms: int
    seed: int
    loss_pct: float
    delay_ms: float
    jitter_ms: float
    rate_kbit: float
    tls: bool
    tls_ca: str
    tls_cert: str
    tls_key: str


@dataclass
class Config:
    """Every section, typed: ``cfg.filter.threshold``. Build it with :func:`load_config`."""

    bus: BusSection
    zenoh: ZenohSection
    runtime: RuntimeSection
    camera: CameraSection
    replay: ReplaySection
    backbone: BackboneSection
    memory: MemorySection
    filter: FilterSection
    outbox: OutboxSection
    base: BaseSection
    ui: UiSection
    detector: DetectorSection
    trainer: TrainerSection
    link: LinkSection

    def as_dict(self) -> dict[str, dict[str, Any]]:
        """``section -> key -> value`` (a deep copy), e.g. to write a TOML file for a child process."""
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def override(self, values: Mapping[tuple[str, str], Any]) -> "Config":
        """Apply CLI flags: ``{("filter", "threshold"): 0.4}``; ``None`` values are ignored."""
        overlay: dict[str, dict[str, Any]] = {}
        for (section, key), value in values.items():
            if value is not None:
                overlay.setdefault(section, {})[key] = value
        data = self.as_dict()
        _merge(data, overlay, "command line")
        for name, section in _sections(data).items():
            setattr(self, name, section)
        return self


# ---------------------------------------------------------------------------------------------
# Loading and checking
# ---------------------------------------------------------------------------------------------
@functools.cache
def schema() -> dict[str, dict[str, Any]]:
    """``section -> key -> declared type``, from the dataclasses above."""
    return {name: typing.get_type_hints(cls) for name, cls in typing.get_type_hints(Config).items()}


def _check_type(where: str, expected: Any, value: Any) -> Any:
    if expected is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typing.get_origin(expected) is list:
        (item,) = typing.get_args(expected)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if not all(type(v) is item for v in value):
            raise ConfigError(f"{where}: expected a list of {item.__name__}, got {value!r}")
        return list(value)
    if type(value) is not expected:
        raise ConfigError(f"{where}: expected {expected.__name__}, got {value!r}")
    return value


def _merge(base: dict, overlay: Mapping, origin: str) -> None:
    known = schema()
    for section, values in overlay.items():
        if section not in known:
            raise ConfigError(f"{origin}: unknown section [{section}] (known: {', '.join(known)})")
        if not isinstance(values, Mapping):
            raise ConfigError(f"{origin}: [{section}] must be a table")
        for key, value in values.items():
            if key not in known[section]:
                raise ConfigError(f"{origin}: unknown key {section}.{key}")
            base[section][key] = _check_type(f"{origin}: {section}.{key}", known[section][key], value)


def _sections(data: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    types = typing.get_type_hints(Config)
    return {name: types[name](**data[name]) for name in schema()}


def _defaults() -> dict[str, dict[str, Any]]:
    """``airint.toml``, checked against the dataclasses: the same sections and keys, both ways."""
    with open(DEFAULTS_FILE, "rb") as f:
        raw = tomllib.load(f)
    known = schema()
    for section, keys in known.items():
        missing = sorted(keys.keys() - raw.get(section, {}).keys())
        if missing:
            raise ConfigError(f"{DEFAULTS_FILE}: {', '.join(f'{section}.{k}' for k in missing)} "
                              f"declared in shared/config.py but without a default")
    data: dict[str, dict[str, Any]] = {section: {} for section in known}
    _merge(data, raw, str(DEFAULTS_FILE))  # a key without a declared type is "unknown" here too
    return data


def _parse_env_value(raw: str) -> Any:
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw  # a bare word is a string: AIRINT__BUS__ROBOT_ID=ugv2


def load_config(path: str | os.PathLike | None = None, env: Mapping[str, str] | None = None) -> Config:
    """Defaults, then the user's file (``path`` or ``$AIRINT_CONFIG``), then the environment."""
    env = os.environ if env is None else env
    data = _defaults()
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
    return Config(**_sections(data))
