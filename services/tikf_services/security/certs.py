"""Certificates for the secured topology: a CA and one key + certificate per service (common name = the service
name; only the router's certificate may act as a TLS server)."""

from __future__ import annotations

import ipaddress
import os
import secrets
import subprocess
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

from tikf.errors import ConfigError

SERVICES = ("router", "surgeon-console", "network-shaper", "patient-estimator", "monitor", "patient-sensor",
            "intruder")  # intruder: a CA-signed name the ACL does not know (for tests and drills)
DEFAULT_SANS = ("IP:127.0.0.1", "DNS:localhost")
CA_DAYS = 3650
CERT_DAYS = 825

# --------------------------------------------------------------------------------------------- certificates

_OPENSSL_CNF = """\
[req]
distinguished_name = dn
prompt = no
[dn]
CN = tikf-ca
[ca_ext]
basicConstraints = critical,CA:TRUE
keyUsage = critical,keyCertSign,cRLSign
subjectKeyIdentifier = hash
[server_ext]
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature
extendedKeyUsage = serverAuth,clientAuth
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
subjectAltName = {sans}
[client_ext]
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature
extendedKeyUsage = clientAuth
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
subjectAltName = {sans}
"""


def _openssl(*args: str) -> str:
    try:
        p = subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=60)
    except FileNotFoundError:
        raise ConfigError("openssl not found: install it (it makes the certificates)") from None
    except subprocess.TimeoutExpired:
        raise ConfigError(f"openssl {args[0]} took longer than 60 s") from None
    if p.returncode != 0:
        msg = (p.stderr or p.stdout).strip().splitlines()
        raise ConfigError(f"openssl {args[0]} failed: {' | '.join(msg[-6:]) or f'exit code {p.returncode}'}")
    return p.stdout


def _check_sans(sans: Iterable[str]) -> list[str]:
    out = []
    for s in sans:
        kind, _, value = str(s).partition(":")
        if kind == "IP":
            try:
                value = str(ipaddress.ip_address(value))
            except ValueError:
                raise ConfigError(f"subjectAltName {s!r}: not an IP address") from None
        elif kind == "DNS":
            if not value or any(c in value for c in ", \t\n"):
                raise ConfigError(f"subjectAltName {s!r}: not a DNS name")
        else:
            raise ConfigError(f"subjectAltName {s!r}: expected IP:<address> or DNS:<name>")
        out.append(f"{kind}:{value}")
    if not out:
        raise ConfigError("at least one subjectAltName is needed (the address clients dial)")
    return out


def cert_sans(cert: Path) -> set[str]:
    text = _openssl("x509", "-in", str(cert), "-noout", "-ext", "subjectAltName")
    found = set()
    for line in text.splitlines()[1:]:
        for item in line.split(","):
            kind, _, value = item.strip().partition(":")
            if kind == "IP Address":
                found.add(f"IP:{ipaddress.ip_address(value)}")
            elif kind == "DNS":
                found.add(f"DNS:{value}")
    return found


def _cert_cn(cert: Path) -> str:
    subj = _openssl("x509", "-in", str(cert), "-noout", "-subject", "-nameopt", "multiline").splitlines()
    for line in subj:
        k, _, v = line.strip().partition("=")
        if k.strip() == "commonName":
            return v.strip()
    return ""


def _cert_eku(cert: Path) -> str:
    return " ".join(_openssl("x509", "-in", str(cert), "-noout", "-ext", "extendedKeyUsage").splitlines()[1:]).strip()


def _reusable(cert: Path, key: Path, ca: Path, cn: str, sans: list[str], server: bool) -> bool:
    """An existing certificate signed by ``ca`` for ``cn`` with exactly ``sans`` and the same usage is kept."""
    if not (cert.is_file() and key.is_file()):
        return False
    try:
        _openssl("verify", "-CAfile", str(ca), str(cert))
        pub_cert = _openssl("x509", "-in", str(cert), "-noout", "-pubkey")
        pub_key = _openssl("pkey", "-in", str(key), "-pubout")
        return (pub_cert == pub_key and _cert_cn(cert) == cn and cert_sans(cert) == set(sans)
                and ("Server Authentication" in _cert_eku(cert)) == server)
    except ConfigError:
        return False


def _new_key(path: Path) -> None:
    """A P-256 private key, readable by its owner only from the start."""
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600))
        os.chmod(path, 0o600)
    except OSError as e:
        raise ConfigError(f"{path}: cannot write the key ({e.strerror or e})") from None
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-out", str(path))


def make_certs(out_dir, services: Sequence[str] = SERVICES, sans: Sequence[str] = DEFAULT_SANS,
               force: bool = False, days: int = CERT_DAYS, servers: Sequence[str] = ("router",)) -> dict:
    """A CA and one key + certificate per service (CN = the service name, SAN = ``sans``) in ``out_dir``.

    Only the names in ``servers`` get the TLS server usage (extendedKeyUsage serverAuth): a stolen service
    certificate cannot pose as the router to the other services, whatever its SANs.

    Files: ``ca.pem``, ``ca-key.pem``, ``<service>.pem``, ``<service>-key.pem`` (keys mode 0600). An existing CA
    is re-used unless ``force``; an existing service certificate is kept when it is signed by that CA for the
    same name, SANs and usage.
    Returns ``{"ca": path, "ca_key": path, "services": {name: {"cert": path, "key": path}}}``.
    The router's SANs must include every address clients dial (e.g. ``IP:198.18.0.1`` for a namespace host).
    """
    out = Path(out_dir)
    sans = _check_sans(sans)
    for name in services:
        if not name or not all(c.isalnum() or c in "-_." for c in name):
            raise ConfigError(f"service name {name!r}: use letters, digits, '-', '_' or '.'")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"{out}: cannot create it ({e.strerror or e})") from None
    ca, ca_key = out / "ca.pem", out / "ca-key.pem"
    with tempfile.TemporaryDirectory(prefix="tikf-certs-") as tmp:
        cnf = Path(tmp) / "openssl.cnf"
        cnf.write_text(_OPENSSL_CNF.format(sans=",".join(sans)))
        new_ca = force or not (ca.is_file() and ca_key.is_file())
        if new_ca:
            _new_key(ca_key)
            _openssl("req", "-x509", "-new", "-config", str(cnf), "-extensions", "ca_ext", "-key", str(ca_key),
                     "-subj", "/CN=tikf-ca", "-days", str(CA_DAYS), "-sha256", "-out", str(ca))
        result = {"ca": ca, "ca_key": ca_key, "services": {}}
        for name in services:
            cert, key = out / f"{name}.pem", out / f"{name}-key.pem"
            server = name in servers
            if new_ca or not _reusable(cert, key, ca, name, sans, server):
                csr = Path(tmp) / f"{name}.csr"
                _new_key(key)
                _openssl("req", "-new", "-config", str(cnf), "-key", str(key), "-subj", f"/CN={name}",
                         "-out", str(csr))
                _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key),
                         "-set_serial", str(secrets.randbits(63) + 1), "-days", str(days), "-sha256", "-extfile",
                         str(cnf), "-extensions", "server_ext" if server else "client_ext", "-out", str(cert))
            result["services"][name] = {"cert": cert, "key": key}
    return result


