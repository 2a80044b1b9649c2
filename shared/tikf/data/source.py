"""Pick one trial for a live run or a demo: a JIGSAWS trial by name, or the embedded synthetic one."""

from __future__ import annotations

from dataclasses import replace

from tikf.data.trial import Trial
from tikf.errors import DataError

DEFAULT_SYNTH_SEED = 1000  # a seed outside the default synthetic dataset (which the default model saw)


def select_trial(data: str | None = None, task: str = "Suturing", trial: str | None = None,
                 seed: int = DEFAULT_SYNTH_SEED, duration_s: float | None = None,
                 rate_hz: float | None = None) -> Trial:
    """The named trial of ``data`` (the first one without a name), or a synthetic trial from ``seed``;
    cut to ``duration_s`` and resampled to ``rate_hz`` when given. ``data`` may be a JIGSAWS root or a ROS 2 bag
    (or a folder of bags: their trials of ``task``, or every trial if none is of it), read on ``rate_hz``'s clock."""
    if data:
        from tikf.data import rosbag

        if rosbag.is_bag_source(data):  # ROS 2 bags: on the rate's clock (30 Hz by default), any task
            res = rosbag.load_bags(data, rate_hz=rate_hz)
            if not res.trials and res.errors:
                raise res.errors[0]
            task = task if any(t.task == task for t in res.trials) else None
            res.trials = [t for t in res.trials if task is None or t.task == task]
        else:
            from tikf.data.jigsaws import load_dataset

            res = load_dataset(data, task=task)
        by_name = {t.name: t for t in res.trials}
        if trial is None:
            if not res.trials:
                raise DataError(data, f"no usable {task} trials")
            t = res.trials[0]
        elif trial in by_name:
            t = by_name[trial]
        else:
            names = ", ".join(sorted(by_name)[:10])
            raise DataError(data, f"no trial {trial!r} for task {task} (have: {names}…)")
    else:
        from tikf.data.synthetic import generate_trial

        t = generate_trial(seed, user="S", trial_no=1, duration_s=duration_s or 60.0)
    if duration_s is not None:
        if duration_s <= 0:
            raise DataError(t.source or t.name, f"duration {duration_s} s must be positive")
        n = max(2, min(len(t), int(round(duration_s * t.rate_hz))))
        t = replace(t, kin=t.kin[:n])
    if rate_hz and abs(rate_hz - t.rate_hz) > 1e-9:
        from tikf.data.resample import resample

        t = resample(t, rate_hz)
    return t
