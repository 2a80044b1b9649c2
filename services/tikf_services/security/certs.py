"""Certificates for the secured topology: a CA and one key + certificate per service (common name = the service
name; only the router's certificate may act as a TLS server). Made with the ``cryptography`` library."""

from __future__ import annotations

import datetime as dt
import ipaddress
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from tikf.errors import ConfigError
from tikf.fileio import ensure_dir, write_bytes_atomic
from tikf_services.security.roles import default_services

DEFAULT_SANS = ("IP:127.0.0.1", "DNS:localhost")
CA_NAME = "tikf-ca"
CA_DAYS = 3650
CERT_DAYS = 825
BACKDATE = dt.timedelta(minutes=5)  # valid a little before "now": hosts' clocks differ slightly
_LABEL = r"[A-Za-z0-9_](?:[A-Za-z0-9_-]{0,61}[A-Za-z0-9_])?"
_DNS_NAME = re.compile(rf"{_LABEL}(?:\.{_LABEL})*\.?")


# --------------------------------------------------------------------------------------------- reading

def _check_sans(sans: Iterable[str]) -> list[str]:
    """``IP:<address>`` / ``DNS:<name>`` entries, normalised; a clear error naming a bad one."""
    out = []
    for s in sans:
        kind, _, value = str(s).partition(":")
        if kind == "IP":
            try:
                value = str(ipaddress.ip_address(value))
            except ValueError:
                raise ConfigError(f"subjectAltName {s!r}: not an IP address") from None
        elif kind == "DNS":
            if not _DNS_NAME.fullmatch(value):
                raise ConfigError(f"subjectAltName {s!r}: not a DNS name (labels of letters, digits, '-', '_')")
        else:
            raise ConfigError(f"subjectAltName {s!r}: expected IP:<address> or DNS:<name>")
        out.append(f"{kind}:{value}")
    if not out:
        raise ConfigError("at least one subjectAltName is needed (the address clients dial)")
    return out


def _general_names(sans: list[str]) -> list[x509.GeneralName]:
    kinds = {"IP": lambda v: x509.IPAddress(ipaddress.ip_address(v)), "DNS": x509.DNSName}
    return [kinds[k](v) for k, _, v in (s.partition(":") for s in sans)]


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read it ({e.strerror or e})") from None


def load_cert(path) -> x509.Certificate:
    """The PEM certificate in ``path``; a :class:`ConfigError` naming the file if it is not one."""
    path = Path(path)
    try:
        return x509.load_pem_x509_certificate(_read(path))
    except ValueError:
        raise ConfigError(f"{path}: not a PEM certificate") from None


def _load_key(path: Path) -> ec.EllipticCurvePrivateKey:
    try:
        key = serialization.load_pem_private_key(_read(path), password=None)
    except (ValueError, TypeError):
        raise ConfigError(f"{path}: not an unencrypted PEM private key") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ConfigError(f"{path}: not an elliptic-curve private key")
    return key


def _ext(cert: x509.Certificate, cls):
    try:
        return cert.extensions.get_extension_for_class(cls).value
    except x509.ExtensionNotFound:
        return None


def _sans_of(cert: x509.Certificate) -> set[str]:
    ext = _ext(cert, x509.SubjectAlternativeName)
    if ext is None:
        return set()
    return {*(f"IP:{a}" for a in ext.get_values_for_type(x509.IPAddress)),
            *(f"DNS:{n}" for n in ext.get_values_for_type(x509.DNSName))}


def cert_sans(cert) -> set[str]:
    """The subjectAltNames of the PEM certificate file ``cert``, as ``{"IP:…", "DNS:…"}``."""
    return _sans_of(load_cert(cert))


def _cn(cert: x509.Certificate) -> str:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def _is_server(cert: x509.Certificate) -> bool:
    eku = _ext(cert, x509.ExtendedKeyUsage)
    return eku is not None and ExtendedKeyUsageOID.SERVER_AUTH in eku


def _same_key(a, b) -> bool:
    fmt = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return a.public_bytes(*fmt) == b.public_bytes(*fmt)


def _reusable(cert: Path, key: Path, ca: x509.Certificate, cn: str, sans: list[str], server: bool) -> bool:
    """An existing certificate signed by ``ca`` for ``cn`` with exactly ``sans``, the same usage, its key beside
    it and still valid for a day is kept."""
    if not (cert.is_file() and key.is_file()):
        return False
    try:
        c = load_cert(cert)
        c.verify_directly_issued_by(ca)
        k = _load_key(key)
    except (ConfigError, ValueError, TypeError, x509.InvalidSignature):
        return False
    fresh = c.not_valid_after_utc > dt.datetime.now(dt.UTC) + dt.timedelta(days=1)
    return (fresh and _same_key(c.public_key(), k.public_key()) and _cn(c) == cn and _sans_of(c) == set(sans)
            and _is_server(c) == server)


# --------------------------------------------------------------------------------------------- writing

def _new_key(path: Path) -> ec.EllipticCurvePrivateKey:
    """A P-256 private key written to ``path`` (PKCS#8 PEM), readable by its owner only from the start."""
    key = ec.generate_private_key(ec.SECP256R1())
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    write_bytes_atomic(path, pem, mode=0o600)  # a new file: an old one's mode does not carry over
    return key


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    write_bytes_atomic(path, cert.public_bytes(serialization.Encoding.PEM))


def _builder(subject: str, issuer: x509.Name, public_key, days: int) -> x509.CertificateBuilder:
    now = dt.datetime.now(dt.UTC)
    return (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
            .issuer_name(issuer).public_key(public_key).serial_number(x509.random_serial_number())
            .not_valid_before(now - BACKDATE).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(public_key), critical=False))


def _make_ca(ca: Path, ca_key: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = _new_key(ca_key)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    usage = x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                          data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                          encipher_only=False, decipher_only=False)
    cert = (_builder(CA_NAME, name, key.public_key(), CA_DAYS)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(usage, critical=True)
            .sign(key, hashes.SHA256()))
    _write_cert(ca, cert)
    return cert, key


def _load_ca(ca: Path, ca_key: Path, remedy: str) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """The CA in ``ca`` / ``ca_key``; a ConfigError naming the file and ending with ``(remedy)`` if it is unusable."""
    try:
        cert, key = load_cert(ca), _load_key(ca_key)
    except ConfigError as e:
        raise ConfigError(f"{e} ({remedy})") from None
    if not _same_key(cert.public_key(), key.public_key()):
        raise ConfigError(f"{ca_key}: not the key of {ca} ({remedy})")
    bc = _ext(cert, x509.BasicConstraints)
    if bc is None or not bc.ca:
        raise ConfigError(f"{ca}: not a CA certificate ({remedy})")
    if cert.not_valid_after_utc < dt.datetime.now(dt.UTC) + dt.timedelta(days=1):
        raise ConfigError(f"{ca}: the CA expires on {cert.not_valid_after_utc:%Y-%m-%d} ({remedy})")
    return cert, key


def _issue(cert_path: Path, key_path: Path, name: str, sans: list[str], server: bool, days: int,
           ca: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey) -> None:
    key = _new_key(key_path)
    usage = x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                          data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
                          encipher_only=False, decipher_only=False)
    eku = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH] if server else \
        [ExtendedKeyUsageOID.CLIENT_AUTH]
    ca_ski = _ext(ca, x509.SubjectKeyIdentifier)
    aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski) if ca_ski else \
        x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.public_key())
    cert = (_builder(name, ca.subject, key.public_key(), days)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(usage, critical=True)
            .add_extension(x509.ExtendedKeyUsage(eku), critical=False)
            .add_extension(aki, critical=False)
            .add_extension(x509.SubjectAlternativeName(_general_names(sans)), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_cert(cert_path, cert)


def make_certs(out_dir, services: Sequence[str] | None = None, sans: Sequence[str] = DEFAULT_SANS,
               force: bool = False, days: int = CERT_DAYS, servers: Sequence[str] = ("router",),
               remedy: str = "use --force to make a new CA") -> dict:
    """A CA and one key + certificate per service (CN = the service name, SAN = ``sans``) in ``out_dir``.

    ``services`` defaults to :func:`default_services`. Only the names in ``servers`` get the TLS server usage
    (extendedKeyUsage serverAuth): a stolen service certificate cannot pose as the router to the other services,
    whatever its SANs.

    Files: ``ca.pem``, ``ca-key.pem``, ``<service>.pem``, ``<service>-key.pem`` (keys mode 0600). An existing CA
    is re-used unless ``force`` (an unusable one is a ConfigError naming the file, ending with ``(remedy)``); an
    existing service certificate is kept when it is signed by that CA for the same name, SANs and usage.
    Returns ``{"ca": path, "ca_key": path, "services": {name: {"cert": path, "key": path}}}``.
    The router's SANs must include every address clients dial (e.g. ``IP:198.18.0.1`` for a namespace host).
    """
    out = Path(out_dir)
    sans = _check_sans(sans)
    services = default_services() if services is None else tuple(services)
    for name in services:
        if not name or not all(c.isascii() and (c.isalnum() or c in "-_.") for c in name):
            raise ConfigError(f"service name {name!r}: use letters, digits, '-', '_' or '.'")
    if days < 1:
        raise ConfigError(f"days {days}: a certificate must be valid for at least one day")
    ensure_dir(out)
    ca, ca_key = out / "ca.pem", out / "ca-key.pem"
    new_ca = force or not (ca.is_file() and ca_key.is_file())
    ca_cert, ca_priv = _make_ca(ca, ca_key) if new_ca else _load_ca(ca, ca_key, remedy)
    result = {"ca": ca, "ca_key": ca_key, "services": {}}
    for name in services:
        cert, key = out / f"{name}.pem", out / f"{name}-key.pem"
        server = name in servers
        if new_ca or not _reusable(cert, key, ca_cert, name, sans, server):
            _issue(cert, key, name, sans, server, days, ca_cert, ca_priv)
        result["services"][name] = {"cert": cert, "key": key}
    return result
