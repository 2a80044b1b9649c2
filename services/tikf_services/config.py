"""Service configuration: one typed model per service, parsed in one place.

Precedence (lowest first): the model's defaults, ``--config FILE`` (JSON or TOML), environment variables
``TIKF_<FIELD>`` (e.g. ``TIKF_RATE_HZ=30``, ``TIKF_CONNECT=tcp/10.0.0.1:7447``), command-line flags
(``--rate-hz 30``). Lists are comma-separated in flags and environment variables. A wrong value is a
:class:`tikf.errors.ConfigError` naming the flag/variable/file and the fault.
"""

from __future__ import annotations

import argparse
import json
import os
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tikf.errors import ConfigError

ENV_PREFIX = "TIKF_"
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


class ServiceConfig(BaseModel):
    """What every service shares: its session and how it reaches Zenoh."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)
    session: str = Field("demo", pattern=r"^[A-Za-z0-9_-]{1,64}$", description="session name in tikf/<session>/…")
    mode: str = Field("client", pattern=r"^(client|peer|router)$", description="Zenoh mode")
    connect: list[str] = Field([DEFAULT_ROUTER], description="Zenoh endpoints to connect to")
    listen: list[str] = Field([], description="Zenoh endpoints to listen on")
    zenoh_config: str | None = Field(None, description="a Zenoh JSON5 config file (applied first)")
    stats_period_s: float = Field(1.0, gt=0, le=60, description="how often counters are published")
    connect_timeout_s: float = Field(10.0, ge=0, le=600, description="how long to wait for the router at start")
    log_level: str = Field("info", pattern=r"^(debug|info|warning|error)$")
    rt_priority: int = Field(0, ge=0, le=99, description="run the service's real-time loop under SCHED_FIFO at "
                             "this priority (1–99; 0: normal scheduling). Needs root or CAP_SYS_NICE")
    cpus: list[Annotated[int, Field(ge=0, le=4095)]] = Field(
        [], description="pin the service — its process and the Zenoh threads it starts — to these CPUs, e.g. 1 or "
        "0,1 (default: any); an estimator on a core of its own keeps its caches warm")


def _is_list(annotation) -> bool:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_is_list(a) for a in typing.get_args(annotation) if a is not type(None))
    return origin is list


def _is_bool(annotation) -> bool:
    return annotation is bool


def _coerce(name: str, annotation, raw: str):
    if _is_list(annotation):
        return [s.strip() for s in raw.split(",") if s.strip()]
    if _is_bool(annotation):
        low = raw.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{name}={raw!r}: expected true or false")
    return raw


def _read_file(path: str) -> dict:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"--config {path}: cannot read ({e.strerror or e})") from None
    try:
        doc = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"--config {path}: not valid {'TOML' if p.suffix == '.toml' else 'JSON'} ({e})") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"--config {path}: expected a table/object of settings")
    return {k.replace("-", "_"): v for k, v in doc.items()}


def add_flags(parser: argparse.ArgumentParser, model: type[BaseModel]) -> None:
    """One ``--field-name`` flag per field (strings; validated later with the rest)."""
    parser.add_argument("--config", metavar="FILE", help="JSON or TOML file of settings")
    for name, f in model.model_fields.items():
        flag = "--" + name.replace("_", "-")
        help_ = (f.description or "") + f" (default: {f.default!r}; env {ENV_PREFIX}{name.upper()})"
        if _is_bool(f.annotation):
            parser.add_argument(flag, dest=name, default=None, action=argparse.BooleanOptionalAction, help=help_)
        else:
            parser.add_argument(flag, dest=name, default=None, metavar=name.upper().split("_")[-1], help=help_)


def resolve(model: type[BaseModel], args: argparse.Namespace | None = None, env: typing.Mapping | None = None,
            config_file: str | None = None, **overrides):
    """Build the config from defaults < file < environment < flags < ``overrides``."""
    env = os.environ if env is None else env
    values: dict = {}
    sources: dict[str, str] = {}
    path = config_file or (getattr(args, "config", None) if args is not None else None)
    if path:
        for k, v in _read_file(path).items():
            if k not in model.model_fields:
                raise ConfigError(f"--config {path}: unknown setting {k!r}")
            values[k] = v
            sources[k] = f"--config {path}"
    for name, f in model.model_fields.items():
        var = ENV_PREFIX + name.upper()
        if var in env:
            values[name] = _coerce(var, f.annotation, env[var])
            sources[name] = f"environment {var}"
        if args is not None and getattr(args, name, None) is not None:
            raw = getattr(args, name)
            values[name] = raw if isinstance(raw, bool) else _coerce("--" + name.replace("_", "-"), f.annotation, raw)
            sources[name] = "--" + name.replace("_", "-")
    values.update(overrides)
    try:
        return model.model_validate(values)
    except ValidationError as e:
        err = e.errors()[0]
        field = str(err["loc"][0]) if err["loc"] else "?"
        src = sources.get(field, field)
        raise ConfigError(f"{src}: {err['msg']} (got {err.get('input')!r})") from None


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
    return zc
