"""A pipeline of real processes for the tests: a router on a free loopback port, services as processes (each in its
own process group, logging to a file), a client session that watches every service's stats, and a stop of all."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
import urllib.request

from tikf_services import wire
from tikf_services.launch import TIKF, free_port

# SCHED_FIFO loops as root (see test_live): on a loaded 2-core machine this keeps the ticks on time; the router too,
# or the loops that preempt it would wait on it
RT = ["--rt-priority", "10"] if os.geteuid() == 0 else []
PROMTOOL = shutil.which("promtool")
NO_PROMTOOL = "Prometheus' promtool is not installed (apt-get install prometheus; .ci/run installs it)"


class Pipeline:
    """The processes of one test and its client session (``stats``: each service's newest ServiceStats)."""

    def __init__(self, tmp_path, session: str):
        self.dir, self.session = tmp_path, session
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.common = ["--session", session, "--connect", self.ep]
        self.procs: dict[str, subprocess.Popen] = {}
        self.stats: dict[str, wire.ServiceStats] = {}
        self.lock = threading.Lock()
        self.s = None
        self.subs: list = []

    def start(self, label: str, service: str, *args: str, rt: bool = True, session: str | None = None
              ) -> subprocess.Popen:
        """``tikf <service> --session … --connect … ARGS`` (the router: ``--listen``), logged to ``<label>.log``."""
        where = ["--session", session or self.session, "--listen" if service == "router" else "--connect", self.ep]
        with open(self.dir / f"{label}.log", "a") as log:  # the child keeps its own descriptor; a restart appends
            p = subprocess.Popen([*TIKF, service, *where, *args, *(RT if rt else [])], stdout=subprocess.DEVNULL,
                                 stderr=log, start_new_session=True)
        self.procs[label] = p
        if service == "router":
            wait_listening(self.ep, p, self.dir / f"{label}.log")
        return p

    def open(self) -> None:
        """The test's client session, subscribed to every service's stats."""
        from tikf_services.config import ServiceConfig
        from tikf_services.runtime import open_session

        self.s = open_session(ServiceConfig(session=self.session, connect=[self.ep], connect_timeout_s=20))

        def on_stats(smp):
            try:
                m = wire.decode(wire.ServiceStats, smp.payload.to_bytes())
            except wire.WireError:
                return
            with self.lock:
                self.stats[m.service] = m

        self.subscribe(f"{wire.STATS}/*", on_stats)

    def subscribe(self, stream: str, callback) -> None:
        self.subs.append(self.s.declare_subscriber(wire.key(self.session, stream), callback))

    def wait_alive(self, names, timeout_s: float = 30, sessions=None) -> None:
        """Wait until every service in ``names`` holds its liveliness token in each of ``sessions`` (default: the
        pipeline's session)."""
        want = {wire.key(n, f"{wire.ALIVE}/{svc}") for n in (sessions or [self.session]) for svc in names}

        def alive() -> set[str]:
            self.check()
            return {str(r.ok.key_expr) for r in self.s.liveliness().get(f"tikf/*/{wire.ALIVE}/*", timeout=1.0)
                    if r.ok}

        until(lambda: want <= alive(), timeout_s, f"not alive after {timeout_s} s: {want - alive()}", every_s=0.1)

    def counters(self, service: str) -> dict[str, int]:
        with self.lock:
            m = self.stats.get(service)
            return dict(m.counters) if m is not None else {}

    def wait_stats(self, names, timeout_s: float = 60) -> None:
        deadline = time.monotonic() + timeout_s
        while not all(n in self.stats for n in names):
            assert time.monotonic() < deadline, f"no stats from {set(names) - set(self.stats)}: {self.logs()}"
            self.check()
            time.sleep(0.2)

    def check(self) -> None:
        """Every process still runs (else: which, and the end of its log)."""
        for label, p in self.procs.items():
            assert p.poll() is None or p.returncode == 0, f"{label} exited with {p.returncode}: {self.logs(label)}"

    def logs(self, label: str | None = None) -> str:
        names = [label] if label else list(self.procs)
        return " | ".join(f"{n}: " + " / ".join((self.dir / f"{n}.log").read_text(errors="replace")
                                                .strip().splitlines()[-3:]) for n in names)

    def kill9(self, label: str) -> None:
        """SIGKILL ``label``'s process group and reap it."""
        os.killpg(self.procs[label].pid, signal.SIGKILL)
        self.procs[label].wait()

    def wait(self, label: str, timeout_s: float) -> int:
        return self.procs[label].wait(timeout_s)

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        if self.s is not None:
            self.s.close()
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGCONT)  # a test may have stopped one
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def until(cond, timeout_s: float, what: str, every_s: float = 0.05) -> float:
    """Poll ``cond`` every ``every_s`` until it holds (else fail saying ``what``); the monotonic time it first held."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(every_s)
    return time.monotonic()


def wait_listening(ep: str, proc: subprocess.Popen | None = None, log=None, timeout_s: float = 20) -> None:
    """Wait until the router started as ``proc`` accepts TCP connections on ``ep`` (``tcp/host:port``)."""
    host, port = ep.split("/", 1)[1].rsplit(":", 1)

    def up() -> bool:
        assert proc is None or proc.poll() is None, f"the router exited: {log.read_text() if log else ''}"
        with socket.socket() as s:
            s.settimeout(0.2)
            return s.connect_ex((host, int(port))) == 0

    until(up, timeout_s, f"the router is not listening on {ep} after {timeout_s} s")


def get_json(url: str) -> dict:
    return json.loads(urllib.request.urlopen(url, timeout=5).read())


def zenoh_config(mode: str, ep: str):
    """A bare Zenoh config: a router listening on ``ep`` or a client connecting to it, no multicast scouting."""
    import zenoh

    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(mode))
    zc.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", json.dumps([ep]))
    zc.insert_json5("scouting/multicast/enabled", "false")
    return zc


def check_metrics(text: str) -> None:
    """``text`` (a /metrics page) passes ``promtool check metrics`` with nothing to say, every counter ends
    ``_total`` and no metric name carries ``ms``, ``mm``, ``counter`` or ``gauge`` as a word."""
    p = subprocess.run([PROMTOOL, "check", "metrics"], input=text, capture_output=True, text=True, timeout=30)
    assert p.returncode == 0 and not (p.stdout + p.stderr).strip(), p.stdout + p.stderr
    types = dict(re.findall(r"^# TYPE (\S+) (\S+)$", text, re.M))
    assert types, "no metric families"
    for name, kind in types.items():
        assert kind != "counter" or name.endswith("_total"), name
        assert not re.search(r"(^|_)(ms|mm|counter|gauge)(_|$)", name), name


def replay_fit(folder, trial, model, profile: str = "paper") -> float:
    """tikf's position fit % of the offline replay of a live run through the links it realized — the monitor's
    ``in-force.json`` in ``folder``, or that file itself (a soak's ``in-force-<run>.json``): the robot's command in
    force per tick, each feedback sample's arrival, when the estimator ran each tick and the newest sample it held —
    at the services' default condition and tick phases (the draws replaced by what was realized: no seed matters):
    what the live estimator's figures equal, whatever the host's own hops added."""
    from pathlib import Path

    from tikf.evaluate import evaluate
    from tikf.network import Condition
    from tikf_services.patient_estimator import EstimatorConfig
    from tikf_services.patient_robot import RobotConfig
    from tikf_services.tools.demo import realized_of

    path = Path(folder) / "in-force.json" if Path(folder).is_dir() else Path(folder)
    rz = realized_of(path, len(trial))
    assert rz is not None, f"{path}: absent or not plausible"
    ev = evaluate(model, [trial], [Condition(delay_ms=7, jitter_ms=5, loss=0.2)], n_seeds=1, base_seed=0,
                  profile=profile, tick_phase=EstimatorConfig().tick_phase, robot_phase=RobotConfig().robot_phase,
                  in_force=rz["in_force"], arrival_ns=rz["arrival_ns"],
                  tick_ns=rz["tick_ns"], newest=rz["newest"])
    return ev.runs[0].fit["tikf"]
