#!/usr/bin/env bash
# Make the CA and one certificate per service for the mutual-TLS Zenoh router.
#   deploy/make-certs.sh OUT_DIR [SAN ...]     e.g. deploy/make-certs.sh certs IP:127.0.0.1 DNS:localhost IP:198.18.0.1
# SANs default to IP:127.0.0.1 DNS:localhost; the router's must hold every address clients dial.
# An existing CA in OUT_DIR is re-used (pass --force to make a new one). PYTHON overrides the interpreter.
set -euo pipefail
if [[ $# -lt 1 || $1 == -h || $1 == --help ]]; then
    sed -n '2,5s/^# \{0,1\}//p' "$0" >&2
    exit 2
fi
exec "${PYTHON:-python3}" -m tikf_services.cli certs make-certs "$@"
