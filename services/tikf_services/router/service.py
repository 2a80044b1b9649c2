"""The Zenoh router: a Python session in router mode (no external binary)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tikf_services.config import DEFAULT_ROUTER, ServiceConfig
from tikf_services.runtime import Service, Stopper, log, open_session, set_realtime


class RouterConfig(ServiceConfig):
    mode: Literal["router"] = Field("router", description="always router")
    listen: list[str] = Field([DEFAULT_ROUTER], description="endpoints to listen on, e.g. tcp/127.0.0.1:7447")
    connect: list[str] = Field([], description="other routers to connect to")


def run(cfg: RouterConfig, stop: Stopper | None = None) -> int:
    stop = stop or Stopper()
    # before the session opens, so that Zenoh's threads — which do all of a router's work — inherit it
    sched = set_realtime(cfg.rt_priority)
    session = open_session(cfg, stop)
    svc = None
    try:
        svc = Service("router", cfg, stop, session=session)
        log.info("router %s listening on %s, %s", session.info.zid(), ", ".join(cfg.listen), sched)
        while not stop.wait(0.2):
            svc.beat()
            svc.gauges["peers"] = float(len(list(session.info.peers_zid())))
            svc.maybe_publish_stats()
        return 0
    finally:
        if svc is not None:
            svc.close()
        session.close()


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    return service_main("router", RouterConfig, run, argv, __doc__)
