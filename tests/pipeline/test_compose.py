"""docker-compose.yml, validated here and started for real: it parses, every service's command and healthcheck
is a valid `tikf` invocation under its environment, the endpoints agree and are TLS, every service reads its Zenoh
file from the certificate volume, the services start in order of health, the ports are published on 127.0.0.1 only,
the image installs pinned versions; the certs service's own command, run here into a temporary folder, makes
certificates and configs that a real router and client open a mutual-TLS session with; and, as root with podman,
the image is built and the stack brought up with podman-compose until the monitor's report is written."""

from __future__ import annotations

import json
import os
import shutil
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


def _resolved(name: str, **variables) -> dict:
    """Run the service's compose command with its compose environment (interpolated as compose would, with
    ``variables`` set) and --print-config."""
    svc = COMPOSE["services"][name]
    env = {"PATH": "/usr/bin:/bin", **{k: _interpolate(str(v), variables) for k, v in svc.get("environment",
                                                                                              {}).items()}}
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
    assert "distributed" in pins  # dask[distributed]'s extra is followed: the sweep profile's workers need it
    # test-only dependencies stay out of the image (pyyaml is distributed's, so a runtime one now)
    assert not {"pytest", "ruff", "websockets", "mcap-protobuf-support"} & set(pins)


def _interpolate(value: str, variables: dict | None = None) -> str:
    """Compose's ``${VAR:-default}``: the variable's value in ``variables``, else the default."""
    import re

    return re.sub(r"\$\{([A-Z_]+):-([^}]*)\}", lambda m: (variables or {}).get(m.group(1), m.group(2)), value)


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
    """Only the router, the monitor's dashboard (with /metrics) and its Foxglove server are published, all on
    127.0.0.1; the monitor listens inside its container on the published ports."""
    ports = {n: [_interpolate(p) for p in s.get("ports", [])] for n, s in COMPOSE["services"].items()}
    assert {n: p for n, p in ports.items() if p} == {"router": ["127.0.0.1:7447:7447"],
                                                      "monitor": ["127.0.0.1:8050:8050", "127.0.0.1:8765:8765"]}
    mon = _resolved("monitor")
    assert mon["http"] == "0.0.0.0:8050" and mon["foxglove"] == "0.0.0.0:8765"


@pytest.mark.parametrize("name", SERVICES)
def test_each_command_is_a_valid_invocation(name):
    """Each service's command parses as a tikf invocation with its environment, in the same session."""
    cfg = _resolved(name)
    assert cfg["session"] == "demo"


def test_the_stack_runs_the_two_way_loop_unless_told_paper():
    """The shaper impairs both links by default and the feedback alone with ``TIKF_PROFILE=paper``; the console
    announces both instruments."""
    assert _resolved("network-shaper")["profile"] == "two-way"
    assert _resolved("network-shaper", TIKF_PROFILE="paper")["profile"] == "paper"
    assert _resolved("surgeon-console")["arm"] == "both"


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


# ------------------------------------------------------------------------------------------ really started (podman)

BASE_TAG = "localhost/tikf-base:bookworm"  # Python 3.11 from Debian packages: no registry needed for FROM
IMAGE_TAG = "localhost/tikf:latest"  # what the compose file's `image: tikf:latest` finds in local storage
TRIAL_S = 60  # the services' default trial, which the compose file plays
CONSOLE_WAITS = ("network-shaper", "patient-robot", "patient-estimator", "monitor")


def _podman_missing() -> str | None:
    """Why the stack cannot be started here, or None."""
    if os.geteuid() != 0:
        return "starting the compose stack needs root (rootful podman; mmdebstrap for the base image)"
    missing = [t for t in ("podman", "podman-compose", "mmdebstrap") if shutil.which(t) is None]
    if missing:
        return f"{', '.join(missing)} not installed (Debian packages; .ci/run installs them)"
    return None


def _run(argv, env, timeout_s: float, what: str) -> subprocess.CompletedProcess:
    p = subprocess.run(list(argv), capture_output=True, text=True, env=env, timeout=timeout_s)
    assert p.returncode == 0, f"{what} failed ({p.returncode}): {p.stderr[-3000:]}"
    return p


def _podman_env(tmp_path) -> dict:
    """The environment for podman: a containers.conf without default ulimits (setting them fails inside this
    sandbox: "error setting rlimit type 7") and with runc where it is installed (crun refuses hybrid cgroups)."""
    conf = tmp_path / "containers.conf"
    conf.write_text("[containers]\ndefault_ulimits = []\n" + (
        '[engine]\nruntime = "runc"\n' if shutil.which("runc") else ""))
    return {**os.environ, "CONTAINERS_CONF": str(conf)}


def _base_image(env, tmp_path) -> float:
    """Debian bookworm's python3 with a venv giving `pip` and `python` on PATH, tagged BASE_TAG (kept: made once per
    machine); the seconds it took (0 when it was there)."""
    import time

    if subprocess.run(["podman", "image", "exists", BASE_TAG], env=env).returncode == 0:
        return 0.0
    t0 = time.monotonic()
    tar = tmp_path / "rootfs.tar"
    _run(["mmdebstrap", "--variant=minbase", "--include=python3,python3-venv,ca-certificates,passwd",
          "--customize-hook=chroot \"$1\" python3 -m venv /opt/venv", "bookworm", str(tar),
          "http://deb.debian.org/debian"], env, 900, "mmdebstrap")
    _run(["podman", "import", "--change", "ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:"
          "/sbin:/bin", "--change", "ENV LANG=C.UTF-8", str(tar), BASE_TAG], env, 300, "podman import")
    tar.unlink()
    return time.monotonic() - t0


def _build_image(env) -> float:
    """deploy/Dockerfile on BASE_TAG, tagged IMAGE_TAG; pip reaches the package registry through the host's network,
    configuration and certificates (build time only: the containers get no such access). Seconds taken."""
    import time

    t0 = time.monotonic()
    mounts = [a for f in ("/etc/pip.conf", "/etc/ssl/certs") if os.path.exists(f) for a in ("-v", f"{f}:{f}:ro")]
    _run(["podman", "build", "--network", "host", *mounts, "--build-arg", f"BASE={BASE_TAG}", "-t", IMAGE_TAG,
          "-f", str(ROOT / "deploy" / "Dockerfile"), str(ROOT)], env, 900, "podman build")
    return time.monotonic() - t0


def _healthy(env, container: str, tries: list) -> bool:
    """The container's compose healthcheck, run now (podman schedules healthchecks with systemd timers, which this
    machine does not have, so the test runs each one itself); each try's (exit status, seconds) goes to ``tries``."""
    import time

    t0 = time.monotonic()
    p = subprocess.run(["podman", "healthcheck", "run", container], env=env, capture_output=True, text=True,
                       timeout=30)
    log = []
    if p.returncode:  # what the healthcheck said
        q = subprocess.run(["podman", "inspect", "--format", "{{json .State.Health.Log}}", container], env=env,
                           capture_output=True, text=True, timeout=30)
        log = [p.stderr[-300:], q.stdout[-1500:]]
    tries.append((p.returncode, round(time.monotonic() - t0, 1), *log))
    return p.returncode == 0


def _stack_logs(env, project: str) -> str:
    out = []
    for name in ("certs", *SERVICES):
        p = subprocess.run(["podman", "logs", "--tail", "5", f"{project}_{name}_1"], env=env, capture_output=True,
                           text=True, timeout=30)
        out.append(f"--- {name}\n{p.stdout[-1500:]}{p.stderr[-1500:]}")
    return "\n".join(out)


def _replay_fit(out) -> float:
    """tikf's fit % offline for the compose stack's trial (the services' default trial, its shaper's condition and
    seed, the services' tick phases), replayed through the links the live run realized (the monitor's in-force.json
    in ``out``)."""
    from procs import replay_fit

    from tikf.data.source import select_trial
    from tikf.model import load_full
    from tikf_services.patient_robot import RobotConfig

    robot = RobotConfig()
    return replay_fit(out, select_trial(None, robot.task, None, robot.seed, None, None), load_full(None), "two-way")


def test_the_stack_really_starts_in_order_and_reports(tmp_path):
    """As root with podman: the image built from a Debian base, `podman-compose up` on the real docker-compose.yml
    brings up the stack; every healthcheck passes; the console announces its trial only once the four services are
    ready; the dashboard's /metrics answers on its 127.0.0.1 port; the monitor, running as tikf, writes its report
    into a host folder that root made; the report shows every sample estimated from sample 0 (or a tick skipped and
    counted), nothing unaccounted, no liveliness gap, and live accuracy within 0.5 points of the offline evaluation
    replayed through the links the run realized."""
    import socket
    import time
    import urllib.request

    from procs import until

    from tikf_services.launch import free_port

    why = _podman_missing()
    if why:
        pytest.skip(why)
    env = _podman_env(tmp_path)
    t_base = _base_image(env, tmp_path)
    t_build = _build_image(env)
    out = tmp_path / "out"
    out.mkdir(mode=0o755)  # root's, as compose would make it: tikf cannot write it as it is
    router_port, dash_port, fox_port = free_port(), free_port(), free_port()
    project = f"tikft{os.getpid()}"
    compose = ["podman-compose", "-p", project, "-f", str(ROOT / "docker-compose.yml")]
    env = {**env, "TIKF_OUT": str(out), "TIKF_ROUTER_PORT": str(router_port), "TIKF_DASHBOARD_PORT": str(dash_port),
           "TIKF_FOXGLOVE_PORT": str(fox_port)}
    t0 = time.monotonic()
    try:
        # the services by name: podman-compose 1.0 knows no profiles (it would start Prometheus, from a registry)
        _run([*compose, "up", "-d", "certs", *SERVICES], env, 300, "podman-compose up")
        t_up = time.monotonic() - t0
        healthy, tries = {}, {n: [] for n in SERVICES}
        for name in SERVICES:
            until(lambda n=name: _healthy(env, f"{project}_{n}_1", tries[n]), 180, f"{name} never healthy: "
                  f"{tries}", every_s=1.0)
            healthy[name] = round(time.monotonic() - t0)
        t_healthy = time.monotonic() - t0
        metrics = urllib.request.urlopen(f"http://127.0.0.1:{dash_port}/metrics", timeout=10).read().decode()
        assert "tikf_" in metrics
        with socket.create_connection(("127.0.0.1", fox_port), timeout=10):  # the Foxglove server's port answers
            pass
        ports = _run(["podman", "port", f"{project}_router_1"], env, 30, "podman port").stdout
        assert ports.split() == ["7447/tcp", "->", f"127.0.0.1:{router_port}"], ports
        until(lambda: (out / "report.md").is_file(), TRIAL_S + 120, "no report", every_s=1.0)
        t_report = time.monotonic() - t0
        console = _run(["podman", "logs", f"{project}_surgeon-console_1"], env, 30, "podman logs")
        logs = console.stdout + console.stderr
        report = json.loads((out / "report.json").read_text())
    except BaseException:
        print(_stack_logs(env, project))
        raise
    finally:
        subprocess.run([*compose, "down", "-v"], env=env, capture_output=True, timeout=180)
    print(f"compose: base image {t_base:.0f} s, build {t_build:.0f} s, up {t_up:.0f} s, all healthy at "
          f"{t_healthy:.0f} s {healthy}, report at {t_report:.0f} s; healthchecks (exit status, s): {tries}")
    print(next((ln for ln in logs.splitlines() if "ready after" in ln), "no ready line"))
    assert f"surgeon-console: {', '.join(CONSOLE_WAITS)} ready after" in logs, logs[-2000:]
    assert (out / "report.md").stat().st_uid != 0  # written by tikf, not root
    t, samples = report["trial"], report["samples"]
    assert t["ended"] and t["n_samples"] == TRIAL_S * 30 and t["end_step"] >= t["n_samples"] - 1, t
    est = report["services"]["patient-estimator"]["counters"]
    skipped = est.get("skipped", 0)
    assert samples["estimates"] + skipped == t["n_samples"] and skipped <= 0.02 * t["n_samples"], (samples, est)
    # (the robot's last tick may fall after the trial's end)
    assert samples["truth"] >= t["n_samples"] - 1 and samples["rejected"] == {}
    acct = report["accounting"]
    assert acct["unaccounted"] == 0 and acct["forward"]["unaccounted"] == 0, acct
    assert all(v["n_gaps"] == 0 and v["n_stuck"] == 0 for v in report["liveliness"].values()), report["liveliness"]
    replay = _replay_fit(out)  # the draws as the hops realized them (a CI run: 0.52 pp from the draws, 0.03 from this)
    assert abs(report["accuracy"]["fit_percent"] - replay) <= 0.5, (report["accuracy"], replay)


def test_the_sweep_profile_is_a_dask_scheduler_and_two_workers_from_the_image():
    """The sweep profile: a Dask scheduler on 127.0.0.1:8786 and two workers (one thread each) dialling it, all from
    the tikf image with the `dask` entry point; each command's flags are the installed Dask's (`--help` accepts
    them)."""
    sweep = {n: s for n, s in PROFILED.items() if s.get("profiles") == ["sweep"]}
    assert set(sweep) == {"scheduler", "worker-1", "worker-2"}
    assert {s["image"] for s in sweep.values()} == {"tikf:latest"}
    assert all(s["entrypoint"] == ["dask"] for s in sweep.values())
    assert [_interpolate(p) for p in sweep["scheduler"]["ports"]] == ["127.0.0.1:8786:8786"]
    dask = os.path.join(os.path.dirname(sys.executable), "dask")
    for name, svc in sweep.items():
        cmd = svc["command"]
        if name.startswith("worker"):
            assert cmd[:2] == ["worker", "tcp://scheduler:8786"] and cmd[cmd.index("--nthreads") + 1] == "1"
            assert svc["depends_on"] == ["scheduler"]
        p = subprocess.run([dask, *cmd, "--help"], capture_output=True, text=True, timeout=60)
        assert p.returncode == 0 and "Usage: dask" in p.stdout, (name, p.stderr)
