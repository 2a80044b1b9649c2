"""Separate hosts on one machine: four Linux network namespaces — surgeon, network, patient, monitor —
joined by veth links in 198.18.0.0/15 (the benchmarking range), the router and the services running
across them on their real addresses — with mutual TLS and the default-deny ACL unless ``--insecure`` — and a second
shaping backend: ``tc netem`` on the patient's link (its egress — the feedback — and, in the two-way profile, the
network's egress towards it — the commands), exported from the same :class:`tikf.network.Condition`. Needs root.

Placement (the feedback path is what the paper impairs)::

    surgeon 198.18.1.2 ── 198.18.1.1 ┐                 surgeon: surgeon-console, patient-estimator (the master is local)
    patient 198.18.2.2 ── 198.18.2.1 ├ network         network: router, network-shaper
    monitor 198.18.3.2 ── 198.18.3.1 ┘ (forwarding)    patient: patient-robot (TLS; --insecure: a UDP Zenoh link)
                                                       monitor: monitor

    tikf hosts up|down [--prefix tikf]       build / remove the namespaces
    tikf hosts run --backend app|netem       build, run one trial across the hosts, report, tear down
                   [--profile two-way|paper] both links impaired (default) or the feedback alone
                   [--insecure]             plain TCP/UDP, no TLS, no access control
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import time
from pathlib import Path
from typing import ClassVar, Literal

from pydantic import Field

from tikf.errors import TikfError
from tikf.fileio import write_text_atomic
from tikf.network import Condition, netem_args
from tikf_services.config import build
from tikf_services.launch import Children, popen, wait_alive
from tikf_services.tools.common import SecureTool, insecure_warning, output_folder, summary_line

LEAVES = {"surgeon": 1, "patient": 2, "monitor": 3}
PORT = 7447


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and p.returncode != 0:
        raise TikfError(f"ip {' '.join(args)}: {p.stderr.strip() or p.returncode}")
    return p


class Hosts:
    """The four namespaces of one topology (``prefix`` keeps parallel topologies apart)."""

    def __init__(self, prefix: str = "tikf"):
        if not prefix.isalnum() or len(prefix) > 8:
            raise TikfError(f"--prefix {prefix!r}: 1–8 letters or digits")
        self.prefix = prefix

    def ns(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def dev(self, host: str, side: str) -> str:
        """veth name: ``<prefix><link><n|l>`` (n: network side, l: leaf side), under 15 characters."""
        return f"{self.prefix}{LEAVES[host]}{side}"

    @staticmethod
    def addr(host: str, side: str) -> str:
        return f"198.18.{LEAVES[host]}.{1 if side == 'n' else 2}"

    def router_endpoints(self) -> list[str]:
        eps = [f"tcp/{self.addr(h, 'n')}:{PORT}" for h in LEAVES] + [f"udp/{self.addr('patient', 'n')}:{PORT}"]
        return ["tcp/127.0.0.1:7447", *eps]

    def connect_for(self, host: str, udp: bool = False) -> str:
        if host == "network":
            return "tcp/127.0.0.1:7447"
        return f"{'udp' if udp else 'tcp'}/{self.addr(host, 'n')}:{PORT}"

    def up(self) -> None:
        """Create the namespaces and links (removing any leftovers of the same prefix first)."""
        self.down()
        try:
            net = self.ns("network")
            _ip("netns", "add", net)
            _ip("-n", net, "link", "set", "lo", "up")
            subprocess.run(["ip", "netns", "exec", net, "sysctl", "-qw", "net.ipv4.ip_forward=1"], check=True,
                           capture_output=True)
            for host in LEAVES:
                ns, a, b = self.ns(host), self.dev(host, "n"), self.dev(host, "l")
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("link", "add", a, "type", "veth", "peer", "name", b)
                _ip("link", "set", a, "netns", net)
                _ip("link", "set", b, "netns", ns)
                _ip("-n", net, "addr", "add", f"{self.addr(host, 'n')}/24", "dev", a)
                _ip("-n", ns, "addr", "add", f"{self.addr(host, 'l')}/24", "dev", b)
                _ip("-n", net, "link", "set", a, "up")
                _ip("-n", ns, "link", "set", b, "up")
                _ip("-n", ns, "route", "add", "default", "via", self.addr(host, "n"))
        except (TikfError, subprocess.CalledProcessError):
            self.down()
            raise

    def down(self) -> None:
        """Remove the namespaces (their veths go with them); quiet when there is nothing to remove."""
        for host in ("network", *LEAVES):
            _ip("netns", "del", self.ns(host), check=False)

    def exists(self) -> bool:
        out = _ip("netns", "list", check=False).stdout
        return all(self.ns(h) in out for h in ("network", *LEAVES))

    def netem(self, host: str, condition: Condition | None, towards: str = "network") -> list[str]:
        """Apply the condition with netem to ``host``'s link: its egress (``towards`` network, from the leaf) or the
        network's egress towards it (``towards`` the host); None removes it."""
        ns, dev = (self.ns(host), self.dev(host, "l")) if towards == "network" else \
            (self.ns("network"), self.dev(host, "n"))
        if condition is None:
            subprocess.run(["tc", "-n", ns, "qdisc", "del", "dev", dev, "root"], capture_output=True)
            return []
        args = netem_args(condition)
        p = subprocess.run(["tc", "-n", ns, "qdisc", "replace", "dev", dev, "root", "netem", *args],
                           capture_output=True, text=True)
        if p.returncode != 0:
            raise TikfError(f"tc netem {' '.join(args)} on {ns}/{dev}: {p.stderr.strip()}")
        return args

    def exec_prefix(self, host: str) -> list[str]:
        """What runs a command inside ``host``'s namespace."""
        return ["ip", "netns", "exec", self.ns(host)]

    def spawn(self, host: str, argv: list[str], log) -> subprocess.Popen:
        """Start ``argv`` inside ``host``'s namespace (as a child of :class:`~tikf_services.launch.Children`)."""
        return popen([*self.exec_prefix(host), *argv], log)


def netem_available() -> tuple[bool, str]:
    """Whether this kernel has the netem qdisc (probed in a scratch namespace), and why not."""
    ns = f"tikfprobe{os.getpid()}"
    try:
        if _ip("netns", "add", ns, check=False).returncode != 0:
            return False, "cannot create a network namespace (not root?)"
        _ip("-n", ns, "link", "set", "lo", "up", check=False)
        p = subprocess.run(["tc", "-n", ns, "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms"],
                           capture_output=True, text=True)
        if p.returncode != 0:
            return False, f"tc netem is not available on this kernel ({p.stderr.strip()}; CONFIG_NET_SCH_NETEM)"
        return True, ""
    except FileNotFoundError as e:
        return False, f"{e.filename} is not installed"
    finally:
        _ip("netns", "del", ns, check=False)


class HostsConfig(SecureTool):
    """The action, the topology's condition and output; for ``wait``, whom to wait for."""

    READS_ENVIRONMENT: ClassVar[bool] = False
    POSITIONAL: ClassVar[tuple[str, ...]] = ("action",)
    FLAGS: ClassVar[dict[str, tuple[str, ...]]] = {"json_out": ("--json",)}
    action: Literal["up", "down", "run", "wait"] = Field(..., description="build the namespaces, remove them, run "
                                                         "one trial across them, or (inside one) wait for services")
    session: str = Field("hosts", pattern=r"^[A-Za-z0-9_-]{1,64}$", description="with wait: the session")
    names: list[str] = Field([], description="with wait: services whose liveliness to wait for")
    connect: str = Field("tcp/127.0.0.1:7447", description="with wait: the router")
    zenoh_config: str | None = Field(None, description="with wait: a Zenoh file (TLS)")
    prefix: str = Field("tikf", description="names of the namespaces: <prefix>-surgeon, … (1–8 letters or digits)")
    backend: Literal["app", "netem"] = Field("app", description="who shapes the traffic: app (the network-shaper) "
                                             "or netem (tc netem on the patient's link)")
    delay_ms: float = Field(7.0, ge=0, le=60_000, description="the network's mean one-way delay")
    jitter_ms: float = Field(5.0, ge=0, le=60_000, description="the delay's standard deviation")
    loss: float = Field(0.2, ge=0, le=1, description="the probability that a packet is lost")
    profile: Literal["paper", "two-way"] = Field("two-way", description="two-way: the condition on both links "
                                               "(commands and feedback), independent seeds; paper: a perfect forward "
                                               "link, the feedback alone impaired")
    duration_s: float = Field(30.0, gt=0, le=36_000, description="length of the trial")
    out: str = Field("tikf-out/hosts", description="folder for the logs, certificates and report (under <backend>/)")
    json_out: bool = Field(False, description="print the report as JSON")


class Topology:
    """One trial across the four hosts: where each service runs, its configuration, the report."""

    def __init__(self, hosts: Hosts, backend: str, condition: Condition, duration_s: float, out: Path, seed: int,
                 trial_seed: int, session: str, secure: bool, profile: str = "two-way"):
        self.hosts, self.backend, self.condition, self.out = hosts, backend, condition, out
        self.profile = profile
        self.duration_s, self.seed, self.trial_seed = duration_s, seed, trial_seed
        self.session, self.secure = session, secure
        self.listen = hosts.router_endpoints()
        self.zconf: dict[str, str] = self._secure_configs() if secure else {}
        self.certs = str(out / "certs") if secure else None
        self.warning = None if secure else insecure_warning("hosts", ", ".join(self.listen))

    def _secure_configs(self) -> dict[str, str]:
        """Certificates for the router's addresses, TLS listeners, and each client's Zenoh file, by name."""
        from tikf_services.security import client_config, make_certs, router_config

        hosts, certs = self.hosts, self.out / "certs"
        routers = [hosts.addr(h, "n") for h in LEAVES]
        make_certs(certs, sans=("IP:127.0.0.1", *(f"IP:{a}" for a in routers)),
                   remedy=f"remove {certs} to make new certificates")
        self.listen = ["tls/127.0.0.1:7447", *(f"tls/{a}:{PORT}" for a in routers)]
        docs = {"router": router_config(self.listen, certs)}
        for name, host in (("network-shaper", "network"), ("patient-estimator", "surgeon"), ("monitor", "monitor"),
                           ("patient-robot", "patient"), ("surgeon-console", "surgeon")):
            docs[name] = client_config([self.connect(host)], certs, name)
        paths = {}
        for name, doc in docs.items():
            paths[name] = write_text_atomic(certs / f"{name}.json5", json.dumps(doc, indent=1))
        return {k: str(v) for k, v in paths.items()}

    def connect(self, host: str, udp: bool = False) -> str:
        """The router's address as ``host`` dials it (TLS when secure, else TCP or UDP)."""
        if self.secure:
            return self.hosts.connect_for(host).replace("tcp/", "tls/")
        return self.hosts.connect_for(host, udp)

    def _start(self, kids: Children, host: str, label: str, config_cls, /, **values) -> None:
        """Start the child ``label`` on ``host``: its session, the router (listen for the router itself, else
        connect; the robot over UDP), its Zenoh file when secure, and ``values``."""
        service = label
        if service == "router":
            where = {"listen": self.listen}
        else:
            where = {"connect": [self.connect(host, udp=label == "patient-robot")]}
        zc = {"zenoh_config": self.zconf[label]} if label in self.zconf else {}
        cfg = build(config_cls, f"{label} configuration", session=self.session, **where, **zc, **values)
        kids.start(label, service, cfg, spawn=functools.partial(self.hosts.spawn, host))

    def start(self, kids: Children) -> None:
        """The router and the services across the hosts, the patient-robot, and — once every one holds its liveliness
        token — the surgeon's console."""
        from tikf_services.monitor import MonitorConfig
        from tikf_services.network_shaper import ShaperConfig
        from tikf_services.patient_estimator import EstimatorConfig
        from tikf_services.patient_robot import RobotConfig
        from tikf_services.router import RouterConfig
        from tikf_services.surgeon_console import ConsoleConfig

        c = self.condition
        shaper = {"delay_ms": c.delay_ms, "jitter_ms": c.jitter_ms, "loss": c.loss} if self.backend == "app" else \
            {"delay_ms": 0, "jitter_ms": 0, "loss": 0}
        if self.backend == "netem":
            self.hosts.netem("patient", c)
            if self.profile == "two-way":  # the commands too, on their way to the patient
                self.hosts.netem("patient", c, towards="patient")
        trial = {"seed": self.trial_seed, "duration_s": self.duration_s}
        self._start(kids, "network", "router", RouterConfig)
        time.sleep(1.0)
        self._start(kids, "network", "network-shaper", ShaperConfig, seed=self.seed, profile=self.profile, **shaper)
        self._start(kids, "surgeon", "patient-estimator", EstimatorConfig)
        self._start(kids, "monitor", "monitor", MonitorConfig, display=False, report_dir=str(self.out),
                    exit_after_trials=1, expect_services=["surgeon-console", "network-shaper", "patient-robot",
                                                          "patient-estimator", "monitor"])
        self._start(kids, "patient", "patient-robot", RobotConfig, **trial)
        self.wait_up(kids)
        self._start(kids, "surgeon", "surgeon-console", ConsoleConfig, lead_s=2, **trial)

    def wait_up(self, kids: Children) -> None:
        """Wait, from inside the network host, until every service holds its liveliness token."""
        tls = {"connect": "tls/127.0.0.1:7447", "zenoh_config": self.zconf["monitor"]} if self.secure else {}
        cfg = build(HostsConfig, "hosts wait configuration", action="wait", session=self.session,
                    names=["network-shaper", "patient-estimator", "monitor", "patient-robot"], **tls)
        wait = kids.run("hosts-wait", "hosts", cfg, "wait", timeout_s=120,
                        prefix=self.hosts.exec_prefix("network"))
        if wait.returncode != 0:
            raise TikfError(f"services did not come up across the hosts: {wait.stderr.strip()}")

    def report(self, kids: Children) -> dict:
        """The monitor's report once it ends, with where the trial ran."""
        code = kids.wait("monitor", self.duration_s + 60, check=False)
        if code is None:
            raise TikfError(f"no report from the monitor (see {self.out}/monitor.log)")
        report_file = self.out / "report.json"
        if code != 0 or not report_file.is_file():
            raise TikfError(f"monitor ended with {code} and no report (see {self.out}/monitor.log)")
        report = json.loads(report_file.read_text())
        report["hosts"] = {"backend": self.backend, "profile": self.profile, "secure": self.secure, "certs": self.certs,
                           "warnings": [self.warning] if self.warning else [],
                           "netem": netem_args(self.condition) if self.backend == "netem" else None,
                           "router": list(self.listen), "condition": self.condition.model_dump()}
        return report


def run_topology(hosts: Hosts, backend: str, condition: Condition, duration_s: float, out: Path, seed: int = 0,
                 trial_seed: int = 1000, session: str = "hosts", secure: bool = True, profile: str = "two-way") -> dict:
    """One trial across the four hosts with the ``app`` (network-shaper) or ``netem`` backend, both links impaired
    (``profile`` two-way) or the feedback alone (paper), secured (mutual TLS, the ACL, certificates in
    ``out/certs``) unless not ``secure``; returns the monitor's report. Every process is stopped and the namespaces
    removed afterwards, also on failure."""
    if backend not in ("app", "netem"):
        raise TikfError(f"--backend {backend!r}: app or netem")
    if profile not in ("paper", "two-way"):
        raise TikfError(f"--profile {profile!r}: paper or two-way")
    output_folder(out)
    topology = Topology(hosts, backend, condition, duration_s, out, seed, trial_seed, session, secure, profile)
    hosts.up()
    kids = Children(out)
    try:
        topology.start(kids)
        return topology.report(kids)
    finally:
        kids.stop_all(5.0)
        hosts.down()


def run(cfg: HostsConfig) -> int:
    """Do ``cfg.action``: build or remove the namespaces, run one trial across them, or (from inside one) wait
    for the services."""
    if cfg.action == "wait":
        wait_alive(cfg.connect, cfg.session, cfg.names, 90.0, zenoh_config=cfg.zenoh_config)
        return 0
    out = output_folder(Path(cfg.out) / cfg.backend) if cfg.action == "run" else None  # before any namespace
    if os.geteuid() != 0:
        raise TikfError("network namespaces need root")
    hosts = Hosts(cfg.prefix)
    if cfg.action == "up":
        hosts.up()
        print(f"hosts up: {', '.join(hosts.ns(h) for h in ('network', *LEAVES))}; router endpoints "
              f"{', '.join(hosts.router_endpoints())}")
    elif cfg.action == "down":
        hosts.down()
        print("hosts down")
    else:
        cond = Condition(delay_ms=cfg.delay_ms, jitter_ms=cfg.jitter_ms, loss=cfg.loss)
        rep = run_topology(hosts, cfg.backend, cond, cfg.duration_s, out, secure=cfg.secure, profile=cfg.profile)
        if cfg.json_out:
            print(json.dumps(rep, indent=1))
        else:
            acc, fb = rep["accuracy"], rep["network"]["feedback"]
            print(f"hosts run ({cfg.backend}, {cond.name}, profile {cfg.profile}): fit {acc['fit_percent']:.3f} %, "
                  f"RMSE {acc['rmse_mm']:.3f} mm, max {acc['max_error_mm']:.3f} mm; observed loss {fb['loss']:.3f}, "
                  f"delay p50 {fb['delay_ms']['p50']:.2f} ms; report in {out}")
            print(summary_line(rep["hosts"]["secure"], rep["hosts"]["certs"]))
    return 0


def main(argv=None) -> int:
    from tikf_services.cli import tool_main

    return tool_main("hosts", HostsConfig, run, argv, __doc__.split("\n\n")[0])
