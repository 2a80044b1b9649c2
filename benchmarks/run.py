"""The benchmark suite, as ``tikf bench``: ``python benchmarks/run.py [--json] [--seeds N] [--data DIR] [--no-live]
[--quick]``."""

from __future__ import annotations

import sys
from pathlib import Path

if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, so that `benchmarks` imports
    from benchmarks.suite import main

    sys.exit(main())
