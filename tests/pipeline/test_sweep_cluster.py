"""tikf sweep and tikf results on a real Dask cluster (2 worker processes): the same JSON as on one machine, also
when a worker is killed in the middle of the sweep (its cell is redone on a worker, nothing counted twice)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from distributed.diagnostics.plugin import WorkerPlugin

from tikf_services.launch import TIKF

# 5 delays × 5 losses × the 25 Suturing trials (their first 4 s), both instruments, 1 seed: affordable, really 5×5
GRID = ["--tasks", "Suturing", "--duration-s", "4", "--seeds", "1", "--seed", "7", "--profile", "two-way",
        "--delays-ms", "0,50,100,200,300", "--jitters-ms", "20", "--losses", "0,0.05,0.1,0.2,0.3", "--no-heatmaps"]


def tikf(*args, timeout=900):
    p = subprocess.run([*TIKF, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr
    return p


@pytest.fixture(scope="module")
def local(tmp_path_factory, jigsaws_dir):
    """The sweep on this machine, one process: its folder."""
    out = tmp_path_factory.mktemp("local")
    tikf("sweep", "--data", jigsaws_dir, *GRID, "--out", out)
    return out


def test_a_sweep_on_a_local_cluster_gives_the_same_json(local, tmp_path, jigsaws_dir):
    """The 5 × 5 Suturing sweep with --cluster local:2 (a LocalCluster of 2 worker processes) writes the very bytes
    of the one-process sweep's JSON."""
    tikf("sweep", "--data", jigsaws_dir, *GRID, "--cluster", "local:2", "--out", tmp_path)
    assert (tmp_path / "sweep.json").read_bytes() == (local / "sweep.json").read_bytes()
    run = json.loads((tmp_path / "sweep-run.json").read_text())
    assert run["computed"] == 25 and run["cluster"] == "local:2"
    doc = json.loads((tmp_path / "sweep.json").read_text())
    cells = doc["tasks"]["Suturing"]["cells"]
    assert len(cells) == 25 and {c["runs"] for c in cells} == {25}
    assert set(cells[0]["figures"]["instruments"]) == {"right", "left"}


class KillOnce(WorkerPlugin):
    """A worker plugin: the worker that starts the ``after``-th cell of the cluster kills itself (SIGKILL) as it
    starts it, once (a marker file says it happened; its nanny then starts a new worker)."""

    name = "tikf-test-kill-once"

    def __init__(self, folder: str, after: int):
        self.folder, self.after = folder, after

    def setup(self, worker):
        self.worker = worker

    def transition(self, key, start, finish, *args, **kwargs):
        if finish != "executing" or not str(key).startswith("cell-"):
            return
        with open(os.path.join(self.folder, "started"), "a") as f:
            f.write(f"{os.getpid()}\n")
        marker = os.path.join(self.folder, "killed")
        with open(os.path.join(self.folder, "started")) as f:
            n = len(f.read().split())
        if n >= self.after and not os.path.exists(marker):
            with open(marker, "w") as f:
                f.write(f"{os.getpid()} {key}\n")
            os.kill(os.getpid(), signal.SIGKILL)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_worker_killed_mid_sweep_changes_nothing(local, tmp_path, jigsaws_dir):
    """A scheduler and 2 worker processes started here, one worker killed (SIGKILL) as it starts the 4th cell: the
    sweep pointed at the scheduler (--cluster tcp://…) still writes the one-process sweep's JSON, and its store
    holds each of the 25 cells once."""
    import cloudpickle
    from distributed import Client, LocalCluster

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    port = _free_port()
    folder = tmp_path / "kill"
    folder.mkdir()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", scheduler_port=port,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        client.register_plugin(KillOnce(str(folder), after=4))
        before = set(client.run(os.getpid).values())
        tikf("sweep", "--data", jigsaws_dir, *GRID, "--cluster", f"tcp://127.0.0.1:{port}", "--out", tmp_path / "out")
        after = set(client.run(os.getpid).values())
    killed = (folder / "killed").read_text().split()
    assert int(killed[0]) in before and int(killed[0]) not in after  # that worker died; a new one took its place
    assert (tmp_path / "out" / "sweep.json").read_bytes() == (local / "sweep.json").read_bytes()
    lines = (tmp_path / "out" / "cells.jsonl").read_text().splitlines()
    assert len(lines) == 25 == len({json.loads(x)["key"] for x in lines})


def test_results_on_a_cluster_give_the_same_runs(tmp_path):
    """tikf results --cluster local:2 on a small synthetic dataset: every run's reproduce.json equals the one-process
    run's but for its timing."""
    data = tmp_path / "data"
    tikf("synth", "--out", data, "--users", "BCD", "--trials-per-user", "1", "--duration-s", "6")
    common = ["--data", data, "--tasks", "Synthetic", "--profiles", "paper,two-way", "--conditions", "table1-wan",
              "--seeds", "2"]
    tikf("results", *common, "--cluster", "local:2", "--out", tmp_path / "cluster")
    tikf("results", *common, "--out", tmp_path / "local")
    for profile in ("paper", "two-way"):
        a, b = (json.loads(Path(tmp_path, w, "Synthetic", f"{profile}-table1-wan", "reproduce.json").read_text())
                for w in ("local", "cluster"))
        for d in (a, b):  # every number but the timings
            d.pop("seconds")
            d["figure"] = d["figure_conditions"] = None
            for e in d["estimators"].values():
                e.pop("seconds"), e.pop("us_per_tick")
        assert a == b
