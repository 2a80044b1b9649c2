"""The Zenoh configurations that enforce who may do what on the wire (the table in :mod:`.roles`): the router's
mutual-TLS listener with its access-control list (default deny; per certificate common name only its role) and each
client's config.
"""

from __future__ import annotations

import ipaddress
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from tikf.errors import ConfigError
from tikf.fileio import ensure_dir, write_text_atomic
from tikf_services import wire
from tikf_services.security.certs import cert_sans
from tikf_services.security.roles import (  # noqa: F401  (the table, also known here)
    ALIVE_KEY,
    KEYS,
    OWN_KEYS,
    PUT,
    READ,
    ROLES,
    STATS_KEY,
    TABLE,
    TABLE_TEXT,
    may,
    parse_table,
)

# --------------------------------------------------------------------------------------------- zenoh configs

def _ke(key: str, role: str, action: str) -> str:
    """The ACL key expression for ``key``: ``tikf/*/<stream>``; ``stats/*``, ``alive/*``: own name or ``**``."""
    stream = OWN_KEYS.get(key)
    if stream is None:
        return wire.key("*", key)
    return wire.key("*", f"{stream}/{role}" if action == PUT else f"{stream}/**")


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: Iterable[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages,
            "key_exprs": sorted(set(key_exprs))}


def _role_rules(role: str) -> tuple[list[dict], bool]:
    """``role``'s own rules from the table, and whether it may read liveliness (the shared rules)."""
    data = [k for k in KEYS if k != ALIVE_KEY]  # liveliness has its own messages, below
    put = [k for k in data if may(role, k, PUT)]
    read = [k for k in data if may(role, k, READ)]
    rules = []
    if put:
        rules += [_rule(f"{role}/put", ["put"], "ingress", (_ke(k, role, PUT) for k in put)),
                  # a declared publisher sends only while it knows of a matching subscriber (e.g. on stats/**)
                  _rule(f"{role}/matching", ["declare_subscriber"], "egress", (_ke(k, role, READ) for k in put))]
    if read:  # subscribing (ingress) and receiving (egress put) on the same keys; neither allows putting
        rules += [_rule(f"{role}/subscribe", ["declare_subscriber"], "ingress", (_ke(k, role, READ) for k in read)),
                  _rule(f"{role}/receive", ["put"], "egress", (_ke(k, role, READ) for k in read))]
    if may(role, ALIVE_KEY, PUT):
        rules.append(_rule(f"{role}/token", ["liveliness_token"], "ingress", [_ke(ALIVE_KEY, role, PUT)]))
    return rules, may(role, ALIVE_KEY, READ)


def acl(roles: Sequence[str] = ROLES) -> dict:
    """The router's ``access_control`` section from :data:`TABLE`: deny by default, then per common name its row.

    Per role ``R`` (a subject matching the certificate common name ``R``), each rule on ``tikf/*/<key>``:

    - ``R/put``: ingress ``put`` on the keys R may put (``stats/R`` for ``stats/*``);
    - ``R/matching``: egress ``declare_subscriber`` on the same keys (``stats/**`` for ``stats/*``, as the monitor
      subscribes) — a Zenoh publisher made by ``declare_publisher`` sends only while it knows of a matching
      subscriber, so without this its puts are dropped at the source;
    - ``R/subscribe``: ingress ``declare_subscriber`` on the keys R may read (``stats/**`` for ``stats/*``);
    - ``R/receive``: egress ``put`` on the same keys — a subscriber receives data through the router's egress
      towards it (kept apart from ``R/put`` so that reading a stream never allows putting on it);
    - ``R/token``: ingress ``liveliness_token`` on ``alive/R`` if R may put ``alive/*``;
    - ``liveliness/read`` and ``liveliness/notify`` (shared, for every R that may read ``alive/*``): ingress
      ``declare_liveliness_subscriber`` and ``liveliness_query``, egress ``liveliness_token``, on ``alive/**``.

    A name not in ``roles`` matches no subject and is denied everything.
    """
    every = wire.key("*", f"{wire.ALIVE}/**")
    shared = [_rule("liveliness/read", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", [every]),
              _rule("liveliness/notify", ["liveliness_token"], "egress", [every])]
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for role in roles:
        if role not in TABLE:
            raise ConfigError(f"ACL: unknown role {role!r} (known: {', '.join(ROLES)})")
        mine, live = _role_rules(role)
        ids = [r["id"] for r in mine] + ([r["id"] for r in shared] if live else [])
        if not ids:
            continue  # a role with an empty row is the same as an unknown name
        rules += mine
        subjects.append({"id": role, "cert_common_names": [role]})
        policies.append({"id": f"{role}/policy", "subjects": [role], "rules": ids})
    used = {i for p in policies for i in p["rules"]}
    rules = [r for r in shared if r["id"] in used] + rules
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _endpoints(endpoints: str | Iterable[str], what: str) -> list[str]:
    items = [endpoints] if isinstance(endpoints, str) else list(endpoints)
    out = []
    for e in items:
        e = e.strip()
        proto, sep, addr = e.partition("/")
        if not sep:
            proto, addr = "tls", e
        if proto != "tls":
            raise ConfigError(f"{what} {e!r}: only tls/ endpoints are allowed on a secured link")
        host, _, port = addr.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"{what} {e!r}: expected tls/HOST:PORT")
        out.append(f"tls/{addr}")
    if not out:
        raise ConfigError(f"{what}: at least one tls/HOST:PORT endpoint is needed")
    return out


def _files(certs_dir, name: str) -> tuple[str, str, str]:
    d = Path(certs_dir).resolve()
    paths = (d / "ca.pem", d / f"{name}.pem", d / f"{name}-key.pem")
    for f in paths:
        if not f.is_file():
            raise ConfigError(f"{f}: missing (make it with `tikf certs make-certs {d}`)")
    return tuple(str(f) for f in paths)


def router_config(listen: str | Iterable[str], certs_dir, roles: Sequence[str] = ROLES) -> dict:
    """A Zenoh router config (JSON-serialisable): mutual-TLS listeners only, no multicast scouting, the ACL."""
    ca, cert, key = _files(certs_dir, "router")
    return {
        "mode": "router",
        "listen": {"endpoints": _endpoints(listen, "listen")},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {
            "protocols": ["tls"],  # a plain tcp/ endpoint (e.g. a --listen flag) fails instead of opening
            "tls": {"root_ca_certificate": ca, "listen_certificate": cert, "listen_private_key": key,
                    "enable_mtls": True},
        }},
        "access_control": acl(roles),
    }


def client_config(connect: str | Iterable[str], certs_dir, service: str) -> dict:
    """A Zenoh client config (JSON-serialisable) for ``service``: mutual TLS with its own certificate."""
    ca, cert, key = _files(certs_dir, service)
    return {
        "mode": "client",
        "connect": {"endpoints": _endpoints(connect, "connect")},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {
            "protocols": ["tls"],
            "tls": {"root_ca_certificate": ca, "connect_certificate": cert, "connect_private_key": key,
                    "enable_mtls": True},
        }},
    }


def _check_dialled(connect: list[str], certs_dir) -> None:
    """Each host clients dial must be in the router certificate's SANs (else TLS refuses the connection)."""
    sans = cert_sans(Path(certs_dir) / "router.pem")
    for e in connect:
        host = e.partition("/")[2].rpartition(":")[0].strip("[]")
        try:
            want = f"IP:{ipaddress.ip_address(host)}"
        except ValueError:
            want = f"DNS:{host}"
        if want not in sans:
            raise ConfigError(f"connect {e!r}: {want} is not in the router certificate's subjectAltName "
                              f"({', '.join(sorted(sans))}); re-run make-certs with it")


def write_configs(out_dir, listen: str | Iterable[str], connect: str | Iterable[str], certs_dir,
                  services: Sequence[str] | None = None) -> dict[str, Path]:
    """Write ``router.json5`` and ``<service>.json5`` (for ``--zenoh-config``; ``services`` defaults to every role
    of :data:`TABLE` but the router) into ``out_dir``; returns the paths."""
    connect = _endpoints(connect, "connect")
    services = [r for r in ROLES if r != "router"] if services is None else services
    docs = {"router": router_config(listen, certs_dir)}
    _check_dialled(connect, certs_dir)
    for name in services:
        docs[name] = client_config(connect, certs_dir, name)
    out = ensure_dir(out_dir)
    return {name: write_text_atomic(out / f"{name}.json5", json.dumps(doc, indent=2) + "\n")
            for name, doc in docs.items()}


