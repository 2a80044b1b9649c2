"""What the offline commands (reproduce, results, sysid, synth) share: their help's layout, the data flags and the
trials they select."""

from __future__ import annotations

import argparse
import re
import sys

from tikf.errors import TikfError

# tikf.sysid's families, named here so that building the parser imports none of the science (scipy: ~1.5 s);
# tests/unit/test_help.py checks them against tikf.sysid.common
FAMILIES = ("narx", "arx", "tf", "ss")
EXPORTABLE = ("arx", "tf", "ss")


class Help(argparse.HelpFormatter):
    """Help that shows each option's default once: appended where the text does not already say it."""

    def _get_help_string(self, action) -> str:
        text = action.help or ""
        if (action.option_strings and action.default is not None and action.default is not False
                and action.default != argparse.SUPPRESS and not re.search(r"\(default\b", text)):
            text += " (default: %(default)s)"
        return text


def warn(msg: str) -> None:
    print(f"tikf: {msg}", file=sys.stderr)


def add_data_flags(p: argparse.ArgumentParser, arms=("right", "left"), arm: str = "right") -> None:
    """``--data``, ``--task``, ``--users``, ``--skill``, ``--arm`` (default ``arm``), ``--rate-hz``, ``--data-seed``."""
    p.add_argument("--data", metavar="DIR", help="JIGSAWS root or task folder (default: the embedded "
                   "synthetic dataset)")
    p.add_argument("--task", default=None, help="task to use (default: Suturing with --data)")
    p.add_argument("--users", default=None, help="users to use, e.g. BCDEF (default: all)")
    p.add_argument("--skill", default=None, choices=("N", "I", "E"), help="only trials of this skill level")
    p.add_argument("--arm", default=arm, choices=arms, help="instrument (PSM) to estimate" +
                   (" (both: every instrument the data has)" if "both" in arms else ""))
    p.add_argument("--rate-hz", type=float, default=None, help="resample trials to this rate (e.g. 1000)")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic dataset")


def load_trials(args) -> list:
    """Trials from ``--data`` (reporting files that failed) or the synthetic generator; resampled."""
    from tikf.data.resample import resample

    if args.data:
        from tikf.data.jigsaws import load_dataset

        task = args.task or "Suturing"
        res = load_dataset(args.data, task=task, users=args.users, skill=args.skill)
        for err in res.errors:
            warn(f"skipped a bad file: {err}")
        trials = res.trials
        if not trials:
            raise TikfError(f"--data {args.data}: no usable {task} trials"
                            + (f" for users {args.users}" if args.users else ""))
    else:
        from tikf.data.synthetic import generate_dataset

        trials = generate_dataset(seed=args.data_seed, users=args.users or "BCDEF")
    if args.rate_hz and any(abs(t.rate_hz - args.rate_hz) > 1e-9 for t in trials):
        if args.rate_hz <= 0 or args.rate_hz > 20_000:
            raise TikfError(f"--rate-hz {args.rate_hz:g}: must be in (0, 20000]")
        trials = [resample(t, args.rate_hz) for t in trials]
    return trials
