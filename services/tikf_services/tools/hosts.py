"""Separate hosts on one machine: four Linux network namespaces — surgeon, network, patient, monitor —
joined by veth links in 198.18.0.0/15 (the benchmarking range), the router and the services running
across them on their real addresses, and a second shaping backend: ``tc netem`` on the patient's link,
exported from the same :class:`tikf.network.Condition`. Needs root.

Placement (the feedback path is what the paper impairs)::

    surgeon 198.18.1.2 ── 198.18.1.1 ┐                 surgeon: surgeon-console (--streams mtm), patient-estimator
    patient 198.18.2.2 ── 198.18.2.1 ├ network         network: router, network-shaper
    monitor 198.18.3.2 ── 198.18.3.1 ┘ (forwarding)    patient: the robot's sensor (surgeon-console --follow
                                                                --streams psm, over a UDP Zenoh link)
                                                       monitor: monitor

    tikf hosts up|down [--prefix tikf]       build / remove the namespaces
    tikf hosts run --backend app|netem       build, run one trial across the hosts, report, tear down
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from tikf.errors import TikfError
from tikf.network import Condition, netem_args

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

    def netem(self, host: str, condition: Condition | None) -> list[str]:
        """Apply the condition with netem to the egress of ``host``'s leaf link (None: remove it)."""
        ns, dev = self.ns(host), self.dev(host, "l")
        if condition is None:
            subprocess.run(["tc", "-n", ns, "qdisc", "del", "dev", dev, "root"], capture_output=True)
            return []
        args = netem_args(condition)
        p = subprocess.run(["tc", "-n", ns, "qdisc", "replace", "dev", dev, "root", "netem", *args],
                           capture_output=True, text=True)
        if p.returncode != 0:
            raise TikfError(f"tc netem {' '.join(args)} on {ns}/{dev}: {p.stderr.strip()}")
        return args

    def spawn(self, host: str, argv: list[str], log) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.ns(host), *argv], stdout=log, stderr=log,
                                start_new_session=True)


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


def run_topology(hosts: Hosts, backend: str, condition: Condition, duration_s: float, out: Path, seed: int = 0,
                 trial_seed: int = 1000, session: str = "hosts", secure: bool = False) -> dict:
    """One trial across the four hosts with the ``app`` (network-shaper) or ``netem`` backend; returns the
    monitor's report. Every process is stopped and the namespaces removed afterwards, also on failure."""
    if backend not in ("app", "netem"):
        raise TikfError(f"--backend {backend!r}: app or netem")
    out.mkdir(parents=True, exist_ok=True)
    py = [sys.executable, "-m", "tikf_services.cli"]
    procs: list[subprocess.Popen] = []
    logs = []

    def start(host, name, *args, log_name=None):
        f = open(out / f"{log_name or name}.log", "wb")
        logs.append(f)
        procs.append(hosts.spawn(host, [*py, name, "--session", session, *args], f))

    zconf: dict[str, list[str]] = {}
    listen = ",".join(hosts.router_endpoints())
    if secure:
        from tikf_services.security import client_config, make_certs, router_config

        certs = out / "certs"
        routers = [hosts.addr(h, "n") for h in LEAVES]
        make_certs(certs, sans=("IP:127.0.0.1", *(f"IP:{a}" for a in routers)))
        eps = ["tls/127.0.0.1:7447", *(f"tls/{a}:{PORT}" for a in routers)]
        listen = ",".join(eps)
        docs = {"router": router_config(eps, certs)}
        for name, host in (("network-shaper", "network"), ("patient-estimator", "surgeon"), ("monitor", "monitor"),
                           ("patient-sensor", "patient"), ("surgeon-console", "surgeon")):
            docs[name] = client_config([hosts.connect_for(host).replace("tcp/", "tls/")], certs, name)
        for name, doc in docs.items():
            path = certs / f"{name}.json5"
            path.write_text(json.dumps(doc, indent=1))
            zconf[name] = ["--zenoh-config", str(path)]
    connect = (lambda host, udp=False: hosts.connect_for(host).replace("tcp/", "tls/")) if secure else \
        hosts.connect_for
    hosts.up()
    try:
        shaper = ["--seed", str(seed)]
        if backend == "app":
            shaper += ["--delay-ms", str(condition.delay_ms), "--jitter-ms", str(condition.jitter_ms),
                       "--loss", str(condition.loss)]
        else:
            shaper += ["--delay-ms", "0", "--jitter-ms", "0", "--loss", "0"]
            hosts.netem("patient", condition)
        start("network", "router", "--listen", listen, *zconf.get("router", []))
        time.sleep(1.0)
        start("network", "network-shaper", "--connect", connect("network"), *shaper,
              *zconf.get("network-shaper", []))
        start("surgeon", "patient-estimator", "--connect", connect("surgeon"), *zconf.get("patient-estimator", []))
        start("monitor", "monitor", "--connect", connect("monitor"), "--no-display", "--report-dir",
              str(out), "--exit-after-trials", "1", "--expect-services",
              "surgeon-console,network-shaper,patient-estimator,monitor", *zconf.get("monitor", []))
        trial = ["--seed", str(trial_seed), "--duration-s", str(duration_s)]
        start("patient", "surgeon-console", "--connect", connect("patient", udp=True), "--follow",
              "--streams", "psm", *trial, *zconf.get("patient-sensor", []), log_name="patient-sensor")
        # wait (from inside the network host) until every service holds its liveliness token
        wait_args = ["--connect", "tls/127.0.0.1:7447", "--zenoh-config", zconf["monitor"][1]] if secure else []
        wait = subprocess.run(["ip", "netns", "exec", hosts.ns("network"), *py, "hosts", "wait", "--session", session,
                               "--names", "network-shaper,patient-estimator,monitor,patient-sensor", *wait_args],
                              capture_output=True, text=True, timeout=120)
        if wait.returncode != 0:
            raise TikfError(f"services did not come up across the hosts: {wait.stderr.strip()}")
        start("surgeon", "surgeon-console", "--connect", connect("surgeon"), "--streams", "mtm",
              "--lead-s", "2", *trial, *zconf.get("surgeon-console", []))
        monitor = procs[3]
        try:
            monitor.wait(duration_s + 60)
        except subprocess.TimeoutExpired:
            raise TikfError(f"no report from the monitor (see {out}/monitor.log)") from None
        report_file = out / "report.json"
        if monitor.returncode != 0 or not report_file.is_file():
            raise TikfError(f"monitor ended with {monitor.returncode} and no report (see {out}/monitor.log)")
        report = json.loads(report_file.read_text())
        report["hosts"] = {"backend": backend, "secure": secure,
                           "netem": netem_args(condition) if backend == "netem" else None,
                           "router": listen.split(","), "condition": condition.model_dump()}
        return report
    finally:
        from tikf_services.launch import stop_processes

        stop_processes(dict(enumerate(procs)), 5.0)
        for f in logs:
            f.close()
        hosts.down()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tikf hosts", description=__doc__.split("\n\n")[0])
    p.add_argument("action", choices=("up", "down", "run", "wait"))
    p.add_argument("--session", default="hosts", help="with wait: the session")
    p.add_argument("--names", default="", help="with wait: services whose liveliness to wait for")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="with wait: the router")
    p.add_argument("--zenoh-config", default=None, help="with wait: a Zenoh file (TLS)")
    p.add_argument("--secure", action="store_true", help="with run: mutual TLS and the default-deny ACL")
    p.add_argument("--prefix", default="tikf")
    p.add_argument("--backend", default="app", choices=("app", "netem"))
    p.add_argument("--delay-ms", type=float, default=7.0)
    p.add_argument("--jitter-ms", type=float, default=5.0)
    p.add_argument("--loss", type=float, default=0.2)
    p.add_argument("--duration-s", type=float, default=30.0)
    p.add_argument("--out", default="tikf-out/hosts")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    try:
        if a.action == "wait":
            from tikf_services.launch import wait_alive

            wait_alive(a.connect, a.session, [n for n in a.names.split(",") if n], 90.0, zenoh_config=a.zenoh_config)
            return 0
        if os.geteuid() != 0:
            raise TikfError("network namespaces need root")
        hosts = Hosts(a.prefix)
        if a.action == "up":
            hosts.up()
            print(f"hosts up: {', '.join(hosts.ns(h) for h in ('network', *LEAVES))}; router endpoints "
                  f"{', '.join(hosts.router_endpoints())}")
        elif a.action == "down":
            hosts.down()
            print("hosts down")
        else:
            cond = Condition(delay_ms=a.delay_ms, jitter_ms=a.jitter_ms, loss=a.loss)
            rep = run_topology(hosts, a.backend, cond, a.duration_s, Path(a.out) / a.backend, secure=a.secure)
            if a.json:
                print(json.dumps(rep, indent=1))
            else:
                acc, fb = rep["accuracy"], rep["network"]["feedback"]
                print(f"hosts run ({a.backend}, {cond.name}): fit {acc['fit_percent']:.3f} %, RMSE "
                      f"{acc['rmse_mm']:.3f} mm, max {acc['max_error_mm']:.3f} mm; observed loss {fb['loss']:.3f}, "
                      f"delay p50 {fb['delay_ms']['p50']:.2f} ms; report in {Path(a.out) / a.backend}")
        return 0
    except TikfError as e:
        print(f"tikf hosts: error: {e}", file=sys.stderr)
        return 2
