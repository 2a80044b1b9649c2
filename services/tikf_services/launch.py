"""Starting, waiting on and stopping the processes of a pipeline — for the demo, the soak, the hosts and the
benchmarks: a free port, the children (each in its own process group, logged to a file), waiting for
liveliness, stopping.

A service child is ``tikf <service> --config FILE``: the launcher writes the child's typed configuration —
the fields the tool chose; the child's defaults fill the rest — as JSON. The ``TIKF_<FIELD>`` variables of
those fields are removed from the child's environment (``env -u``), so that the tool's choice beats the
environment as a flag would; the other variables still apply."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from tikf.errors import OutputError, TikfError
from tikf.fileio import reason, write_text_atomic
from tikf_services.config import ENV_PREFIX, ServiceConfig, Settings
from tikf_services.runtime import open_session, wait_for_services

TIKF = (sys.executable, "-m", "tikf_services.cli")  # the tikf command, run by this interpreter


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def popen(argv: Sequence[str], log=None, show: bool = False) -> subprocess.Popen:
    """Start ``argv`` in a process group of its own (so that it is stopped with everything it starts), its
    output into ``log`` (an open file; None: discarded), its stderr left on ours with ``show``."""
    out = subprocess.DEVNULL if log is None else log
    return subprocess.Popen(list(argv), stdout=out, stderr=None if show else out,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)


def run_to_end(argv: Sequence[str], timeout_s: float | None = None) -> subprocess.CompletedProcess:
    """Run ``argv`` to its end, its output captured as text; still running after ``timeout_s`` is a TikfError."""
    try:
        return subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise TikfError(f"{' '.join(argv[:4])} …: still running after {timeout_s:g} s") from None


def write_config(config: Settings, path: Path) -> Path:
    """``config`` as the JSON file a child reads with ``--config``: the fields that were set."""
    return write_text_atomic(path, config.model_dump_json(exclude_unset=True, indent=1) + "\n")


def unset_environment(config: Settings) -> list[str]:
    """``env -u VAR …`` for the variables of ours that would override ``config``'s fields in a child (none: [])."""
    names = {ENV_PREFIX + n.upper() for n in config.model_fields_set}
    drop = sorted(k for k in os.environ if k.upper() in names)  # pydantic-settings reads names in any case
    return ["env", *(a for k in drop for a in ("-u", k))] if drop else []


class Children:
    """The child processes of one run, by label; all are stopped (SIGTERM, then SIGKILL) whatever happens.

    With ``out``, each child logs into ``out/<label>.log``, its configuration is ``out/<label>.config.json`` and
    ``out/children.json`` lists the pids; without, output is discarded and the configurations go to a temporary
    folder, removed at :meth:`stop_all`."""

    def __init__(self, out: Path | None = None):
        self.out = out
        self._tmp = None if out is not None else Path(tempfile.mkdtemp(prefix="tikf-launch-"))
        self.procs: dict[str, subprocess.Popen] = {}
        self.codes: dict[str, int] | None = None
        self._logs = []

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *_exc) -> None:
        self.stop_all()

    def _config_argv(self, label: str, service: str, config: Settings, args: Sequence[str]) -> list[str]:
        path = write_config(config, (self.out or self._tmp) / f"{label}.config.json")
        return [*unset_environment(config), *TIKF, service, *args, "--config", str(path)]

    def start(self, label: str, service: str, config: Settings, *args: str, show: bool = False,
              spawn: Callable | None = None) -> subprocess.Popen:
        """Start ``tikf <service> [args] --config FILE`` with ``config`` as the child ``label``; ``spawn(argv,
        log)`` starts it elsewhere (in a network namespace, say)."""
        return self.start_command(label, self._config_argv(label, service, config, args), show, spawn)

    def start_command(self, label: str, argv: Sequence[str], show: bool = False,
                      spawn: Callable | None = None) -> subprocess.Popen:
        """Start any program as the child ``label`` (a load generator, say)."""
        log = None
        if self.out is not None:
            path = self.out / f"{label}.log"
            try:
                log = open(path, "wb")  # noqa: SIM115 - the child's output, closed at stop_all
            except OSError as e:
                raise OutputError(path, f"cannot write it ({reason(e, path)})") from None
            self._logs.append(log)
        p = spawn(list(argv), log) if spawn is not None else popen(argv, log, show)
        self.procs[label] = p
        if self.out is not None:
            write_text_atomic(self.out / "children.json", json.dumps({n: q.pid for n, q in self.procs.items()}))
        return p

    def run(self, label: str, service: str, config: Settings, *args: str, timeout_s: float | None = None,
            prefix: Sequence[str] = ()) -> subprocess.CompletedProcess:
        """Run ``[prefix] tikf <service> [args] --config FILE`` to its end, output captured (not a child)."""
        return run_to_end([*prefix, *self._config_argv(label, service, config, args)], timeout_s)

    def check(self) -> None:
        """A TikfError naming the first child that ended with an error (and the end of its log)."""
        for name, p in self.procs.items():
            if p.poll() is not None and p.returncode != 0:
                tail = ""
                if self.out is not None:
                    lines = (self.out / f"{name}.log").read_text(errors="replace").strip().splitlines()[-3:]
                    tail = ": " + " | ".join(lines)
                raise TikfError(f"{name} exited with {p.returncode}{tail}")

    def wait(self, label: str, timeout_s: float, check: bool = True) -> int | None:
        """Wait for the child ``label`` to end (failing fast, with ``check``, when another one fails); its exit
        code, or None if it still runs after ``timeout_s``."""
        p = self.procs[label]
        deadline = time.monotonic() + timeout_s
        while p.poll() is None:
            if check:
                self.check()
            if time.monotonic() > deadline:
                return None
            time.sleep(0.2)
        return p.returncode

    def left(self) -> list[str]:
        """The children still running."""
        return [n for n, p in self.procs.items() if p.poll() is None]

    def stop_all(self, timeout_s: float = 3.0) -> dict[str, int]:
        """Stop every child (once; later calls return the same exit codes)."""
        if self.codes is None:
            self.codes = stop_processes(self.procs, timeout_s)
            for f in self._logs:
                f.close()
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)
        return self.codes


def wait_alive(endpoint: str, session: str, names, timeout_s: float, check: Callable[[], None] | None = None,
               zenoh_config: str | None = None, progress: Callable[[list[str]], None] | None = None) -> float:
    """Wait until every named service of ``session`` holds its liveliness token (``check`` runs between
    polls, e.g. to fail fast when a child process died; ``progress(missing)`` too); the seconds waited."""
    cfg = ServiceConfig(session=session, connect=[endpoint], connect_timeout_s=timeout_s, zenoh_config=zenoh_config)
    s = open_session(cfg)
    try:
        return wait_for_services(s, session, names, timeout_s, check, progress=progress)
    finally:
        s.close()


def stop_processes(procs: dict, timeout_s: float = 3.0) -> dict:
    """SIGTERM every child's process group (children are started with ``start_new_session``), wait up to
    ``timeout_s`` in all, SIGKILL what is left; returns the exit codes by name."""
    for p in procs.values():
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    codes = {}
    for name, p in procs.items():
        try:
            codes[name] = p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            codes[name] = p.wait()
    return codes
