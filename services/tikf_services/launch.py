"""Starting, waiting on and stopping the processes of a pipeline: a free port, the children of a demo or soak
(each ``tikf <service>`` in its own process group, logged to a file), waiting for liveliness, stopping."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from tikf.errors import TikfError
from tikf_services import wire
from tikf_services.config import ServiceConfig
from tikf_services.runtime import open_session

TIKF = (sys.executable, "-m", "tikf_services.cli")  # the tikf command, run by this interpreter


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Children:
    """The demo's child processes; all are stopped (SIGTERM, then SIGKILL) whatever happens."""

    def __init__(self, out: Path):
        self.out = out
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs = []

    def start(self, name: str, args: list[str], show: bool = False) -> subprocess.Popen:
        return self.start_as(name, name, args, show)

    def start_as(self, label: str, service: str, args: list[str], show: bool = False) -> subprocess.Popen:
        """Start ``tikf <service> args`` as a child known (and logged) as ``label``."""
        log = open(self.out / f"{label}.log", "wb")
        self._logs.append(log)
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        p = subprocess.Popen([*TIKF, service, *args], stdout=log,
                             stderr=None if show else log, env=env, start_new_session=True)
        self.procs[label] = p
        (self.out / "children.json").write_text(json.dumps({n: q.pid for n, q in self.procs.items()}))
        return p

    def check(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None and p.returncode != 0:
                tail = (self.out / f"{name}.log").read_text(errors="replace").strip().splitlines()[-3:]
                raise TikfError(f"{name} exited with {p.returncode}: {' | '.join(tail)}")

    def stop_all(self, timeout_s: float = 3.0) -> dict[str, int]:
        codes = stop_processes(self.procs, timeout_s)
        for f in self._logs:
            f.close()
        return codes



def wait_alive(endpoint: str, session: str, names, timeout_s: float, check: Callable[[], None] | None = None,
               zenoh_config: str | None = None) -> None:
    """Wait until every named service of ``session`` holds its liveliness token (``check`` runs between
    polls, e.g. to fail fast when a child process died)."""
    cfg = ServiceConfig(session=session, connect=[endpoint], connect_timeout_s=timeout_s, zenoh_config=zenoh_config)
    s = open_session(cfg)
    try:
        deadline = time.monotonic() + timeout_s
        prefix = wire.key(session, wire.ALIVE) + "/"
        while True:
            alive = {str(r.ok.key_expr)[len(prefix):] for r in s.liveliness().get(prefix + "*", timeout=1.0) if r.ok}
            if set(names) <= alive:
                return
            if check is not None:
                check()
            if time.monotonic() > deadline:
                raise TikfError(f"services not up after {timeout_s:g} s: {sorted(set(names) - alive)}")
            time.sleep(0.1)
    finally:
        s.close()


def stop_processes(procs: dict, timeout_s: float = 3.0) -> dict:
    """SIGTERM every child's process group (children are started with ``start_new_session``), wait up to
    ``timeout_s`` in all, SIGKILL what is left; returns the exit codes by name."""
    import subprocess

    for p in procs.values():
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    codes = {}
    for name, p in procs.items():
        try:
            codes[name] = p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            codes[name] = p.wait()
    return codes
