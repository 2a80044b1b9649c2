"""The README's "Bring your own estimator" example is the file in examples/ and runs through the protocol: its
estimate is the newest sample plus half the master's motion since that sample's command."""

from __future__ import annotations

import re

import numpy as np
from support import ROOT

from tikf.data.synthetic import generate_trial
from tikf.estimators import offline_run, run_per_tick
from tikf.loop import simulate
from tikf.model import default_full
from tikf.network import Condition


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- byo-example -->\n```python\n(.*?)```", text, re.S)
    assert m, "README: no byo-example block"
    return m.group(1)


def test_the_readme_example_is_the_file_and_runs_per_tick():
    """The README's code is examples/estimators/newest_plus_motion.py's (past its docstring); run per tick on a
    two-way trial it gives, at every tick, the newest sample received plus 0.5 × the master's motion since that
    sample's echo, and its variance grows with the sample's age."""
    code = readme_example()
    assert code.strip() in (ROOT / "examples" / "estimators" / "newest_plus_motion.py").read_text()
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 (the project's own README)
    model = default_full()
    trial = generate_trial(seed=4, duration_s=5)
    loop = simulate(len(trial), int(round(1e9 / 30)), Condition(delay_ms=90, jitter_ms=30, loss=0.2), (1, 2),
                    profile="two-way")
    run = offline_run(trial, loop, model, model.sides, 24)
    out = run_per_tick("readme", ns["NewestPlusMotion"](), run)
    mtm = model.instruments["right"].mtm
    m = trial.kin[:, slice(0, 3) if mtm == "mtm_left" else slice(19, 22)]
    for k in (0, 10, 60, len(trial) - 1):
        arrived = [i for i in range(loop.z_seq.size) if 1 <= loop.z_tick[i] <= k]
        e = max(arrived, key=lambda i: loop.z_seq[i]) if arrived else None
        c = int(loop.z_echo[e]) if e is not None else 0
        want = trial.kin[c, 57:60] + 0.5 * (m[k] - m[c])
        np.testing.assert_allclose(out["right"]["now"][k], want, atol=1e-12, rtol=0)
    assert out["right"]["var"][-1][0] >= out["right"]["var"][0][0]
