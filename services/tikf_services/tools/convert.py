"""``tikf convert``: JIGSAWS trials → ROS 2 bags (dVRK 2.x names), ROS 2 bags → the JIGSAWS layout, and a tikf
recording (``tikf monitor --record``) → a ROS 2 bag of its estimates and truth."""

from __future__ import annotations

import sys
from pathlib import Path

from tikf.errors import TikfError
from tikf.fileio import ensure_dir, ensure_parent
from tikf_services.tools.trials import Help, add_bag_flags, load_data, warn


def _kind(source: str) -> str:
    """``synthetic``, ``recording`` (a tikf MCAP recording), ``bags`` (ROS 2 bags) or ``jigsaws``."""
    from tikf.data.rosbag import is_bag_source
    from tikf.rosout import is_recording

    if source == "synthetic":
        return "synthetic"
    p = Path(source)
    if not p.exists():
        raise TikfError(f"convert: {source}: does not exist")
    if p.is_file() and p.suffix == ".mcap" and is_recording(p):
        return "recording"
    if is_bag_source(p):
        return "bags"
    return "jigsaws"


def _jigsaws_trials(args) -> list:
    from tikf.data.jigsaws import load_dataset, load_kinematics, parse_trial_name
    from tikf.data.trial import Trial

    p = Path(args.source)
    if args.source == "synthetic":
        from tikf.data.synthetic import generate_dataset

        return generate_dataset(seed=args.data_seed)
    if p.is_file():
        task, user, number = parse_trial_name(p)
        return [Trial(f"{task}_{user}{number:03d}", task, user, load_kinematics(p), source=str(p))]
    res = load_dataset(p, task=args.task, users=args.users)
    for err in res.errors:
        warn(f"skipped a bad file: {err}")
    return res.trials


def _pick(trials: list, names: str | None) -> list:
    if not names:
        return trials
    want = names.split(",")
    have = {t.name: t for t in trials}
    missing = [n for n in want if n not in have]
    if missing:
        raise TikfError(f"--trials: no trial {', '.join(missing)} (have {', '.join(sorted(have)[:8])}…)")
    return [have[n] for n in want]


def cmd_convert(args) -> int:
    from tikf.data import rosbag

    kind = _kind(args.source)
    out = Path(args.out)
    if out.suffix == ".mcap":  # before the work
        ensure_parent(out, "--out")
    else:
        ensure_dir(out, "--out")
    if kind == "recording":
        from tikf.rosout import recording_to_bag

        n = recording_to_bag(args.source, out)
        print(f"tikf convert: {args.source} (tikf recording) -> {out}: {n} ROS 2 messages")
        return 0
    if kind == "bags":
        from tikf.data.synthetic import write_dataset

        res = load_data(args.source, args.task, args, users=args.users)
        if not res.trials and len(res.errors) == 1:
            raise res.errors[0]
        for err in res.errors:
            warn(f"skipped a bad file: {err}")
        trials = _pick(res.trials, args.trials)
        if not trials:
            raise TikfError(f"convert: {args.source}: no usable trials")
        files = write_dataset(ensure_dir(out, "--out"), trials)
        print(f"tikf convert: {len(trials)} trial(s) from ROS 2 bags -> the JIGSAWS layout in {out} "
              f"({len(files)} files)")
        return 0
    trials = _pick(_jigsaws_trials(args), args.trials)
    if not trials:
        raise TikfError(f"convert: {args.source}: no usable trials")
    if out.suffix == ".mcap":
        if len(trials) != 1:
            raise TikfError(f"--out {out}: one bag file holds one trial; {len(trials)} selected (give a folder, "
                            "or --trials NAME)")
        paths = [rosbag.write_trial(trials[0], out)]
    else:
        ensure_dir(out, "--out")
        paths = []
        for t in trials:
            paths.append(rosbag.write_trial(t, out / rosbag.bag_name(t)))
            print(f"  {paths[-1]}", file=sys.stderr)
    print(f"tikf convert: {len(paths)} trial(s) -> ROS 2 bags (dVRK 2.x topics) in "
          f"{out if out.suffix != '.mcap' else out.parent}")
    return 0


def add_convert_command(sub) -> None:
    c = sub.add_parser("convert", help="JIGSAWS trials to ROS 2 bags (dVRK 2.x topics), ROS 2 bags to the JIGSAWS "
                       "layout, a tikf recording to a ROS 2 bag of its estimates and truth", formatter_class=Help)
    c.add_argument("source", metavar="SOURCE", help="a JIGSAWS root, task folder or .txt[.gz] file, or 'synthetic' "
                   "(-> bags); a ROS 2 bag or folder of bags (-> JIGSAWS text); a tikf recording .mcap (-> a bag)")
    c.add_argument("--out", required=True, metavar="PATH", help="a folder (one <trial>.mcap per trial, or the "
                   "JIGSAWS layout), or FILE.mcap (one trial, or the recording's bag)")
    c.add_argument("--task", default=None, help="only this task's trials")
    c.add_argument("--users", default=None, help="only these users' trials, e.g. BC")
    c.add_argument("--trials", default=None, metavar="NAME,…", help="only these trials")
    c.add_argument("--rate-hz", type=float, default=None, help="reading bags: the clock their streams are put on "
                   "(default 30)")
    add_bag_flags(c)
    c.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic dataset (SOURCE synthetic)")
    c.set_defaults(func=cmd_convert)

