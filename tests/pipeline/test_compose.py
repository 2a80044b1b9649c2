"""docker-compose.yml cannot be started here (no Docker engine), so it is validated: it parses, every
service's command is a valid `tikf` invocation under its environment, and the endpoints agree."""

from __future__ import annotations

import json
import subprocess

import pytest
import yaml
from support import ROOT  # noqa: E402

from tikf_services.launch import TIKF

COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = ("router", "surgeon-console", "network-shaper", "patient-robot", "patient-estimator", "monitor")


def _resolved(name: str) -> dict:
    """Run the service's compose command with its compose environment and --print-config."""
    svc = COMPOSE["services"][name]
    env = {"PATH": "/usr/bin:/bin", **{k: str(v) for k, v in svc.get("environment", {}).items()}}
    p = subprocess.run([*TIKF, *svc["command"], "--print-config"], capture_output=True,
                       text=True, env=env, timeout=120)
    assert p.returncode == 0, f"{name}: {p.stderr}"
    return json.loads(p.stdout)


def test_compose_has_the_six_services_from_one_image():
    """The router and the five services of the loop are all there, built from deploy/Dockerfile as one image."""
    assert set(COMPOSE["services"]) == set(SERVICES)
    build = COMPOSE["services"]["router"]["build"]
    assert (ROOT / build["context"] / build["dockerfile"]).is_file()
    assert {s["image"] for s in COMPOSE["services"].values()} == {"tikf:latest"}
    dockerfile = (ROOT / "deploy" / "Dockerfile").read_text()
    assert "pip install ." in dockerfile and 'ENTRYPOINT ["tikf"]' in dockerfile


@pytest.mark.parametrize("name", SERVICES)
def test_each_command_is_a_valid_invocation(name):
    """Each service's command parses as a tikf invocation with its environment, in the same session."""
    cfg = _resolved(name)
    assert cfg["session"] == "demo"


def test_endpoints_agree():
    """Every client connects to the address the router listens on, by the router's service name."""
    listen = _resolved("router")["listen"]
    assert listen == ["tcp/0.0.0.0:7447"]
    for name in SERVICES[1:]:
        cfg = _resolved(name)
        assert cfg["mode"] == "client" and cfg["connect"] == ["tcp/router:7447"], name
    assert "127.0.0.1:7447:7447" in COMPOSE["services"]["router"]["ports"]


def test_monitor_report_is_reachable_from_the_host():
    """The monitor writes its report into a folder the host mounts."""
    cfg = _resolved("monitor")
    vols = COMPOSE["services"]["monitor"]["volumes"]
    assert any(v.endswith(":" + cfg["report_dir"]) for v in vols)


def test_lowlatency_zenoh_file_loads_and_two_sessions_talk_with_it():
    """deploy/zenoh-lowlatency.json5 is a valid Zenoh file that turns the low-latency transport on (QoS off), and
    a router and a client both using it deliver a put — both ends of a link must agree, so it is tried on both."""
    import time

    from tikf_services.config import ServiceConfig, to_zenoh
    from tikf_services.launch import free_port
    from tikf_services.runtime import open_session

    path = str(ROOT / "deploy" / "zenoh-lowlatency.json5")
    zc = to_zenoh(ServiceConfig(zenoh_config=path))
    assert json.loads(zc.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(zc.get_json("transport/unicast/qos/enabled")) is False
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ServiceConfig(mode="router", listen=[ep], connect=[], zenoh_config=path))
    client = sub = None
    try:
        got = []
        sub = router.declare_subscriber("tikf/ll/x", lambda s: got.append(s.payload.to_bytes()))
        client = open_session(ServiceConfig(connect=[ep], zenoh_config=path))
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            client.put("tikf/ll/x", b"hello")
            time.sleep(0.1)
        assert got and got[0] == b"hello"
    finally:
        if sub is not None:
            sub.undeclare()
        if client is not None:
            client.close()
        router.close()
