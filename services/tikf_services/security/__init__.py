"""Security for separate hosts: certificates, a mutual-TLS router with an access-control list, client configs.

Only the surgeon-console may command the robot, only the operator may change the network condition. Every
service connects to the router over TLS with its own certificate (common name = the role name, signed by the
project's CA); the router refuses anyone without such a certificate, and its ACL (``default_permission: "deny"``)
lets each common name put, read and declare liveliness only as its row of the one permission table
:data:`~tikf_services.security.roles.TABLE_TEXT` says (see :func:`acl`). An unknown but CA-signed name (e.g.
``intruder``) may do nothing at all.

Usage::

    tikf certs make-certs OUT_DIR [SAN ...] [--service NAME ...] [--force]
    tikf certs write-configs OUT_DIR --listen tls/IP:PORT --connect tls/IP:PORT --certs DIR

then ``tikf router --zenoh-config OUT_DIR/router.json5 --listen tls/IP:PORT`` and
``tikf <service> --zenoh-config OUT_DIR/<service>.json5 --connect tls/IP:PORT`` (the ``--listen``/``--connect``
flags override the file's endpoints, so give the TLS ones there too; a plain ``tcp/`` endpoint is refused
because the configs only allow the ``tls`` protocol).
"""

from __future__ import annotations

import argparse
import sys

from tikf.errors import TikfError
from tikf_services.security.acl import (  # noqa: F401  (the package's API)
    ALIVE_KEY,
    KEYS,
    PUT,
    READ,
    ROLES,
    STATS_KEY,
    TABLE,
    acl,
    client_config,
    may,
    parse_table,
    router_config,
    write_configs,
)
from tikf_services.security.certs import DEFAULT_SANS, cert_sans, make_certs  # noqa: F401
from tikf_services.security.roles import default_services  # noqa: F401

# --------------------------------------------------------------------------------------------- command line

def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tikf certs", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    mc = sub.add_parser("make-certs", help="a CA and one certificate per service")
    mc.add_argument("out_dir")
    mc.add_argument("sans", nargs="*", metavar="SAN",
                    help=f"subjectAltName entries, IP:<addr> or DNS:<name> (default: {' '.join(DEFAULT_SANS)})")
    mc.add_argument("--service", action="append", dest="services", metavar="NAME",
                    help=f"a service to certify (repeatable; default: {' '.join(default_services())})")
    mc.add_argument("--force", action="store_true", help="make a new CA even if out_dir holds one")
    wc = sub.add_parser("write-configs", help="router.json5 and <service>.json5 for --zenoh-config")
    wc.add_argument("out_dir")
    wc.add_argument("--listen", action="append", required=True, metavar="tls/IP:PORT", help="router endpoint(s)")
    wc.add_argument("--connect", action="append", required=True, metavar="tls/IP:PORT",
                    help="endpoint(s) the clients dial")
    wc.add_argument("--certs", required=True, metavar="DIR", help="the make-certs directory")
    args = p.parse_args(argv)
    try:
        if args.cmd == "make-certs":
            r = make_certs(args.out_dir, services=args.services,
                           sans=tuple(args.sans or DEFAULT_SANS), force=args.force)
            print(f"ca: {r['ca']}")
            for name, f in r["services"].items():
                print(f"{name}: {f['cert']} {f['key']}")
        else:
            for name, path in write_configs(args.out_dir, args.listen, args.connect, args.certs).items():
                print(f"{name}: {path}")
        return 0
    except TikfError as e:
        print(f"tikf security: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
