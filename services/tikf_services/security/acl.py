"""Who may do what on the wire, and the Zenoh configurations that enforce it: the router's mutual-TLS listener
with its access-control list (default deny; per certificate common name only its role) and each client's config.
"""

from __future__ import annotations

import ipaddress
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from tikf.errors import ConfigError
from tikf_services import wire
from tikf_services.security.certs import cert_sans

# who may put what (tikf/*/<stream>); stats/<name> and alive/<name> are added for every known role
PUBLISH = {
    "surgeon-console": (wire.MTM_RAW, wire.PSM_RAW, wire.CONTROL, wire.SHAPER_SET),
    "network-shaper": (wire.MTM_NET, wire.PSM_NET),
    "patient-estimator": (wire.ESTIMATE,),
    "monitor": (wire.SHAPER_SET,),
    # `surgeon-console --follow` on the patient host (Service "patient-sensor"): the robot's sensor, feedback
    # only — it may not put mtm/raw or control, so it cannot command the robot
    "patient-sensor": (wire.PSM_RAW,),
    "router": (),
}
# who may subscribe to what (the subscriptions the services declare, see their modules)
SUBSCRIBE = {
    "surgeon-console": (),
    "network-shaper": (wire.PSM_RAW, wire.MTM_RAW, wire.CONTROL, wire.SHAPER_SET),
    "patient-estimator": (wire.MTM_NET, wire.PSM_NET, wire.CONTROL),
    "monitor": (wire.PSM_RAW, wire.PSM_NET, wire.MTM_NET, wire.ESTIMATE, wire.CONTROL, f"{wire.STATS}/**"),
    "patient-sensor": (wire.CONTROL,),  # it follows the trials the console announces
    "router": (),
}
ROLES = tuple(PUBLISH)  # the common names the ACL knows; any other name may do nothing


# --------------------------------------------------------------------------------------------- zenoh configs

def _keys(streams: Iterable[str]) -> list[str]:
    return [wire.key("*", s) for s in streams]


def _rule(rule_id: str, messages: list[str], flows: list[str], streams: Iterable[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": _keys(streams)}


def acl(roles: Sequence[str] = ROLES) -> dict:
    """The router's ``access_control`` section: deny by default, then per common name only its role.

    Per role ``R`` (a subject matching the certificate common name ``R``):

    - ``R/put``: ingress ``put`` on what R publishes (:data:`PUBLISH`) and on its ``stats/R``;
    - ``R/matching``: egress ``declare_subscriber`` on the same keys, with ``stats/**`` for ``stats/R`` (the
      monitor subscribes to ``stats/**``) — a Zenoh publisher made by ``declare_publisher`` sends only while it
      knows of a matching subscriber, so without this its puts are dropped at the source;
    - ``R/token``: ingress ``liveliness_token`` on ``alive/R``;
    - ``R/subscribe``: ingress ``declare_subscriber`` on what R subscribes to (:data:`SUBSCRIBE`);
    - ``R/receive``: egress ``put`` on the same keys — a subscriber receives data through the router's egress
      towards it (kept apart from ``R/subscribe`` so that subscribing to a stream never allows putting on it);
    - ``liveliness/read`` and ``liveliness/notify`` (every role): ingress ``declare_liveliness_subscriber`` and
      ``liveliness_query``, egress ``liveliness_token``, on ``alive/**``.

    Every key is ``tikf/*/<stream>``. A name not in ``roles`` matches no subject and is denied everything.
    """
    rules: list[dict] = [_rule("liveliness/read", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"],
                               [f"{wire.ALIVE}/**"]),
                         _rule("liveliness/notify", ["liveliness_token"], ["egress"], [f"{wire.ALIVE}/**"])]
    subjects: list[dict] = []
    policies: list[dict] = []
    for role in roles:
        if role not in PUBLISH:
            raise ConfigError(f"ACL: unknown role {role!r} (known: {', '.join(PUBLISH)})")
        pub = [*PUBLISH[role], f"{wire.STATS}/{role}"]
        mine = [_rule(f"{role}/put", ["put"], ["ingress"], pub),
                _rule(f"{role}/matching", ["declare_subscriber"], ["egress"], [*PUBLISH[role], f"{wire.STATS}/**"]),
                _rule(f"{role}/token", ["liveliness_token"], ["ingress"], [f"{wire.ALIVE}/{role}"])]
        if SUBSCRIBE[role]:
            mine += [_rule(f"{role}/subscribe", ["declare_subscriber"], ["ingress"], SUBSCRIBE[role]),
                     _rule(f"{role}/receive", ["put"], ["egress"], SUBSCRIBE[role])]
        rules += mine
        subjects.append({"id": role, "cert_common_names": [role]})
        policies.append({"id": f"{role}/policy", "subjects": [role],
                         "rules": ["liveliness/read", "liveliness/notify", *(r["id"] for r in mine)]})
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
                  services: Sequence[str] = ("surgeon-console", "network-shaper", "patient-estimator", "monitor",
                                             "patient-sensor")) -> dict[str, Path]:
    """Write ``router.json5`` and ``<service>.json5`` (for ``--zenoh-config``) into ``out_dir``; returns the paths."""
    connect = _endpoints(connect, "connect")
    docs = {"router": router_config(listen, certs_dir)}
    _check_dialled(connect, certs_dir)
    for name in services:
        docs[name] = client_config(connect, certs_dir, name)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        paths = {}
        for name, doc in docs.items():
            path = out / f"{name}.json5"
            path.write_text(json.dumps(doc, indent=2) + "\n")
            paths[name] = path
    except OSError as e:
        raise ConfigError(f"{out}: cannot write the configs ({e.strerror or e})") from None
    return paths


