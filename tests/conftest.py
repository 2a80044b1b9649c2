"""Fixtures shared by the unit and pipeline tests."""

from __future__ import annotations

import pytest
from support import JIGSAWS


@pytest.fixture(scope="session")
def jigsaws_dir():
    """The real JIGSAWS root (TIKF_JIGSAWS or ../shared/jigsaws); the test is skipped, saying so, without it."""
    if not JIGSAWS.is_dir():
        pytest.skip(f"real JIGSAWS data not found at {JIGSAWS} (set TIKF_JIGSAWS; the data is optional)")
    return JIGSAWS
