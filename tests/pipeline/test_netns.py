"""Separate hosts as Linux network namespaces (198.18.0.0/15), created and removed inside each test."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from tikf.errors import TikfError
from tikf.network import Condition
from tikf_services.launch import TIKF
from tikf_services.security import cert_sans
from tikf_services.tools.hosts import Hosts, netem_available, run_topology


def _netns_ok() -> tuple[bool, str]:
    if os.geteuid() != 0:
        return False, "network namespaces need root"
    p = subprocess.run(["ip", "netns", "add", "tikfprobe0"], capture_output=True, text=True)
    if p.returncode != 0:
        return False, f"ip netns is not permitted here: {p.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", "tikfprobe0"], capture_output=True)
    return True, ""


OK, WHY = _netns_ok()
pytestmark = pytest.mark.skipif(not OK, reason=WHY)
COND = Condition(delay_ms=7, jitter_ms=5, loss=0.2)


def _hosts_run(tmp_path, prefix: str, *args: str) -> tuple[dict, str]:
    """``tikf hosts run --json`` with ``args``: the report and stderr; the namespaces are gone afterwards."""
    p = subprocess.run([*TIKF, "hosts", "run", "--json", "--prefix", prefix, "--out", str(tmp_path), *args],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert not Hosts(prefix).exists()
    return json.loads(p.stdout), p.stderr


def test_pipeline_across_four_hosts_insecure(tmp_path):
    """`tikf hosts run --insecure`: router and services in four namespaces over their 198.18 addresses in plain TCP
    (the robot's sensor over a UDP link), the two-way loop by default (the commands impaired too), accurate
    estimates of both instruments, every PSM sample accounted for, every namespace removed afterwards — and the run
    says it is insecure on stderr and in the report."""
    rep, err = _hosts_run(tmp_path, f"t{os.getpid() % 10000}", "--insecure", "--duration-s", "15")
    assert rep["hosts"]["profile"] == "two-way" and rep["accounting"]["forward"]["dropped_by_shaper"] > 0
    # (two-way: now lags the commands in flight — offline 96.5–97 % for this trial and condition)
    assert rep["accuracy"]["fit_percent"] > 95.0, (rep["accuracy"], rep["samples"], rep["network"]["feedback"])
    assert set(rep["instruments"]) == {"right", "left"}
    assert all(e.startswith(("tcp/127.0.0.1", "tcp/198.18.", "udp/198.18.")) for e in rep["hosts"]["router"])
    acct = rep["accounting"]
    assert acct["published"] == acct["delivered"] + acct["dropped_by_shaper"] + acct["rejected"]
    assert 0.1 < rep["network"]["feedback"]["loss"] < 0.3
    assert all(v["alive"] for k, v in rep["liveliness"].items() if v["expected"])
    warning = [line for line in err.splitlines() if line.startswith("tikf hosts: WARNING: insecure run")]
    assert len(warning) == 1 and rep["hosts"]["secure"] is False and rep["hosts"]["warnings"] == warning


def test_secure_by_default_across_hosts(tmp_path):
    """`tikf hosts run --profile paper` with no security flag uses mutual TLS and the default-deny ACL: certificates
    carry the router's 198.18 addresses, every listener is TLS, every role does its job, the commands' link stays
    perfect and the estimate accurate."""
    rep, err = _hosts_run(tmp_path, f"s{os.getpid() % 10000}", "--profile", "paper", "--duration-s", "12")
    assert rep["hosts"]["profile"] == "paper" and rep["accounting"]["forward"]["dropped_by_shaper"] == 0
    assert rep["hosts"]["secure"] is True and rep["hosts"]["warnings"] == [] and "insecure" not in err
    assert all(e.startswith("tls/") for e in rep["hosts"]["router"])
    certs = tmp_path / "app" / "certs"
    assert rep["hosts"]["certs"] == str(certs)
    assert {"IP:198.18.1.1", "IP:198.18.2.1", "IP:198.18.3.1"} <= cert_sans(certs / "router.pem")
    assert rep["accuracy"]["fit_percent"] > 99.0
    assert rep["accounting"]["unaccounted"] == 0


def test_teardown_after_a_failure(tmp_path, monkeypatch):
    """A failure while the (secured) topology runs still stops every process and removes every namespace."""
    hosts = Hosts(f"f{os.getpid() % 10000}")
    calls = []
    real = Hosts.spawn

    def failing(self, host, argv, log):
        calls.append(host)
        if len(calls) == 3:
            raise TikfError("injected failure")
        return real(self, host, argv, log)

    monkeypatch.setattr(Hosts, "spawn", failing)
    with pytest.raises(TikfError, match="injected"):
        run_topology(hosts, "app", COND, 5.0, tmp_path)
    assert not hosts.exists()
    assert not [a for a in subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout.splitlines()
                if f"{hosts.prefix}-" in a]


NETEM, NETEM_WHY = netem_available() if OK else (False, WHY)


@pytest.mark.skipif(not NETEM, reason=NETEM_WHY)
def test_netem_backend_agrees_with_the_application_shaper(tmp_path):
    """The same condition applied by tc netem on the patient's link and by the network-shaper gives the
    estimator accuracies within 1 percentage point."""
    app = run_topology(Hosts(f"a{os.getpid() % 10000}"), "app", COND, 30.0, tmp_path / "app")
    netem = run_topology(Hosts(f"n{os.getpid() % 10000}"), "netem", COND, 30.0, tmp_path / "netem")
    assert abs(app["accuracy"]["fit_percent"] - netem["accuracy"]["fit_percent"]) <= 1.0
    assert netem["hosts"]["netem"] == ["delay", "7ms", "5ms", "distribution", "normal", "loss", "random", "20%"]


def test_netem_arguments_come_from_the_condition():
    """The netem backend is the same Condition exported (checked without the kernel module)."""
    from tikf.network import GilbertElliott, netem_args

    assert netem_args(Condition(delay_ms=100, jitter_ms=30, ge=GilbertElliott(p=0.05, r=0.25))) == [
        "delay", "100ms", "30ms", "distribution", "normal", "loss", "gemodel", "5%", "25%", "100%", "0%"]
