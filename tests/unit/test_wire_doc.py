"""The README's wire table against the schema and the access-control table, and the encodings on the wire."""

from __future__ import annotations

import re

from support import ROOT

from tikf.data.columns import column_names, column_slice
from tikf_services import wire
from tikf_services.security.acl import PUT, READ, ROLES, STATS_KEY, TABLE


def wire_rows() -> dict[str, list[str]]:
    """The README's wire table: key -> its cells."""
    text = (ROOT / "README.md").read_text()
    start = text.index("| key `tikf/<session>/…` |")
    rows = {}
    for line in text[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0].strip("`")] = cells
    return rows


def roles(cell: str) -> set[str]:
    return {r.strip() for r in cell.split(",")}


def test_the_readme_documents_every_stream_with_its_message_fields_and_the_acl():
    """Every stream has a row naming its message, each of the message's fields, and exactly the roles the ACL lets
    put and read it."""
    rows = wire_rows()
    assert set(rows) == {*wire.BY_STREAM, f"{wire.STATS}/<service>", f"{wire.ALIVE}/<service>"}
    for stream, cls in wire.BY_STREAM.items():
        _, message, fields, _rate, by, readers = rows[stream]
        assert message == f"`{cls.__name__}`", stream
        if not fields.startswith("as above"):
            named = set(re.findall(r"`([a-z_]+)`", fields))
            missing = set(cls.model_fields) - {"v", "session"} - named
            assert not missing, (stream, missing)
        assert roles(by) == {r for r in ROLES if PUT in TABLE[r][stream]}, stream
        assert roles(readers) == {r for r in ROLES if READ in TABLE[r][stream]}, stream
    stats = rows[f"{wire.STATS}/<service>"]
    assert stats[1] == "`ServiceStats`" and roles(stats[5]) == {
        r for r in ROLES if READ in TABLE[r][STATS_KEY]}
    named = set(re.findall(r"`([a-z_]+)`", stats[2]))
    assert set(wire.ServiceStats.model_fields) - {"v", "session"} <= named


def test_the_readme_names_the_schema_version_and_every_instrument_field_with_its_unit():
    """The wire's paragraph gives the current schema version and encoding; the estimate row names every field of
    an instrument's estimate, and each is given its unit (m, m², rad, rad², a unit quaternion or its covariance)."""
    text = (ROOT / "README.md").read_text()
    assert f"schema version `v` = {wire.VERSION}" in text
    assert f"`application/msgpack;tikf.MtmSample/v{wire.VERSION}`" in text
    cell = wire_rows()[wire.ESTIMATE][2]
    named = set(re.findall(r"`([a-z_]+)`", cell))
    assert set(wire.InstrumentEstimate.model_fields) <= named, set(wire.InstrumentEstimate.model_fields) - named
    for words in ("`right`", "`left`", "m / m²", "rad / rad²", "unit quaternion w, x, y, z", "rad², row-major"):
        assert words in cell, words


def test_every_stream_has_an_encoding_naming_msgpack_the_message_and_the_version():
    """Each stream's message type maps to ``application/msgpack;tikf.<Message>/v<VERSION>``, stats included."""
    assert wire.encoding(wire.message_of("stats/monitor")) == f"application/msgpack;tikf.ServiceStats/v{wire.VERSION}"
    for stream, cls in wire.BY_STREAM.items():
        assert wire.encoding(wire.message_of(stream)) == f"application/msgpack;tikf.{cls.__name__}/v{wire.VERSION}"


def test_the_row_names_follow_the_jigsaws_layout():
    """The 76 names are unique and each quantity's name sits at the column its slice gives."""
    names = column_names()
    assert len(names) == len(set(names)) == 76
    for arm in ("mtm_left", "psm_right"):
        assert names[column_slice(f"{arm}.pos")] == tuple(f"{arm}.pos.{a}" for a in "xyz")
        assert names[column_slice(f"{arm}.grip")] == (f"{arm}.grip",)
        assert names[column_slice(f"{arm}.rot")][1] == f"{arm}.rot.r12"
    msg = wire.TrialControl(session="s", event="start", trial="t", rate_hz=30.0, n_samples=1,
                            start_time_ns=wire.MIN_WALL_NS, publish_time_ns=wire.MIN_WALL_NS,
                            mtm_columns=list(names[:38]), psm_columns=list(names[38:]))
    assert wire.decode(wire.TrialControl, wire.encode(msg)).psm_columns[19:22] == list(names[57:60])
