"""Fixtures shared by the unit and pipeline tests."""

from __future__ import annotations

import pytest
from support import JIGSAWS


def pytest_collection_modifyitems(config, items):
    """With pytest-xdist (``-n 2 --dist loadgroup``): every pipeline test on one worker, one after the other (they
    start real processes and measure their timing), and each unit-test module whole on either worker (its
    module-scoped fixtures computed once)."""
    for item in items:
        path = item.nodeid.split("::", 1)[0]
        item.add_marker(pytest.mark.xdist_group("pipeline" if path.startswith("tests/pipeline/") else path))


@pytest.fixture(scope="session")
def jigsaws_dir():
    """The real JIGSAWS root (TIKF_JIGSAWS or ../shared/jigsaws); the test is skipped, saying so, without it."""
    if not JIGSAWS.is_dir():
        pytest.skip(f"real JIGSAWS data not found at {JIGSAWS} (set TIKF_JIGSAWS; the data is optional)")
    return JIGSAWS


@pytest.fixture(scope="module")
def router_ep():
    """A Zenoh router in this process on a free loopback port, for the tests' own sessions; gives its endpoint."""
    import zenoh
    from procs import zenoh_config

    from tikf_services.launch import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    r = zenoh.open(zenoh_config("router", ep))
    try:
        yield ep
    finally:
        r.close()
