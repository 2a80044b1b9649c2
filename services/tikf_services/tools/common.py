"""What the tools (demo, soak, hosts run) share: their output folder, and their choice of security — mutual TLS
and the default-deny ACL unless ``--insecure`` is given. Certificates are made on the fly into the run's output
folder (``<out>/certs``), or reused when they are there and valid; an insecure run says so on stderr and in its
result document."""

from __future__ import annotations

import sys
from pathlib import Path

from pydantic import Field

from tikf.errors import ConfigError
from tikf.fileio import ensure_dir
from tikf_services.config import Settings

LOCAL_SANS = ("IP:127.0.0.1", "DNS:localhost")  # what a router on this machine is dialled by
WILDCARDS = ("0.0.0.0", "::")  # a router listening on every address: this machine's services dial 127.0.0.1
LOCAL_HOSTS = ("127.0.0.1", "localhost", *WILDCARDS)


def output_folder(path) -> Path:
    """``path`` (``--out``) made if need be; one that cannot be is an OutputError naming it."""
    return ensure_dir(path, "--out")


class SecureTool(Settings):
    """A tool's choice of security: mutual TLS and the default-deny ACL, unless ``--insecure``."""

    insecure: bool = Field(False, description="plain TCP with no TLS and no access control: anyone who reaches the "
                           "router may read every stream and command the robot (without it: mutual TLS and the "
                           "default-deny ACL, certificates made in, or reused from, <out>/certs)")

    @property
    def secure(self) -> bool:
        return not self.insecure


def local_configs(certs: Path, endpoint: str, connect: str | None = None) -> dict[str, str]:
    """Certificates for a router on this machine in ``certs`` (made, or reused when valid) and each role's Zenoh
    file there (mutual TLS: the router listening on ``endpoint`` with the ACL, the others dialling ``connect``,
    default ``endpoint``), by role. A router host other than this machine's names joins the SANs."""
    from tikf_services.security import make_certs, write_configs

    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    sans = LOCAL_SANS if host in LOCAL_HOSTS else (*LOCAL_SANS, f"{'IP' if _is_ip(host) else 'DNS'}:{host}")
    make_certs(certs, sans=sans, remedy=f"remove {certs} to make new certificates")
    return {k: str(v) for k, v in write_configs(certs, endpoint, connect or endpoint, certs).items()}


def _is_ip(host: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def router_endpoints(listen: str | None, secure: bool) -> tuple[str, str]:
    """``(listen, connect)``: where a tool's router listens (``listen`` as ``HOST:PORT`` or ``tcp|tls/HOST:PORT``;
    default a free port on 127.0.0.1) and where the tool's services on this machine dial it."""
    from tikf_services.launch import free_port

    proto = "tls" if secure else "tcp"
    if listen is None:
        ep = f"{proto}/127.0.0.1:{free_port()}"
        return ep, ep
    given, _, hostport = listen.rpartition("/")
    if given and given != proto:
        raise ConfigError(f"--listen {listen}: {'a secure' if secure else 'an insecure (--insecure)'} run listens on "
                          f"{proto}/, not {given}/")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--listen {listen}: expected HOST:PORT (e.g. 127.0.0.1:7447)")
    local = "127.0.0.1" if host.strip("[]") in WILDCARDS else host
    return f"{proto}/{host}:{port}", f"{proto}/{local}:{port}"


def insecure_warning(tool: str, where: str) -> str:
    """The warning line of an insecure run of ``tool`` whose router listens on ``where``; printed on stderr."""
    line = (f"tikf {tool}: WARNING: insecure run (--insecure): plain {where}, no TLS and no access control — any "
            "process that reaches the router may read every stream and command the robot")
    print(line, file=sys.stderr, flush=True)
    return line


def summary_line(secure: bool, certs: str | None) -> str:
    """The security line of a tool's printed summary."""
    if secure:
        return f"  security: mutual TLS, default-deny ACL; certificates in {certs}"
    return "  security: INSECURE (--insecure): no TLS, no access control"
