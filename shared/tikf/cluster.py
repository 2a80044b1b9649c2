"""Independent tasks on a Dask distributed cluster: ``local:N`` starts a :class:`distributed.LocalCluster` of N
worker processes (one thread each), ``tcp://HOST:PORT`` connects to a running scheduler.

The client sends what every task shares once (scattered to every worker), submits one task per item (each with
its own key, ``pure=False``) and hands each result to the caller as it finishes (``as_completed``); only the client
writes anything. A worker that dies mid-task loses nothing: the scheduler gives its task to another worker (up to
``distributed.scheduler.allowed-failures`` deaths per task, 3 by default; past that the task fails, reported).
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections.abc import Callable, Iterable, Iterator

from tikf.errors import ConfigError, TikfError

_LOCAL = re.compile(r"^local:(\d+)$")
_REMOTE = re.compile(r"^(tcp|tls|ucx|ws|wss)://[^\s/]+:\d+$")


def parse(spec: str, flag: str = "--cluster") -> tuple[str, object]:
    """``("local", N)`` or ``("remote", address)``; a ConfigError naming ``flag`` otherwise."""
    m = _LOCAL.match(spec or "")
    if m:
        n = int(m.group(1))
        if not 1 <= n <= 256:
            raise ConfigError(f"{flag} {spec}: the number of local worker processes must be 1–256")
        return "local", n
    if _REMOTE.match(spec or ""):
        return "remote", spec
    raise ConfigError(f"{flag} {spec!r}: give local:N (N worker processes here) or a scheduler's address, "
                      "e.g. tcp://127.0.0.1:8786")


def _import():
    try:
        import distributed
    except ImportError:  # pragma: no cover - a dependency; a broken install
        raise TikfError("--cluster needs Dask's distributed scheduler: pip install 'dask[distributed]'") from None
    return distributed


@contextlib.contextmanager
def connect(spec: str, flag: str = "--cluster", timeout_s: float = 30.0) -> Iterator:
    """A :class:`distributed.Client` of ``spec`` (:func:`parse`), closed (and a local cluster stopped) at the
    end. A scheduler that cannot be reached is one ConfigError line."""
    kind, arg = parse(spec, flag)
    distributed = _import()
    logging.getLogger("distributed").setLevel(logging.ERROR)
    if kind == "local":
        with distributed.LocalCluster(n_workers=arg, threads_per_worker=1, processes=True, dashboard_address=None,
                                      silence_logs=logging.ERROR) as cluster, distributed.Client(cluster) as client:
            yield client
        return
    try:
        client = distributed.Client(arg, timeout=timeout_s)
    except (OSError, TimeoutError) as e:
        raise ConfigError(f"{flag} {arg}: cannot reach the scheduler ({type(e).__name__}: {e})") from None
    try:
        yield client
    finally:
        client.close()


def run(client, fn: Callable, shared, items: Iterable[tuple[str, tuple]], on_result: Callable[[str, object], None],
        prefix: str = "tikf") -> int:
    """``fn(shared, *args)`` for each ``(key, args)`` of ``items`` on the cluster, ``shared`` sent to every worker
    once; ``on_result(key, result)`` in the client as each finishes (whatever order). Results identical to
    calling ``fn`` here: the workers run the same code on the same inputs. The tasks run; a task that raised is
    re-raised here (a :class:`TikfError` as it is)."""
    distributed = _import()
    items = list(items)
    if not items:
        return 0
    (payload,) = client.scatter([shared], broadcast=True, hash=False)
    futures = {client.submit(fn, payload, *args, key=f"{prefix}-{key}", pure=False): key for key, args in items}
    try:
        for fut in distributed.as_completed(futures):
            try:
                result = fut.result()
            except distributed.scheduler.KilledWorker as e:
                raise TikfError(f"task {futures[fut]}: every worker that ran it died ({e})") from None
            on_result(futures[fut], result)
    except BaseException:
        client.cancel(list(futures))
        raise
    return len(futures)
