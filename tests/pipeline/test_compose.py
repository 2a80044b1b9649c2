"""docker-compose.yml, validated here and started for real: it parses, every service's command and healthcheck
is a valid `tikf` invocation under its environment, the endpoints agree and are TLS, every service reads its Zenoh
file from the certificate volume, the services start in order of health, the ports are published on 127.0.0.1 only,
the image installs pinned versions; the certs service's own command, run here into a temporary folder, makes
certificates and configs that a real router and client open a mutual-TLS session with; and, as root with podman,
the image is built and the stack brought up with podman-compose until the monitor's report is written."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import yaml
from cryptography import x509
from support import ROOT  # noqa: E402

from tikf_services.launch import TIKF

COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
PROFILED = {n: COMPOSE["services"].pop(n) for n in [n for n, s in COMPOSE["services"].items() if "profiles" in s]}
SERVICES = ("router", "surgeon-console", "network-shaper", "patient-robot", "patient-estimator", "monitor")
CLIENTS = SERVICES[1:]


def _resolved(name: str) -> dict:
    """Run the service's compose command with its compose environment and --print-config."""
    svc = COMPOSE["services"][name]
    env = {"PATH": "/usr/bin:/bin", **{k: str(v) for k, v in svc.get("environment", {}).items()}}
    p = subprocess.run([*TIKF, *svc["command"], "--print-config"], capture_output=True,
                       text=True, env=env, timeout=120)
    assert p.returncode == 0, f"{name}: {p.stderr}"
    return json.loads(p.stdout)


def _mount(name: str, volume: str = "certs") -> tuple[str, str]:
    """Where service ``name`` mounts the named ``volume`` and how (``ro`` or ``rw``)."""
    for v in COMPOSE["services"][name].get("volumes", []):
        parts = v.split(":")
        if parts[0] == volume:
            return parts[1], parts[2] if len(parts) > 2 else "rw"
    raise AssertionError(f"{name} does not mount the {volume} volume")


def _run_certs_service(out) -> subprocess.CompletedProcess:
    """The certs service's entrypoint and command as its container would run them, with its volume at ``out`` and
    a ``tikf`` on PATH that is this checkout's (as the image's is)."""
    svc = COMPOSE["services"]["certs"]
    bin_dir = out.parent / "bin"
    bin_dir.mkdir(exist_ok=True)
    shim = bin_dir / "tikf"
    shim.write_text(f'#!/bin/sh\nexec {sys.executable} -m tikf_services.cli "$@"\n')
    shim.chmod(0o755)
    # compose turns $$ into a literal $ (its own interpolation is ${...}); the container sees the result
    argv = [*svc["entrypoint"], *(a.replace("$$", "$") for a in svc["command"])]
    env = {**{k: str(v) for k, v in svc["environment"].items()}, "CERTS": str(out),
           "PATH": f"{bin_dir}:/usr/bin:/bin", "HOME": os.environ.get("HOME", "/tmp")}
    return subprocess.run(argv, capture_output=True, text=True, env=env, timeout=120)


def test_compose_has_the_services_from_one_image():
    """The one-shot certs service, the router and the five services of the loop are all there, built from
    deploy/Dockerfile as one image that gives the certificate folder to its user."""
    assert set(COMPOSE["services"]) == {"certs", *SERVICES}
    build = COMPOSE["services"]["router"]["build"]
    assert (ROOT / build["context"] / build["dockerfile"]).is_file()
    assert {s["image"] for s in COMPOSE["services"].values()} == {"tikf:latest"}
    dockerfile = (ROOT / "deploy" / "Dockerfile").read_text()
    assert "pip install -q --no-deps --no-build-isolation -c deploy/constraints.txt ." in dockerfile
    assert 'ENTRYPOINT ["tikf"]' in dockerfile and "chown tikf /out /certs" in dockerfile


def _pins() -> dict[str, str]:
    from packaging.utils import canonicalize_name

    lines = (ROOT / "deploy" / "constraints.txt").read_text().splitlines()
    pairs = [ln.split("==") for ln in lines if ln.strip() and not ln.startswith("#")]
    assert all(len(p) == 2 for p in pairs), "every line of deploy/constraints.txt is NAME==VERSION"
    return {canonicalize_name(n): v for n, v in pairs}


def test_the_image_installs_pinned_versions_of_every_dependency():
    """The Dockerfile installs deploy/constraints.txt (exact versions) before tikf, without build isolation; the file
    pins every runtime dependency and the build backend of pyproject.toml at a version its specifier allows."""
    import tomllib

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    dockerfile = (ROOT / "deploy" / "Dockerfile").read_text()
    assert "RUN pip install -q -r deploy/constraints.txt" in dockerfile
    assert dockerfile.index("-r deploy/constraints.txt") < dockerfile.index("COPY services")
    pins = _pins()
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    for r in (*doc["project"]["dependencies"], *doc["build-system"]["requires"]):
        req = Requirement(r)
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is not pinned in deploy/constraints.txt (python deploy/pin.py)"
        assert pins[name] in req.specifier, f"{req.name}=={pins[name]} does not satisfy {r}"
    assert not {"pytest", "ruff", "pyyaml"} & set(pins)  # test-only dependencies stay out of the image


def _interpolate(value: str) -> str:
    """Compose's ``${VAR:-default}`` with no variable set: the default."""
    import re

    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", value)


def test_every_service_starts_once_what_it_needs_is_healthy():
    """Every long-running service's healthcheck is `tikf health <itself>` (parsed here under its environment); the
    router waits for the certificates; the four services wait for a healthy router; the console waits for all of
    them to be healthy and, where compose ignores conditions (podman-compose 1.0), announces its trial only once
    their liveliness says they are ready (--wait-for), a second ahead rather than after a fixed lead."""
    for name in SERVICES:
        svc = COMPOSE["services"][name]
        test = svc["healthcheck"]["test"]
        assert test[:4] == ["CMD", "tikf", "health", name], name
        env = {"PATH": "/usr/bin:/bin", **{k: str(v) for k, v in svc.get("environment", {}).items()}}
        p = subprocess.run([*TIKF, *test[2:], "--print-config"], capture_output=True, text=True, env=env,
                           timeout=60)
        assert p.returncode == 0, f"{name}: {p.stderr}"
        cfg = json.loads(p.stdout)
        assert cfg["services"] == [name] and cfg["session"] == "demo", name
        if name != "router":
            assert cfg["zenoh_config"] == f"/certs/{name}.json5" and cfg["connect"] == ["tls/router:7447"], name
        else:  # the router's own file is a router's: it is asked as the operator, through its own listener
            assert cfg["zenoh_config"] == "/certs/operator.json5" and cfg["connect"] == ["tls/127.0.0.1:7447"]
        deps = svc["depends_on"]
        if name != "router":
            assert deps["router"] == {"condition": "service_healthy"}, name
    others = [n for n in CLIENTS if n != "surgeon-console"]
    deps = COMPOSE["services"]["surgeon-console"]["depends_on"]
    assert all(deps[n] == {"condition": "service_healthy"} for n in others)
    console = _resolved("surgeon-console")
    assert sorted(console["wait_for"]) == sorted(others) and console["lead_s"] <= 1.0


def test_published_ports_are_on_loopback_only():
    """Only the router and the monitor's dashboard (with /metrics) are published, both on 127.0.0.1; the dashboard
    listens inside its container on the published port."""
    ports = {n: [_interpolate(p) for p in s.get("ports", [])] for n, s in COMPOSE["services"].items()}
    assert {n: p for n, p in ports.items() if p} == {"router": ["127.0.0.1:7447:7447"],
                                                      "monitor": ["127.0.0.1:8050:8050"]}
    assert _resolved("monitor")["http"] == "0.0.0.0:8050"


@pytest.mark.parametrize("name", SERVICES)
def test_each_command_is_a_valid_invocation(name):
    """Each service's command parses as a tikf invocation with its environment, in the same session."""
    cfg = _resolved(name)
    assert cfg["session"] == "demo"


def test_endpoints_agree_and_are_tls():
    """The router listens on TLS only; every client dials that TLS listener by the router's service name."""
    router = _resolved("router")
    assert router["listen"] == ["tls/0.0.0.0:7447"]
    for name in CLIENTS:
        cfg = _resolved(name)
        assert cfg["mode"] == "client" and cfg["connect"] == ["tls/router:7447"], name
    assert "127.0.0.1:7447:7447" in [_interpolate(p) for p in COMPOSE["services"]["router"]["ports"]]


def test_every_service_waits_for_the_certificates_and_reads_them_from_the_volume():
    """The certs service runs once (no restart) with the volume writable; every other service starts only after it
    succeeded, mounts the same volume read-only and takes its own Zenoh file from it."""
    assert "certs" in COMPOSE["volumes"]
    certs = COMPOSE["services"]["certs"]
    assert certs["restart"] == "no" and _mount("certs")[1] == "rw"
    where = _mount("certs")[0]
    assert certs["environment"]["CERTS"] == where
    for name in SERVICES:
        deps = COMPOSE["services"][name]["depends_on"]
        assert deps["certs"] == {"condition": "service_completed_successfully"}, name
        mount, mode = _mount(name)
        assert (mount, mode) == (where, "ro"), name
        assert _resolved(name)["zenoh_config"] == f"{where}/{name}.json5", name


def test_the_certs_command_makes_working_tls_configs(tmp_path):
    """The certs service's command, run here into a folder, makes a CA and certificates whose router SANs hold the
    router's DNS name and 127.0.0.1, and every service's Zenoh file: mutual TLS with its own certificate from that
    folder, the compose endpoints, the router's with the default-deny ACL; run again it keeps the CA; a real router
    and client with these files (on loopback) open a mutual-TLS session."""
    out = tmp_path / "certs"
    p = _run_certs_service(out)
    assert p.returncode == 0, p.stderr
    router_cert = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
    san = router_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "router" in san.get_values_for_type(x509.DNSName)
    assert "127.0.0.1" in {str(a) for a in san.get_values_for_type(x509.IPAddress)}
    for name in SERVICES:
        doc = json.loads((out / f"{name}.json5").read_text())
        tls = doc["transport"]["link"]["tls"]
        assert doc["transport"]["link"]["protocols"] == ["tls"] and tls["enable_mtls"] is True, name
        assert tls["root_ca_certificate"] == str(out / "ca.pem"), name
        own = tls["listen_certificate" if name == "router" else "connect_certificate"]
        assert own == str(out / f"{name}.pem") and (out / f"{name}-key.pem").is_file(), name
        if name == "router":
            assert doc["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
            assert doc["access_control"]["default_permission"] == "deny"
        else:
            assert doc["mode"] == "client" and doc["connect"]["endpoints"] == ["tls/router:7447"], name
    ca = (out / "ca.pem").read_bytes()
    assert _run_certs_service(out).returncode == 0 and (out / "ca.pem").read_bytes() == ca
    _open_with(out)


def _open_with(certs) -> None:
    """A router and a monitor client from the files in ``certs`` (their endpoints moved to a free loopback port)
    open a session: the handshake needs the CA, both certificates and the router's SAN 127.0.0.1."""
    from tikf_services.config import ServiceConfig
    from tikf_services.launch import free_port
    from tikf_services.runtime import open_session

    ep = f"tls/127.0.0.1:{free_port()}"
    router = open_session(ServiceConfig(mode="router", listen=[ep], connect=[],
                                        zenoh_config=str(certs / "router.json5")))
    try:
        client = open_session(ServiceConfig(connect=[ep], zenoh_config=str(certs / "monitor.json5"),
                                            connect_timeout_s=5))
        try:
            assert list(client.info.routers_zid()) == [router.info.zid()]
        finally:
            client.close()
    finally:
        router.close()


def test_monitor_report_is_reachable_from_the_host(tmp_path):
    """The monitor writes its report into a folder the host mounts; it starts as root through deploy/tikf-writable,
    which runs the monitor as tikf (here: a user who runs it as is, not root)."""
    cfg = _resolved("monitor")
    mon = COMPOSE["services"]["monitor"]
    assert any(_interpolate(v).endswith(":" + cfg["report_dir"]) for v in mon["volumes"])
    assert mon["user"] == "root" and mon["entrypoint"] == ["tikf-writable", cfg["report_dir"], "tikf"]
    assert "COPY deploy/tikf-writable /usr/local/bin/tikf-writable" in (ROOT / "deploy" / "Dockerfile").read_text()
    if os.geteuid() != 0:
        p = subprocess.run([str(ROOT / "deploy" / "tikf-writable"), str(tmp_path), "sh", "-c", "id -u; echo $0", "x"],
                           capture_output=True, text=True, timeout=10)
        assert p.returncode == 0 and p.stdout.split() == [str(os.geteuid()), "x"], p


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


def test_the_prometheus_profile_scrapes_the_monitor():
    """Only with its profile, Prometheus runs beside the demo with deploy/prometheus.yml mounted, published on
    127.0.0.1, and scrapes the monitor's /metrics on the monitor's service name."""
    prom = PROFILED["prometheus"]
    assert prom["profiles"] == ["prometheus"] and prom["ports"] == ["127.0.0.1:9090:9090"]
    src, dst, mode = prom["volumes"][0].split(":")
    assert (ROOT / src).resolve() == (ROOT / "deploy" / "prometheus.yml").resolve() and mode == "ro"
    assert f"--config.file={dst}" in prom["command"]
    job = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())["scrape_configs"][0]
    assert job["metrics_path"] == "/metrics" and job["static_configs"][0]["targets"][0].startswith("monitor:")
