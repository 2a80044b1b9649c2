"""tikf health SERVICE...: whether the named services of a session are ready — each holds its liveliness token,
which a service declares once it takes its input (subscribed, kernels compiled) and which the network drops when
the service dies or loses the router. Exit status 0: all ready; 1: one or more not (named on stderr); 2: a bad
flag or no router. Made to be a container's healthcheck: it reads the same ``TIKF_*`` environment (session,
endpoint, Zenoh file) as the service beside it, and never listens."""

from __future__ import annotations

import faulthandler
import sys
from typing import ClassVar

from pydantic import Field

from tikf.errors import TikfError
from tikf_services import wire
from tikf_services.config import ServiceConfig, Settings
from tikf_services.runtime import open_session, wait_for_services

HANG_MARGIN_S = 3.0  # beyond its own bounds: opening and closing the Zenoh session


class HealthConfig(Settings):
    """The services to ask about, and the session and endpoint to ask through (read as a service reads them)."""

    POSITIONAL: ClassVar[tuple[str, ...]] = ("services",)
    FLAGS: ClassVar[dict[str, tuple[str, ...]]] = {"services": ("SERVICE",)}
    services: list[str] = Field(..., description=f"the services to check (of {', '.join(wire.SERVICES)})")
    session: str = ServiceConfig.model_fields["session"]
    connect: list[str] = ServiceConfig.model_fields["connect"]
    zenoh_config: str | None = ServiceConfig.model_fields["zenoh_config"]
    connect_timeout_s: float = Field(3.0, ge=0, le=600, description="how long to wait for the router")
    timeout_s: float = Field(2.0, ge=0, le=600, description="wait this long for the services' tokens before "
                             "answering not ready")


def run(cfg: HealthConfig) -> int:
    # a healthcheck that hangs is worse than one that fails: past its bounds (and a margin for starting Zenoh), the
    # command exits 1 with every thread's traceback on stderr
    faulthandler.dump_traceback_later(cfg.connect_timeout_s + cfg.timeout_s + HANG_MARGIN_S, exit=True)
    unknown = sorted(set(cfg.services) - set(wire.SERVICES))
    if unknown:
        raise TikfError(f"SERVICE {', '.join(unknown)}: not a tikf service (known: {', '.join(wire.SERVICES)})")
    # a client that only asks, never listens (the router's container sets TIKF_LISTEN for the router itself); the
    # Zenoh file's endpoints stand unless --connect / TIKF_CONNECT names others
    explicit = {"connect": cfg.connect} if "connect" in cfg.model_fields_set else {}
    ask = ServiceConfig(session=cfg.session, mode="client", zenoh_config=cfg.zenoh_config,
                        connect_timeout_s=cfg.connect_timeout_s, **explicit)
    s = open_session(ask)
    try:
        waited = wait_for_services(s, cfg.session, cfg.services, cfg.timeout_s)
    except TikfError as e:
        print(f"tikf health: {e}", file=sys.stderr)
        return 1
    finally:
        s.close()
    print(f"tikf health: {', '.join(cfg.services)} ready in session {cfg.session} ({waited:.1f} s)")
    return 0


def main(argv=None) -> int:
    from tikf_services.cli import tool_main

    return tool_main("health", HealthConfig, run, argv, __doc__)
