"""What several tests share: the project's paths and the real JIGSAWS data (optional)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the real data: TIKF_JIGSAWS, else ../shared/jigsaws beside the project
JIGSAWS = Path(os.environ.get("TIKF_JIGSAWS", ROOT.parent / "shared" / "jigsaws"))


def jigsaws_task(task: str = "Suturing") -> Path:
    """The real data's folder of ``task``, or skip the test saying where it was looked for."""
    d = JIGSAWS / task
    if not d.is_dir():
        pytest.skip(f"real JIGSAWS {task} data not found at {d} (set TIKF_JIGSAWS; the data is optional)")
    return d
