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
    p.add_argument("--data", metavar="DIR", help="JIGSAWS root or task folder, or a ROS 2 bag (.mcap) or a folder "
                   "of bags (default: the embedded synthetic dataset)")
    p.add_argument("--task", default=None, help="task to use (default: Suturing with --data)")
    p.add_argument("--users", default=None, help="users to use, e.g. BCDEF (default: all)")
    p.add_argument("--skill", default=None, choices=("N", "I", "E"), help="only trials of this skill level")
    p.add_argument("--arm", default=arm, choices=arms, help="instrument (PSM) to estimate" +
                   (" (both: every instrument the data has)" if "both" in arms else ""))
    p.add_argument("--rate-hz", type=float, default=None, help="resample trials to this rate (e.g. 1000); the "
                   "clock a bag's streams are put on (default 30 for bags)")
    add_bag_flags(p)
    p.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic dataset")


def add_bag_flags(p: argparse.ArgumentParser) -> None:
    """``--max-gap-ms`` and ``--topics``: how a ROS 2 bag is read."""
    p.add_argument("--max-gap-ms", type=float, default=100.0, help="ROS 2 bags: a longer gap between a stream's "
                   "messages splits the trial there (reported, never interpolated across)")
    p.add_argument("--topics", metavar="FILE", default=None, help="ROS 2 bags: a topic map (JSON or TOML) naming "
                   "which topic fills which arm and quantity (default: the dVRK 2.x or 1.x names the bag holds)")


def load_data(path: str, task: str | None, args, users=None, skill=None):
    """A :class:`tikf.data.jigsaws.LoadResult` of ``path``: ROS 2 bags (a ``.mcap`` file or a folder of them) on
    ``--rate-hz`` (30) with ``--max-gap-ms`` and ``--topics``, or a JIGSAWS root; each gap of a bag a line on
    stderr."""
    from tikf.data import rosbag

    if rosbag.is_bag_source(path):
        tmap = rosbag.load_topic_map(args.topics) if getattr(args, "topics", None) else None
        return rosbag.load_bags(path, task=task, users=users, skill=skill, rate_hz=getattr(args, "rate_hz", None),
                                max_gap_ms=getattr(args, "max_gap_ms", rosbag.DEFAULT_MAX_GAP_MS), topic_map=tmap,
                                note=warn)
    from tikf.data.jigsaws import load_dataset

    return load_dataset(path, task=task or "Suturing", users=users, skill=skill)


def load_trials(args) -> list:
    """Trials from ``--data`` (reporting files that failed) or the synthetic generator; resampled."""
    from tikf.data.resample import resample

    if args.data:
        from tikf.data.rosbag import is_bag_source

        bags = is_bag_source(args.data)
        task = args.task or (None if bags else "Suturing")
        res = load_data(args.data, task, args, users=args.users, skill=args.skill)
        if bags and not res.trials and len(res.errors) == 1:
            raise res.errors[0]  # the one bag: its fault is the one line
        for err in res.errors:
            warn(f"skipped a bad file: {err}")
        trials = res.trials
        if not trials:
            what = f"{task} trials" if task else "trials"
            raise TikfError(f"--data {args.data}: no usable {what}"
                            + (f" for users {args.users}" if args.users else ""))
    else:
        from tikf.data.synthetic import generate_dataset

        trials = generate_dataset(seed=args.data_seed, users=args.users or "BCDEF")
    if args.rate_hz and any(abs(t.rate_hz - args.rate_hz) > 1e-9 for t in trials):
        if args.rate_hz <= 0 or args.rate_hz > 20_000:
            raise TikfError(f"--rate-hz {args.rate_hz:g}: must be in (0, 20000]")
        trials = [resample(t, args.rate_hz) for t in trials]
    return trials
