"""Configuration: one typed model per service and per tool, read through pydantic-settings.

Precedence (lowest first): the model's defaults, ``--config FILE`` (JSON or TOML), environment variables
``TIKF_<FIELD>`` (e.g. ``TIKF_RATE_HZ=30``, ``TIKF_CONNECT=tcp/10.0.0.1:7447``; services only, see
:attr:`Settings.READS_ENVIRONMENT`), command-line flags (``--rate-hz 30``). Lists are comma-separated in flags
and environment variables. A wrong value is a :class:`tikf.errors.ConfigError` naming the flag, variable or file
it came from and the fault.

Built directly (``ServiceConfig(session="x")``) a model takes only the values given; :func:`resolve` adds the
flags, the environment and the file, as settings sources merged by pydantic-settings.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import tomllib
import types
import typing
from collections.abc import Mapping
from contextvars import ContextVar
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, Field, ValidationError
from pydantic_settings import (
    BaseSettings,
    EnvSettingsSource,
    InitSettingsSource,
    JsonConfigSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from tikf.errors import ConfigError

ENV_PREFIX = "TIKF_"
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


def comma_list(raw: str) -> list[str]:
    """``"a, b,,c"`` → ``["a", "b", "c"]``: how a list is written in a flag or an environment variable."""
    return [s.strip() for s in raw.split(",") if s.strip()]


class _Tracked:
    """A settings source that remembers which fields it supplied, to name it (``label(field)``, defined by each
    source) when one of them is wrong."""

    supplied: frozenset[str] = frozenset()

    def __call__(self) -> dict[str, Any]:
        out = super().__call__()
        self.supplied = frozenset(out)
        return out


class _Flags(_Tracked, InitSettingsSource):
    """The command line's values (already split into lists), highest precedence."""

    def __init__(self, cls, values: dict[str, Any], labels: dict[str, str]):
        self.labels = labels
        super().__init__(cls, values)

    def label(self, field: str) -> str:
        return self.labels[field]


class _Environment(_Tracked, EnvSettingsSource):
    """``TIKF_<FIELD>`` variables of ``environ``; a list is comma-separated rather than JSON."""

    def __init__(self, cls, environ: Mapping[str, str]):
        super().__init__(cls)
        self.env_vars = {k if self.case_sensitive else k.lower(): v for k, v in environ.items()}

    def decode_complex_value(self, field_name, field, value):
        return comma_list(value)

    def label(self, field: str) -> str:
        return f"environment {self.env_prefix.upper()}{field.upper()}"


class _Table:
    """A settings file's document: a table whose keys may be written with dashes (``delay-ms``)."""

    path = ""

    def _read_file(self, file_path):
        doc = super()._read_file(file_path)
        if not isinstance(doc, dict):
            raise ConfigError(f"--config {self.path}: expected a table/object of settings")
        return {str(k).replace("-", "_"): v for k, v in doc.items()}

    def label(self, field: str) -> str:
        return f"--config {self.path}"


class _JsonFile(_Table, _Tracked, JsonConfigSettingsSource):
    def __init__(self, cls, path: str):
        self.path = path
        super().__init__(cls, json_file=path)


class _TomlFile(_Table, _Tracked, TomlConfigSettingsSource):
    def __init__(self, cls, path: str):
        self.path = path
        super().__init__(cls, toml_file=path)


def _file_source(cls, path: str) -> _Tracked:
    """The source of ``--config FILE`` (TOML by its ``.toml`` suffix, else JSON); an unreadable or malformed
    file is a ConfigError naming it."""
    try:
        Path(path).read_bytes()  # pydantic-settings skips a missing file silently: say so instead
    except OSError as e:
        raise ConfigError(f"--config {path}: cannot read ({e.strerror or e})") from None
    toml = Path(path).suffix == ".toml"
    try:
        return _TomlFile(cls, path) if toml else _JsonFile(cls, path)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"--config {path}: not valid {'TOML' if toml else 'JSON'} ({e})") from None


class _Plan:
    """The sources of one :func:`resolve` call, highest precedence first."""

    def __init__(self, flags: dict[str, Any], labels: dict[str, str], environ: Mapping[str, str] | None,
                 path: str | None):
        self.flags, self.labels, self.environ, self.path = flags, labels, environ, path
        self.sources: list[_Tracked] = []

    def build(self, cls) -> tuple[PydanticBaseSettingsSource, ...]:
        self.sources = [_Flags(cls, self.flags, self.labels)]
        if self.environ is not None:
            self.sources.append(_Environment(cls, self.environ))
        if self.path:
            self.sources.append(_file_source(cls, self.path))
        return tuple(self.sources)

    def source_of(self, field: str, fallback: str) -> str:
        return next((s.label(field) for s in self.sources if field in s.supplied), fallback)

    def error(self, e: ValidationError, model) -> ConfigError:
        err = e.errors()[0]
        field = str(err["loc"][0]) if err["loc"] else ""
        where = self.source_of(field, flag_names(model, field)[0] if field in model.model_fields else field)
        if err["type"] == "extra_forbidden":
            return ConfigError(f"{where}: unknown setting {field!r}")
        if err["type"] == "missing":
            return ConfigError(f"{where}: required")
        return ConfigError(f"{where}: {_problem(err, model, field)}")


def choices(annotation) -> tuple[str, ...]:
    """The values of a ``Literal[...]`` field (also inside ``Optional``/a list), else ``()``."""
    if typing.get_origin(annotation) is Literal:
        return tuple(str(a) for a in typing.get_args(annotation))
    return next((c for a in typing.get_args(annotation) if a is not type(None) and (c := choices(a))), ())


def _problem(err: dict, model, field: str) -> str:
    """What is wrong, in words: a wrong choice names the allowed ones."""
    allowed = choices(model.model_fields[field].annotation) if field in model.model_fields else ()
    if err["type"] == "literal_error" and allowed:
        return f"{err.get('input')!r} is not one of {', '.join(allowed)}"
    return f"{err['msg']} (got {err.get('input')!r})"


_PLAN: ContextVar[_Plan | None] = ContextVar("tikf_config_plan", default=None)


class Settings(BaseSettings):
    """Base of every configuration model (services and tools)."""

    model_config = SettingsConfigDict(extra="forbid", validate_assignment=True, validate_default=False,
                                      env_prefix=ENV_PREFIX)
    # whether TIKF_<FIELD> variables apply (a tool's children read them, so the tool itself does not)
    READS_ENVIRONMENT: ClassVar[bool] = True
    # a field's flags where not ``--field-name`` (the first one names it in errors; a positional one's metavar)
    FLAGS: ClassVar[dict[str, tuple[str, ...]]] = {}
    # fields given as positional arguments, in order
    POSITIONAL: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        plan = _PLAN.get()
        return (init_settings,) if plan is None else plan.build(settings_cls)


class ServiceConfig(Settings):
    """What every service shares: its session and how it reaches Zenoh."""

    session: str = Field("demo", pattern=r"^[A-Za-z0-9_-]{1,64}$", description="session name in tikf/<session>/…")
    mode: Literal["client", "peer", "router"] = Field("client", description="Zenoh mode")
    connect: list[str] = Field([DEFAULT_ROUTER], description="Zenoh endpoints to connect to")
    listen: list[str] = Field([], description="Zenoh endpoints to listen on")
    zenoh_config: str | None = Field(None, description="a Zenoh JSON5 config file (applied first)")
    stats_period_s: float = Field(1.0, gt=0, le=60, description="how often counters are published")
    connect_timeout_s: float = Field(10.0, ge=0, le=600, description="how long to wait for the router at start")
    reconnect_max_ms: float = Field(500.0, ge=10, le=60_000, description="after losing the router, retry at most "
                                    "this far apart (from 100 ms, doubling); Zenoh's default backs off to 4 s, so "
                                    "a restarted router was reached about 2 s late")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    rt_priority: int = Field(0, ge=0, le=99, description="run the service's real-time loop under SCHED_FIFO at "
                             "this priority (1–99; 0: normal scheduling). Needs root or CAP_SYS_NICE")
    cpus: list[Annotated[int, Field(ge=0, le=4095)]] = Field(
        [], description="pin the service — its process and the Zenoh threads it starts — to these CPUs, e.g. 1 or "
        "0,1 (default: any); an estimator on a core of its own keeps its caches warm")


MAX_CLOCK_OFFSET_MS = 60_000.0  # default: generous for clocks across hosts, absurd for a publish time


class Window(BaseModel):
    """How far from a receiver's own clock a message may be (O(1) checks: outside, it is counted by reason and
    skipped, whatever number it carries)."""

    max_ahead_ms: float = Field(2_000.0, gt=0, le=600_000, description="a message whose sequence number lies more than "
                                "this ahead of the trial's clock here is counted (future) and skipped, never used")
    max_behind_ms: float = Field(10_000.0, gt=0, le=600_000, description="one more than this behind the trial's clock "
                                 "is counted (stale) and skipped")
    max_clock_offset_ms: float = Field(MAX_CLOCK_OFFSET_MS, ge=0, le=86_400_000, description="a message whose publish "
                                       "time is further than this from this host's wall clock is counted (clock) and "
                                       "skipped; 0: no check")


class WindowConfig(ServiceConfig, Window):
    """A service that takes samples or commands, with its :class:`Window`."""


def _is_list(annotation) -> bool:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_is_list(a) for a in typing.get_args(annotation) if a is not type(None))
    return origin is list


def flag_names(model: type[Settings], name: str) -> tuple[str, ...]:
    """The flags of field ``name`` (for a positional one, its metavar)."""
    default = name.upper() if name in model.POSITIONAL else "--" + name.replace("_", "-")
    return model.FLAGS.get(name) or (default,)


def _shown(value) -> str | None:
    """A default as the help shows it (None: not shown — no value, or a switch)."""
    if value is None or isinstance(value, bool):
        return None
    if isinstance(value, list | tuple):
        return ",".join(map(str, value)) or "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _help(model: type[Settings], name: str, f) -> str:
    """A field's help: its description, one default (unless the description gives its own) and its variable."""
    desc = f.description or ""
    default = None if f.is_required() or re.search(r"\(default\b", desc) else _shown(f.default)
    switch = ["on by default; this flag turns it off"] if f.default is True else []
    notes = switch + ([f"default: {default}"] if default is not None else []) + (
        [f"env {ENV_PREFIX}{name.upper()}"] if model.READS_ENVIRONMENT else [])
    return (desc + (f" ({'; '.join(notes)})" if notes else "")).strip().replace("%", "%%")


def boolean_flag(model: type[Settings], name: str) -> str:
    """A boolean's one flag: the opposite of its default (``--stay``; ``--no-display`` for one that is on)."""
    flag = flag_names(model, name)[0]
    return "--no-" + flag[2:] if model.model_fields[name].default is True else flag


def add_flags(parser: argparse.ArgumentParser, model: type[Settings]) -> None:
    """``--config`` and one flag per field (``--field-name``; a boolean's one flag turns its default over, see
    :func:`boolean_flag`; a choice's metavar lists the choices; lists comma-separated, or the flag repeated); values
    stay unvalidated until :func:`resolve`."""
    parser.add_argument("--config", metavar="FILE", help="JSON or TOML file of settings")
    for name, f in model.model_fields.items():
        kw: dict[str, Any] = {"help": _help(model, name, f)}
        allowed = choices(f.annotation)
        if name in model.POSITIONAL:
            if _is_list(f.annotation):
                kw["nargs"] = "+" if f.is_required() else "*"
            parser.add_argument(name, metavar="{" + ",".join(allowed) + "}" if allowed else flag_names(model, name)[0],
                                **kw)
            continue
        if f.annotation is bool:
            parser.add_argument(boolean_flag(model, name), dest=name, action="store_const", const=not f.default,
                                default=None, **kw)
            continue
        kw["metavar"] = "{" + ",".join(allowed) + "}" if allowed else name.upper().split("_")[-1]
        kw["type"] = comma_list if _is_list(f.annotation) else str
        if _is_list(f.annotation):  # a list's flag may also be repeated: --estimator a.py:A --estimator b.py:B
            kw["action"] = "extend"
        parser.add_argument(*flag_names(model, name), dest=name, default=None, **kw)


def resolve(model: type[Settings], args: argparse.Namespace | None = None, env: Mapping[str, str] | None = None,
            config_file: str | None = None):
    """Build the config from defaults < file < environment (``env``, default ``os.environ``) < flags."""
    flags = {n: getattr(args, n) for n in model.model_fields if getattr(args, n, None) is not None}
    labels = {n: flag_names(model, n)[0] for n in flags}
    environ = (os.environ if env is None else env) if model.READS_ENVIRONMENT else None
    plan = _Plan(flags, labels, environ, config_file or getattr(args, "config", None))
    token = _PLAN.set(plan)
    try:
        return model()
    except ValidationError as e:
        raise plan.error(e, model) from None
    finally:
        _PLAN.reset(token)


def build(config_cls: type[Settings], what: str, /, **values):
    """``config_cls(**values)`` — a child's configuration made by a tool — with a wrong value as a ConfigError
    naming ``what`` and the field (``values`` may hold any field name, ``model`` among them)."""
    try:
        return config_cls(**values)
    except ValidationError as e:
        err = e.errors()[0]
        field = ".".join(map(str, err["loc"]))
        raise ConfigError(f"{what}: {field}: {_problem(err, config_cls, field)}") from None


def to_zenoh(cfg: ServiceConfig):
    """The :class:`zenoh.Config` for a service: its file first, then mode, endpoints, no multicast scouting."""
    import zenoh

    if cfg.zenoh_config:
        try:
            zc = zenoh.Config.from_file(cfg.zenoh_config)
        except Exception as e:  # zenoh raises its own error type for any bad file
            raise ConfigError(f"--zenoh-config {cfg.zenoh_config}: {e}") from None
    else:
        zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    # with a Zenoh file, its endpoints stand unless a flag / variable / setting names others explicitly
    explicit = cfg.model_fields_set
    if (cfg.mode == "router" or cfg.listen) and (not cfg.zenoh_config or "listen" in explicit):
        zc.insert_json5("listen/endpoints", json.dumps(cfg.listen or [DEFAULT_ROUTER]))
    if cfg.connect and (not cfg.zenoh_config or "connect" in explicit):
        zc.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    zc.insert_json5("scouting/multicast/enabled", "false")
    init_ms = min(100, int(cfg.reconnect_max_ms))
    zc.insert_json5("connect/retry", json.dumps({"period_init_ms": init_ms, "period_max_ms": int(cfg.reconnect_max_ms),
                                                 "period_increase_factor": 2}))
    return zc
