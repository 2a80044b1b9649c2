"""tikf replay FILE.mcap: republish a recording onto the wire, on the same keys (under ``--session``, default the
recorded session), at real time × ``--speed`` (0: as fast as possible), each message re-timed so that it arrives
exactly as old as it was when it was recorded, and each trial's announcements re-timed to one start time (a live
monitor takes them for one trial, as the recording did). A live monitor reads the trial's clock in real time:
faster than that, raise its ``--max-ahead-ms``."""

from __future__ import annotations

import logging
import sys

from pydantic import Field

from tikf.errors import DataError
from tikf.recording import read
from tikf_services import wire
from tikf_services.config import ServiceConfig
from tikf_services.monitor.recorder import replay, split_key
from tikf_services.runtime import Service, Stopper, publisher

log = logging.getLogger("tikf.replay")

NAME = "replay"


class ReplayConfig(ServiceConfig):
    """What to replay, how fast and where (plus the shared transport settings)."""

    file: str = Field(..., description="the MCAP recording (also the first positional argument)")
    session: str | None = Field(None, pattern=r"^[A-Za-z0-9_-]{1,64}$",
                                description="session to publish under (default: the recorded one)")
    speed: float = Field(1.0, ge=0, le=1000, description="real time × speed; 0: as fast as possible")
    retime: bool = Field(True, description="move wall-clock timestamps to the time of replay")
    lead_s: float = Field(0.5, ge=0, le=60, description="wait after connecting before the first message, seconds")


def recorded_session(path) -> str:
    """The session of a recording's first message (DataError for an empty or unreadable one)."""
    rd = read(path)
    try:
        for topic, _doc, _log, _pub in rd:
            where = split_key(topic)
            if where:
                return where[0]
    finally:
        rd.close()
    raise DataError(path, "no tikf messages in the recording")


def run(cfg: ReplayConfig, stop: Stopper | None = None, session=None) -> int:
    import zenoh

    stop = stop or Stopper()
    cfg = cfg.model_copy(update={"session": cfg.session or recorded_session(cfg.file)})
    svc = Service(NAME, cfg, stop, session)
    pubs = []
    try:
        def declare(key: str):
            try:  # the recorded stream's encoding; a key tikf does not know is replayed as it was
                cls = wire.message_of(key.split("/", 2)[2])
            except (KeyError, IndexError):
                pub = svc.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            else:
                pub = publisher(svc.session, key, cls, congestion_control=zenoh.CongestionControl.BLOCK)
            pubs.append(pub)
            return pub

        def should_stop() -> bool:
            svc.idle()
            return stop.is_set()

        stop.wait(cfg.lead_s)  # let the router tell us about the subscribers first
        res = replay(cfg.file, cfg.session, declare, speed=cfg.speed, should_stop=should_stop,
                     sleep=stop.wait, retime=cfg.retime)
        svc.counters.inc("published", res["published"])
        print(f"tikf replay: {res['published']} messages on {len(res['by_topic'])} keys from {cfg.file} to session "
              f"{cfg.session}" + (" (stopped)" if res["stopped"] else "")
              + (" (the recording is truncated: replayed its complete part)" if res["truncated"] else ""),
              file=sys.stderr)
        return 0
    finally:
        for p in pubs:
            try:
                p.undeclare()
            except Exception:  # the session may already be gone
                pass
        svc.close()


def _value_flags() -> set[str]:
    flags = {"--config"}
    for name, f in ReplayConfig.model_fields.items():
        if f.annotation is not bool:
            flags.add("--" + name.replace("_", "-"))
    return flags


def _with_file_flag(argv: list[str]) -> list[str]:
    """``FILE.mcap`` (the first argument that is neither a flag nor a flag's value) becomes ``--file FILE.mcap``."""
    takes_value = _value_flags()
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in takes_value and i + 1 < len(argv):
            out += [a, argv[i + 1]]
            i += 2
            continue
        if not a.startswith("-") and "--file" not in out:
            out += ["--file", a]
        else:
            out.append(a)
        i += 1
    return out


def main(argv=None) -> int:
    from tikf_services.cli import service_main

    argv = _with_file_flag(list(sys.argv[1:] if argv is None else argv))
    if not {"--file", "-h", "--help"} & set(argv):
        print("usage: tikf replay FILE.mcap [--speed 1] [--session NAME] [--connect ENDPOINT] ...\n"
              "tikf replay: error: FILE.mcap is required", file=sys.stderr)
        return 2
    return service_main(NAME, ReplayConfig, run, argv, __doc__)


if __name__ == "__main__":
    raise SystemExit(main())
