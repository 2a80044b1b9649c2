"""Security for separate hosts: mutual TLS and the router's access-control list, on loopback with real Zenoh
sessions (a router and clients in this process, each with its own certificate)."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from support import ROOT

from tikf.errors import ConfigError
from tikf_services import security, wire
from tikf_services.config import ServiceConfig, to_zenoh
from tikf_services.launch import free_port

S = "sec"  # the session name in tikf/<session>/...
SETTLE_S = 0.4  # declarations propagate through the router
NOW = time.time_ns()


def _mtm(seq: int) -> bytes:
    return wire.encode(wire.MtmSample(session=S, seq=seq, sample_time_ns=seq, publish_time_ns=NOW, mtm=[0.0] * 38))


def _psm(seq: int) -> bytes:
    return wire.encode(wire.PsmSample(session=S, seq=seq, command_seq=seq, sample_time_ns=seq, publish_time_ns=NOW,
                                      psm=[0.0] * 38))


def _estimate(seq: int) -> bytes:
    zero = [0.0] * 3
    ins = wire.InstrumentEstimate(pos=zero, var=zero, commanded_pos=zero, commanded_var=zero, zoh_pos=zero,
                                  dr_pos=zero)
    return wire.encode(wire.Estimate(session=S, seq=seq, step=seq, sample_time_ns=seq, publish_time_ns=NOW,
                                     filter="tikf", instruments={"right": ins}, age_ms=0.0))


def _control(trial: str) -> bytes:
    return wire.encode(wire.TrialControl(session=S, event="start", trial=trial, rate_hz=30.0, n_samples=10,
                                         start_time_ns=NOW, publish_time_ns=NOW))


def _sans(cert_file) -> set[str]:
    """A certificate's SANs as read by cryptography's x509 parser (not by the code under test)."""
    ext = x509.load_pem_x509_certificate(cert_file.read_bytes()).extensions
    san = ext.get_extension_for_class(x509.SubjectAlternativeName).value
    return {*(f"IP:{a}" for a in san.get_values_for_type(x509.IPAddress)),
            *(f"DNS:{n}" for n in san.get_values_for_type(x509.DNSName))}


class Inbox:
    """What a subscriber received: ``field`` (the ``seq``) of each decoded message, in arrival order."""

    def __init__(self, cls, field: str = "seq"):
        self.cls = cls
        self.field = field
        self.seqs: list = []
        self._cv = threading.Condition()

    def __call__(self, sample) -> None:
        msg = wire.decode(self.cls, sample.payload.to_bytes(), S)
        with self._cv:
            self.seqs.append(getattr(msg, self.field))
            self._cv.notify_all()

    def wait_for(self, seqs, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        with self._cv:
            while not set(seqs) <= set(self.seqs):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
            return True


class Net:
    """A mutual-TLS router with the ACL on a free loopback port, and clients by certificate name."""

    def __init__(self, certs_dir, cfg_dir):
        self.certs_dir = certs_dir
        self.port = free_port()
        self.endpoint = f"tls/127.0.0.1:{self.port}"
        names = ("surgeon-console", "network-shaper", "patient-estimator", "monitor", "patient-robot", "intruder")
        self.paths = security.write_configs(cfg_dir, self.endpoint, self.endpoint, certs_dir, services=names)
        self.sessions: list = []

    def _open(self, zcfg):
        s = zenoh.open(zcfg)
        self.sessions.append(s)
        return s

    def router(self):
        return self._open(to_zenoh(ServiceConfig(mode="router", listen=[self.endpoint], connect=[],
                                                 zenoh_config=str(self.paths["router"]))))

    def client(self, name: str):
        """A client exactly as a service opens it: its ``--zenoh-config`` file plus ``--connect``."""
        return self._open(to_zenoh(ServiceConfig(connect=[self.endpoint], zenoh_config=str(self.paths[name]))))

    def close(self) -> None:
        for s in reversed(self.sessions):
            s.close()


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    security.make_certs(d)
    return d


@pytest.fixture
def net(certs, tmp_path):
    n = Net(certs, tmp_path / "cfg")
    try:
        n.router()
        yield n
    finally:
        n.close()


def _publish(session, stream: str, payloads) -> None:
    """Put through a declared publisher (as the services do) and through ``session.put``."""
    pub = session.declare_publisher(wire.key(S, stream))
    time.sleep(0.1)
    for i, p in enumerate(payloads):
        pub.put(p) if i % 2 == 0 else session.put(wire.key(S, stream), p)
    pub.undeclare()


def test_allowed_roles_reach_their_subscribers(net):
    """With valid certificates the loop flows: console control → patient-robot, robot psm/raw → monitor, shaper
    psm/net → estimator, estimator estimate → monitor, and the monitor sees every service's liveliness token."""
    names = ("surgeon-console", "network-shaper", "patient-estimator", "monitor", "patient-robot")
    console, shaper, estimator, monitor, sensor = (net.client(n) for n in names)
    truth, est, net_psm = Inbox(wire.PsmSample), Inbox(wire.Estimate), Inbox(wire.PsmSample)
    ctl = Inbox(wire.TrialControl, "trial")
    monitor.declare_subscriber(wire.key(S, wire.PSM_RAW), truth)
    monitor.declare_subscriber(wire.key(S, wire.ESTIMATE), est)
    estimator.declare_subscriber(wire.key(S, wire.PSM_NET), net_psm)
    sensor.declare_subscriber(wire.key(S, wire.CONTROL), ctl)
    alive: set[str] = set()
    monitor.liveliness().declare_subscriber(wire.key(S, f"{wire.ALIVE}/**"),
                                            lambda smp: alive.add(str(smp.key_expr).rsplit("/", 1)[-1]), history=True)
    # kept in a list: a token object that is garbage-collected is undeclared
    tokens = [s.liveliness().declare_token(wire.key(S, f"{wire.ALIVE}/{n}")) for n, s in zip(names, (
        console, shaper, estimator, monitor, sensor), strict=True)]
    time.sleep(SETTLE_S)
    _publish(sensor, wire.PSM_RAW, [_psm(i) for i in range(4)] + [_psm(100 + i) for i in range(4)])
    _publish(console, wire.CONTROL, [_control("t1")])
    _publish(shaper, wire.PSM_NET, [_psm(i) for i in range(4)])
    _publish(estimator, wire.ESTIMATE, [_estimate(i) for i in range(4)])
    assert truth.wait_for([*range(4), *range(100, 104)]), truth.seqs
    assert ctl.wait_for(["t1"]), ctl.seqs
    assert net_psm.wait_for(range(4)), net_psm.seqs
    assert est.wait_for(range(4)), est.seqs
    assert alive == set(names) and len(tokens) == len(names)


@pytest.mark.parametrize("case", ["no certificate", "certificate of another CA", "plain tcp"])
def test_unauthenticated_clients_are_refused_at_open(net, tmp_path, case):
    """A client without a certificate, with one from another CA (same common name), or over plain tcp to the
    TLS port cannot even open a session."""
    zc = zenoh.Config()
    zc.insert_json5("mode", '"client"')
    zc.insert_json5("scouting/multicast/enabled", "false")
    if case == "plain tcp":
        zc.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{net.port}"]')
    else:
        zc.insert_json5("connect/endpoints", f'["{net.endpoint}"]')
        tls = {"root_ca_certificate": str(net.certs_dir / "ca.pem"), "enable_mtls": True}
        if case == "certificate of another CA":
            other = security.make_certs(tmp_path / "other-ca", services=("surgeon-console",))
            files = other["services"]["surgeon-console"]
            tls |= {"connect_certificate": str(files["cert"]), "connect_private_key": str(files["key"])}
        for k, v in tls.items():
            zc.insert_json5(f"transport/link/tls/{k}", f'"{v}"' if isinstance(v, str) else "true")
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        net._open(zc)
    assert time.monotonic() - t0 < 5


def test_a_service_certificate_cannot_pose_as_the_router(certs, tmp_path):
    """A router presenting a service's certificate (same CA and SANs, but no TLS server usage) is refused by the
    console, so a stolen service key cannot stand in for the router; the real router certificate is accepted."""
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    console = security.client_config(endpoint, certs, "surgeon-console")
    opened = []
    try:
        for name, accepted in (("monitor", False), ("router", True)):
            doc = security.router_config(f"tls/127.0.0.1:{free_port() if accepted else port}", certs)
            doc["transport"]["link"]["tls"] |= {"listen_certificate": str(certs / f"{name}.pem"),
                                                "listen_private_key": str(certs / f"{name}-key.pem")}
            opened.append(zenoh.open(zenoh.Config.from_json5(json.dumps(doc))))
            console["connect"]["endpoints"] = doc["listen"]["endpoints"]
            if accepted:
                opened.append(zenoh.open(zenoh.Config.from_json5(json.dumps(console))))
            else:
                with pytest.raises(zenoh.ZError):
                    opened.append(zenoh.open(zenoh.Config.from_json5(json.dumps(console))))
    finally:
        for s in reversed(opened):
            s.close()


# --------------------------------------------------------------------------------------------- the whole matrix

MATRIX_ROLES = (*security.ROLES, "intruder")  # intruder: CA-signed but not in the table, so it may do nothing
MATRIX_DEADLINE_S = 15.0  # for every wait of the matrix walk
MATRIX_SETTLE_S = 0.3  # after every expected delivery arrived: time for a wrong one to show up too


class Seen:
    """Deliveries ``(receiver, key, sender, via)`` from every subscriber of the walk, with a wait on a set."""

    def __init__(self):
        self.items: set[tuple] = set()
        self._cv = threading.Condition()

    def add(self, item: tuple) -> None:
        with self._cv:
            self.items.add(item)
            self._cv.notify_all()

    def missing(self, want: set, timeout: float) -> set:
        """What of ``want`` has not arrived within ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while not want <= self.items and (left := deadline - time.monotonic()) > 0:
                self._cv.wait(left)
            return want - self.items


def _put_key(key: str, role: str) -> str:
    """The key ``role`` puts on for a table column (its own name in ``stats/*``)."""
    return wire.key(S, f"{wire.STATS}/{role}" if key == security.STATS_KEY else key)


def _sub_key(key: str) -> str:
    """The key a reader of a table column subscribes to (everyone's in ``stats/*`` and ``alive/*``)."""
    own = {security.STATS_KEY: f"{wire.STATS}/**", security.ALIVE_KEY: f"{wire.ALIVE}/**"}
    return wire.key(S, own.get(key, key))


def _expected() -> set[tuple]:
    """Every delivery the table allows: sender may put the key and receiver may read it (both put paths)."""
    return {(r, k, p, via) for k in security.KEYS for r in MATRIX_ROLES for p in MATRIX_ROLES
            for via in (("token",) if k == security.ALIVE_KEY else ("publisher", "put"))
            if security.may(r, k, security.READ) and security.may(p, k, security.PUT)}


def _subscribe_all(sessions: dict, seen: Seen) -> list:
    """On each role's reading session, a subscriber per column; each records who sent what."""
    def data(role, key):
        return lambda smp: seen.add((role, key, *smp.payload.to_bytes().decode().split("|")))

    def token(role):
        return lambda smp: smp.kind == zenoh.SampleKind.PUT and seen.add(
            (role, security.ALIVE_KEY, str(smp.key_expr).rsplit("/", 1)[-1], "token"))

    subs = []
    for role in MATRIX_ROLES:
        s = sessions[role]
        for k in security.KEYS:
            if k == security.ALIVE_KEY:
                subs.append(s.liveliness().declare_subscriber(_sub_key(k), token(role), history=True))
            else:
                subs.append(s.declare_subscriber(_sub_key(k), data(role, k)))
    return subs


def _put_all(sessions: dict) -> list:
    """From each role's publishing session, on every column: a declared publisher's put and a ``session.put`` (or a
    liveliness token), plus forgeries on names not its own; denied ones first, then the allowed ones once their
    publishers see a subscriber. Returns the publishers and tokens (kept alive until the walk ends)."""
    pubs, keep = {}, []
    for role in MATRIX_ROLES:
        for k in security.KEYS:
            if k != security.ALIVE_KEY:
                pubs[role, k] = sessions[role].declare_publisher(_put_key(k, role))
    allowed = {rk: security.may(*rk, security.PUT) for rk in pubs}
    deadline = time.monotonic() + MATRIX_DEADLINE_S
    while not all(p.matching_status.matching for rk, p in pubs.items() if allowed[rk]):  # bounded by the assert
        unmatched = [rk for rk, p in pubs.items() if allowed[rk] and not p.matching_status.matching]
        assert time.monotonic() < deadline, f"allowed publishers that never saw a subscriber: {unmatched}"
        time.sleep(0.01)
    for want in (False, True):
        for i, role in enumerate(MATRIX_ROLES):
            s = sessions[role]
            for k in security.KEYS:
                if k == security.ALIVE_KEY and security.may(role, k, security.PUT) == want:
                    keep.append(s.liveliness().declare_token(wire.key(S, f"{wire.ALIVE}/{role}")))
                elif k != security.ALIVE_KEY and allowed[role, k] == want:
                    pubs[role, k].put(f"{role}|publisher")
                    s.put(_put_key(k, role), f"{role}|put")
            if not want:  # another role's stats, a token on a name not its own: never delivered
                s.put(_put_key(security.STATS_KEY, MATRIX_ROLES[(i + 1) % len(MATRIX_ROLES)]), f"{role}|forged")
                keep.append(s.liveliness().declare_token(wire.key(S, f"{wire.ALIVE}/forged-by-{role}")))
    return [*pubs.values(), *keep]


def _declare_everything(doc: dict) -> dict:
    """``doc`` (an ``access_control`` section) with every subscriber declaration let through in both directions
    for every name, intruder included — as a modified client that learns of every subscriber would have it."""
    doc = json.loads(json.dumps(doc))
    doc["rules"].append({"id": "test/declare-all", "permission": "allow", "flows": ["ingress", "egress"],
                         "messages": ["declare_subscriber"], "key_exprs": ["tikf/**"]})
    doc["subjects"].append({"id": "intruder", "cert_common_names": ["intruder"]})
    doc["policies"].append({"id": "intruder/policy", "subjects": ["intruder"], "rules": []})
    for p in doc["policies"]:
        p["rules"].append("test/declare-all")
    return doc


def _fmt(items) -> str:
    return "; ".join(f"{r} reads {k} from {p} ({via})" for r, k, p, via in sorted(items))


@pytest.mark.parametrize("variant", ["as generated", "every declaration allowed"])
def test_the_router_enforces_the_whole_table(certs, variant):
    """For every (role, key) of the table, with a real mutual-TLS router: a role's put (declared publisher and
    session.put, or its liveliness token) reaches exactly the readers the table allows, a role's subscription
    receives exactly from the publishers the table allows, and forged stats or tokens reach no one — also when
    subscriber declarations are let through everywhere, so that the router's put rules alone (ingress from the
    sender, egress to the reader) enforce it."""
    doc = security.acl()
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router = security.router_config(endpoint, certs)
    router["access_control"] = doc if variant == "as generated" else _declare_everything(doc)
    opened = [zenoh.open(zenoh.Config.from_json5(json.dumps(router)))]
    seen, expected = Seen(), _expected()
    try:
        cfg = {r: zenoh.Config.from_json5(json.dumps(security.client_config(endpoint, certs, r))) for r in MATRIX_ROLES}
        readers = {r: zenoh.open(cfg[r]) for r in MATRIX_ROLES}  # one session to read, one to put, per role:
        opened += readers.values()
        writers = {r: zenoh.open(cfg[r]) for r in MATRIX_ROLES}  # a role's own puts also cross the router
        opened += writers.values()
        handles = _subscribe_all(readers, seen)
        handles += _put_all(writers)
        # positive control: the harness delivers every allowed pair, and every column has at least one
        assert {k for _r, k, _p, _v in expected} == set(security.KEYS), "a column nobody may both put and read"
        missing = seen.missing(expected, MATRIX_DEADLINE_S)
        assert not missing, f"allowed but not delivered: {_fmt(missing)}"
        time.sleep(MATRIX_SETTLE_S)
        assert not seen.items - expected, f"delivered against the table: {_fmt(seen.items - expected)}"
        for h in handles:
            h.undeclare()
    finally:
        for s in reversed(opened):
            s.close()


def test_the_table_keeps_the_safety_rules():
    """Whatever else changes in the table: only the surgeon-console commands the robot (mtm/raw, control), only
    the operator changes the network condition (shaper/set), only the network-shaper puts the impaired streams,
    and a name outside the table may do nothing."""
    def putters(key):
        return {r for r in security.ROLES if security.may(r, key, security.PUT)}

    assert putters(wire.MTM_RAW) == putters(wire.CONTROL) == {"surgeon-console"}
    assert putters(wire.SHAPER_SET) == {"operator"}
    assert putters(wire.MTM_NET) == putters(wire.PSM_NET) == {"network-shaper"}
    assert not any(security.may("intruder", k, a) for k in security.KEYS for a in (security.PUT, security.READ))
    with pytest.raises(ConfigError, match="unknown role 'intruder'"):
        security.acl(("monitor", "intruder"))


@pytest.mark.parametrize(("text", "match"), [
    ("role a b\nx put\n", "row 'x': 1 cells for 2 keys"),
    ("role a\nx write\n", "row 'x': cell\\(s\\) write"),
    ("role a\nx put\nx read\n", "role 'x' appears twice"),
    ("role a a\nx put put\n", "bad or repeated key\\(s\\) a"),
    ("role a/**\nx put\n", "bad or repeated key\\(s\\) a/\\*\\*"),
    ("who a\nx put\n", "the first line must be 'role KEY"),
    ("role a\nx/y put\n", "role 'x/y': use letters"),
])
def test_a_malformed_table_is_refused_by_row(text, match):
    """A table with a short row, an unknown cell, a repeated role or key, a wildcard key, no header or a role that
    cannot be a common name is a ConfigError naming what is wrong."""
    with pytest.raises(ConfigError, match=f"T: {match}"):
        security.parse_table(text, "T")


def _readme_table() -> str:
    """The role × key table of the README's security section, as the text parse_table reads (pipes removed)."""
    text = (ROOT / "README.md").read_text()
    lines = text[text.index("**Security.**"):text.index("**Faults.**")].splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("| role |")), len(lines))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        if not set(line) <= set("|-: "):  # the |---| line
            rows.append(" ".join(c.strip().strip("`") for c in line.strip().strip("|").split("|")))
    return "\n".join(rows)


def test_the_readme_states_the_table_of_the_code():
    """The README's security section holds the permission table, row for row and cell for cell as in roles.py."""
    want = "\n".join(["| role | " + " | ".join(f"`{k}`" for k in security.KEYS) + " |",
                      "|---" * (len(security.KEYS) + 1) + "|",
                      *("| " + " | ".join([r, *("+".join(a for a in (security.PUT, security.READ) if a in cells) or "-"
                                                for cells in security.TABLE[r].values())]) + " |"
                        for r in security.ROLES)])
    try:
        keys, table = security.parse_table(_readme_table(), "README.md")
    except ConfigError as e:
        pytest.fail(f"{e}; README.md should hold:\n{want}")
    assert (keys, table) == (security.KEYS, security.TABLE), f"README.md should hold:\n{want}"


def test_make_certs_reuses_the_ca_and_names_a_corrupt_ca(tmp_path):
    """make_certs keeps an existing CA and valid certificates, re-issues a certificate whose SANs changed, makes a
    new CA only with force, and turns a corrupt CA file into a ConfigError naming that file."""
    d = tmp_path / "c"
    first = security.make_certs(d, services=("router",))
    ca = first["ca"].read_bytes()
    router = first["services"]["router"]["cert"]
    cert = router.read_bytes()
    security.make_certs(d, services=("router",))
    assert first["ca"].read_bytes() == ca and router.read_bytes() == cert
    security.make_certs(d, services=("router",), sans=("IP:127.0.0.1", "IP:198.18.0.1"))
    assert first["ca"].read_bytes() == ca and router.read_bytes() != cert
    assert _sans(router) == {"IP:127.0.0.1", "IP:198.18.0.1"}
    security.make_certs(d, services=("router",), force=True)
    assert first["ca"].read_bytes() != ca
    first["ca"].write_text("not a certificate\n")
    with pytest.raises(ConfigError, match=r"ca\.pem: not a PEM certificate"):
        security.make_certs(d, services=("router",))


def test_a_ca_about_to_expire_is_refused_with_the_callers_remedy(tmp_path):
    """An existing CA valid for less than a day is not reused: a ConfigError names the file, its expiry date and
    the remedy the caller gave (a demo says to remove its certificate folder)."""
    import datetime as dt

    from cryptography.hazmat.primitives import hashes

    d = tmp_path / "c"
    security.make_certs(d, services=("router",))
    key = serialization.load_pem_private_key((d / "ca-key.pem").read_bytes(), None)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "tikf-ca")])
    now = dt.datetime.now(dt.UTC)
    old = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
           .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(days=10))
           .not_valid_after(now + dt.timedelta(hours=1))
           .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True).sign(key, hashes.SHA256()))
    (d / "ca.pem").write_bytes(old.public_bytes(serialization.Encoding.PEM))
    with pytest.raises(ConfigError, match=rf"ca\.pem: the CA expires on {now + dt.timedelta(hours=1):%Y-%m-%d} "
                                          r"\(remove the folder\)$"):
        security.make_certs(d, services=("router",), remedy="remove the folder")


@pytest.mark.parametrize(("san", "match"), [("IP:not-an-ip", "not an IP address"), ("DNS:", "not a DNS name"),
                                            ("DNS:a b", "not a DNS name"), ("URI:x", "expected IP:")])
def test_a_bad_subject_alt_name_is_refused_by_name(tmp_path, san, match):
    """A malformed SAN argument is a ConfigError quoting it, before any file is written."""
    with pytest.raises(ConfigError, match=f"subjectAltName {san!r}: {match}"):
        security.make_certs(tmp_path / "c", sans=("IP:127.0.0.1", san))
    assert not (tmp_path / "c").exists()


def test_certificates_read_back_with_an_independent_reader(certs):
    """Parsed by cryptography's x509 reader: the CA is a self-signed CA; every service certificate is signed by
    it, has CN = its name, the default SANs, serverAuth only for the router, and a matching key of mode 0600."""
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    ca.verify_directly_issued_by(ca)
    assert stat.S_IMODE((certs / "ca-key.pem").stat().st_mode) == 0o600
    for name in security.default_services():
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)
        server = {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        assert eku == (server if name == "router" else {ExtendedKeyUsageOID.CLIENT_AUTH}), name
        assert _sans(certs / f"{name}.pem") == set(security.DEFAULT_SANS) == security.cert_sans(certs / f"{name}.pem")
        key_file = certs / f"{name}-key.pem"
        assert stat.S_IMODE(key_file.stat().st_mode) == 0o600, name
        key = serialization.load_pem_private_key(key_file.read_bytes(), None)
        spki = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
        assert key.public_key().public_bytes(*spki) == cert.public_key().public_bytes(*spki), name


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_openssl_accepts_the_certificates(tmp_path):
    """openssl verifies the router's certificate as a TLS server and a client's as a TLS client only, and reads
    the SANs and common name that were asked for."""
    security.make_certs(tmp_path, services=("router", "monitor"), sans=("IP:198.18.0.1", "DNS:tikf.test"))

    def openssl(*args) -> subprocess.CompletedProcess:
        return subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=30, cwd=tmp_path)

    assert openssl("verify", "-CAfile", "ca.pem", "-purpose", "sslserver", "router.pem").returncode == 0
    assert openssl("verify", "-CAfile", "ca.pem", "-purpose", "sslclient", "monitor.pem").returncode == 0
    assert openssl("verify", "-CAfile", "ca.pem", "-purpose", "sslserver", "monitor.pem").returncode != 0
    text = openssl("x509", "-in", "router.pem", "-noout", "-subject", "-ext", "subjectAltName").stdout
    assert "CN=router" in text.replace(" ", "") and "IP Address:198.18.0.1" in text and "DNS:tikf.test" in text
    assert openssl("pkey", "-in", "monitor-key.pem", "-check", "-noout").returncode == 0


def test_write_configs_refuses_plain_tcp_and_addresses_missing_from_the_sans(certs, tmp_path):
    """write_configs only accepts tls/ endpoints and refuses a dialled address the router certificate lacks."""
    with pytest.raises(ConfigError, match="only tls"):
        security.write_configs(tmp_path, "tcp/127.0.0.1:7447", "tls/127.0.0.1:7447", certs)
    with pytest.raises(ConfigError, match="subjectAltName"):
        security.write_configs(tmp_path, "tls/0.0.0.0:7447", "tls/198.18.0.9:7447", certs)
    paths = security.write_configs(tmp_path, "tls/127.0.0.1:7447", "tls/localhost:7447", certs)
    assert set(paths) == {"router", "surgeon-console", "network-shaper", "patient-estimator", "monitor",
                          "patient-robot", "operator"}


def test_make_certs_script(tmp_path):
    """deploy/make-certs.sh OUT_DIR SAN... makes the CA and every service's certificate with those SANs."""
    script = ROOT / "deploy" / "make-certs.sh"
    p = subprocess.run(["bash", str(script), str(tmp_path), "IP:127.0.0.1", "IP:198.18.0.1"], capture_output=True,
                       text=True, timeout=60, env={**os.environ, "PYTHON": sys.executable})
    assert p.returncode == 0, p.stderr
    assert {f.name for f in tmp_path.iterdir()} >= {"ca.pem", "router.pem", "router-key.pem", "intruder.pem"}
    assert _sans(tmp_path / "router.pem") == {"IP:127.0.0.1", "IP:198.18.0.1"}
    assert subprocess.run(["bash", str(script)], capture_output=True, timeout=10).returncode == 2
