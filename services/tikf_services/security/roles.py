"""Who may do what on the wire: THE permission table (:data:`TABLE_TEXT`), parsed, and :func:`may`. The router's
access-control list and the clients' configs (:mod:`.acl`) and the default certificates (:mod:`.certs`) follow it."""

from __future__ import annotations

import re

from tikf.errors import ConfigError
from tikf_services import wire

EXTRA_SERVICES = ("intruder",)  # a CA-signed name the ACL does not know (for tests and drills)

# THE permission table: the one place that says who may do what; the router's ACL (acl()), the default certificates
# and client configs, the tests and the README's table all follow it. Rows: roles (certificate common names);
# columns: keys, each a stream under tikf/<session>/. A cell is put, read, put+read or - (nothing); "read" is
# subscribing. In stats/* and alive/* (the liveliness token) a role puts on its own name only (stats/<role>,
# alive/<role>) and reads everyone's. A common name not in the table may do nothing at all.
# The two-way loop: the surgeon side (console, estimator) reads the commands at once; the patient-robot gets them
# through the forward link (mtm/net) and is the only one that reports the instrument (psm/raw, and truth for the
# monitor). operator: a person changing a link's condition at run time (shaper/set). The monitor reads what it scores
# and, to record a session whole, both ends of each link.
TABLE_TEXT = """
role              mtm/raw psm/raw mtm/net psm/net truth estimate estimate/given control shaper/set stats/*  alive/*
surgeon-console   put     -       -       -       -     -        -              put     -          put      put+read
patient-robot     -       put     read    -       put   -        -              read    -          put      put+read
network-shaper    read    read    put     put     -     -        -              read    read       put      put+read
patient-estimator read    -       -       read    -     put      put            read    -          put      put+read
monitor           read    read    read    read    read  read     read           read    read       put+read put+read
operator          -       -       -       -       -     -        -              -       put        -        read
router            -       -       -       -       -     -        -              -       -          put      put+read
"""
PUT, READ = "put", "read"
STATS_KEY, ALIVE_KEY = f"{wire.STATS}/*", f"{wire.ALIVE}/*"
OWN_KEYS = {STATS_KEY: wire.STATS, ALIVE_KEY: wire.ALIVE}  # put on the own name, read everyone's
_STREAM = re.compile(r"[A-Za-z0-9_-]+(?:/[A-Za-z0-9_-]+)*")
_ROLE = re.compile(r"[A-Za-z0-9_.-]+")  # as make_certs accepts for a common name
_CELLS = {"-": frozenset(), PUT: frozenset({PUT}), READ: frozenset({READ}), f"{PUT}+{READ}": frozenset({PUT, READ})}


def parse_table(text: str, what: str = "TABLE_TEXT") -> tuple[tuple[str, ...], dict[str, dict[str, frozenset]]]:
    """``(keys, {role: {key: {"put", "read"} subset}})`` from a whitespace-aligned table like :data:`TABLE_TEXT`."""
    rows = [line.split() for line in text.strip().splitlines() if line.strip()]
    if not rows or rows[0][0] != "role" or len(rows[0]) < 2:
        raise ConfigError(f"{what}: the first line must be 'role KEY ...'")
    keys = tuple(rows[0][1:])
    bad = [k for k in keys if (k not in OWN_KEYS and not _STREAM.fullmatch(k)) or keys.count(k) > 1]
    if bad:
        raise ConfigError(f"{what}: bad or repeated key(s) {', '.join(bad)} (streams like mtm/raw)")
    table: dict[str, dict[str, frozenset]] = {}
    for row in rows[1:]:
        role, cells = row[0], row[1:]
        if not _ROLE.fullmatch(role):
            raise ConfigError(f"{what}: role {role!r}: use letters, digits, '-', '_' or '.'")
        if role in table:
            raise ConfigError(f"{what}: role {role!r} appears twice")
        if len(cells) != len(keys):
            raise ConfigError(f"{what}: row {role!r}: {len(cells)} cells for {len(keys)} keys")
        unknown = sorted(set(cells) - set(_CELLS))
        if unknown:
            raise ConfigError(f"{what}: row {role!r}: cell(s) {', '.join(unknown)} (use {', '.join(_CELLS)})")
        table[role] = {k: _CELLS[c] for k, c in zip(keys, cells, strict=True)}
    return keys, table


KEYS, TABLE = parse_table(TABLE_TEXT)
ROLES = tuple(TABLE)  # the common names the ACL knows; any other name may do nothing


def may(role: str, key: str, action: str) -> bool:
    """Whether the table lets ``role`` ``action`` (``"put"`` or ``"read"``) on ``key`` (a column of the table)."""
    if action not in (PUT, READ):
        raise ValueError(f"action {action!r}: expected {PUT!r} or {READ!r}")
    return action in TABLE.get(role, {}).get(key, ())


def default_services() -> tuple[str, ...]:
    """Every role of the table (:data:`ROLES`) plus :data:`EXTRA_SERVICES`: whom make-certs certifies by default."""
    return (*ROLES, *EXTRA_SERVICES)
