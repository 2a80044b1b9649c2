"""Recording to MCAP and reading back, with nothing of Zenoh: JSON messages on JSON-schema channels, and beside them
views of those messages (e.g. Foxglove's protobuf messages) on topics that begin with ``/``, which :func:`read`
passes over.

The files open in Foxglove: a JSON channel has a schema of encoding ``jsonschema`` (a JSON Schema object) and
message encoding ``json``; each of its messages is one UTF-8 JSON object. Chunks (zstd) are closed and flushed to the
operating system at least every ``flush_interval_s`` — by :meth:`Recorder.write` and by a background thread
while no messages come — so a process killed with SIGKILL loses at most the chunk in progress (about
``flush_interval_s`` of data). The file is only ever appended to; :func:`read` returns every message of the
complete chunks of a truncated file (it reads in the MCAP reader's non-seeking streaming mode) and stops at the
first incomplete record.

While recording, the file is ``<name>.partial``; :meth:`Recorder.close` renames it to ``<name>`` once the summary and
footer are written. A recording cut short (the process killed, the disk full) stays ``<name>.partial``, holding every
complete chunk: nothing that looks complete is ever a recording that is not.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel, Header, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from tikf import __version__
from tikf.errors import DataError
from tikf.fileio import reason

log = logging.getLogger("tikf.recording")

MAGIC = b"\x89MCAP0\r\n"
DEFAULT_CHUNK_SIZE = 1024 * 1024
MAX_RECORD_BYTES = 512 * 1024 * 1024  # a damaged length field must not make the reader allocate gigabytes
MAX_CHANNELS = 4096  # a flood of distinct topics must not grow the file's channel table without bound


def partial_path(path) -> Path:
    """Where the recording ``path`` is written until it is closed: ``<path>.partial``."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def check_new(path) -> Path:
    """``Path(path)`` once it is sure that a recording can begin there: neither it nor ``<path>.partial`` exists,
    and its folder is there (made if need be); a :class:`DataError` naming the path otherwise."""
    path = Path(path)
    for p in (path, partial_path(path)):
        if p.exists():
            cut = " (a recording cut short?)" if p != path else ""
            raise DataError(p, f"exists{cut}; a recording is never overwritten (choose another path)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DataError(path, f"cannot create its folder ({reason(e, path.parent)})") from None
    return path


class Recorder:
    """Append JSON messages to a new MCAP file; thread-safe.

    ``path`` must not exist, nor ``<path>.partial`` (a recording is never overwritten: :class:`DataError`
    otherwise); the messages go into ``<path>.partial`` (:attr:`file`), renamed to ``path`` by a clean
    :meth:`close`. A chunk is closed
    when it exceeds ``chunk_size`` bytes or is ``flush_interval_s`` old, whichever comes first; each closed chunk
    is written and flushed to the OS at once (and, with ``fsync``, synced to disk by the background thread).
    ``counters`` counts ``written`` messages and whatever the caller adds (e.g. skipped payloads)."""

    def __init__(self, path, chunk_size: int = DEFAULT_CHUNK_SIZE, flush_interval_s: float = 1.0,
                 compression: str = "zstd", fsync: bool = True, profile: str = ""):
        if flush_interval_s <= 0:
            raise ValueError("flush_interval_s must be > 0")
        if not 0 < chunk_size <= MAX_RECORD_BYTES // 2:
            raise ValueError(f"chunk_size must be in (0, {MAX_RECORD_BYTES // 2}]")
        self.path = Path(path)
        self.file = partial_path(self.path)  # where the messages are now; ``path`` once closed cleanly
        self.flush_interval_s = float(flush_interval_s)
        self.counters: Counter = Counter()
        self._fsync = fsync
        self._lock = threading.Lock()
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, tuple[int, int]] = {}  # topic -> (channel id, schema id)
        self._channel_ids: set[int] = set()
        self._pending = 0  # messages in the open chunk
        self._unsynced = False  # chunks written to the OS since the last fsync
        self._chunk_opened = 0.0  # monotonic time of the open chunk's first message
        self._closed = False
        self.failed: str | None = None  # why writing stopped, after a write error
        check_new(self.path)
        try:
            self._file = open(self.file, "xb")  # noqa: SIM115 - kept open for the recording's life
        except FileExistsError:
            raise DataError(self.file, "exists (a recording cut short?); a recording is never overwritten (choose "
                                       "another path)") from None
        except OSError as e:
            raise DataError(self.path, f"cannot create ({reason(e, self.file)})") from None
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile=profile, library=f"tikf {__version__}")
        self._writer.flush()  # the magic and header are on disk at once: even an empty recording is MCAP
        self._wake = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name=f"recorder-flush:{self.path.name}",
                                         daemon=True)
        self._flusher.start()

    # --- channels and messages ---------------------------------------------------------------------
    def channel(self, topic: str, schema_name: str, json_schema: dict) -> int:
        """The id of ``topic``'s channel (JSON messages, ``json_schema`` as its ``jsonschema``), registered on
        first use. A topic keeps the schema it was first registered with."""
        data = json.dumps(json_schema, sort_keys=True, separators=(",", ":")).encode()
        return self.raw_channel(topic, schema_name, SchemaEncoding.JSONSchema, data, MessageEncoding.JSON)

    def raw_channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                    message_encoding: str) -> int:
        """:meth:`channel` for any schema and message encoding (e.g. Foxglove's ``protobuf`` schemas): the id of
        ``topic``'s channel, registered on first use. :func:`read` gives only the messages of JSON channels whose
        topic does not begin with ``/``."""
        with self._lock:
            known = self._channels.get(topic)
            if known is not None:
                return known[0]
            if self._closed:
                raise ValueError(f"{self.path}: the recording is closed")
            if len(self._channels) >= MAX_CHANNELS:
                raise ValueError(f"{self.path}: more than {MAX_CHANNELS} topics")
            key = (schema_name, schema_encoding, bytes(schema_data))
            sid = self._schemas.get(key)
            if sid is None:
                sid = self._writer.register_schema(name=schema_name, encoding=schema_encoding, data=key[2])
                self._schemas[key] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding=message_encoding, schema_id=sid)
            self._channels[topic] = (cid, sid)
            self._channel_ids.add(cid)
            return cid

    def write(self, channel_id: int, doc: dict, log_time_ns: int, publish_time_ns: int, sequence: int = 0) -> bool:
        """Append ``doc`` as JSON to the channel; False (nothing written) once the recorder is closed. Raises
        ValueError for a document that is not plain JSON (e.g. NaN) and OSError when the disk fails."""
        return self.write_json(channel_id, json.dumps(doc, separators=(",", ":"), allow_nan=False).encode(),
                               log_time_ns, publish_time_ns, sequence)

    def write_json(self, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int,
                   sequence: int = 0) -> bool:
        """:meth:`write` for a document already encoded: ``data`` must be one UTF-8 JSON object."""
        return self.write_data(channel_id, data, log_time_ns, publish_time_ns, sequence)

    def write_data(self, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int,
                   sequence: int = 0) -> bool:
        """Append a message already encoded in its channel's message encoding; False once closed."""
        with self._lock:
            if self._closed:
                self.counters["after_close"] += 1
                return False
            if channel_id not in self._channel_ids:
                raise ValueError(f"{self.path}: no channel {channel_id} (use channel() first)")
            now = time.monotonic()
            self._writer.add_message(channel_id=channel_id, log_time=int(log_time_ns), data=data,
                                     publish_time=int(publish_time_ns), sequence=int(sequence) & 0xFFFFFFFF)
            self.counters["written"] += 1
            if not self._pending:
                self._chunk_opened = now
            self._pending += 1
            if now - self._chunk_opened >= self.flush_interval_s:
                self._flush_locked()  # the flusher thread syncs it to disk, off the caller's thread
        return True

    # --- flushing ----------------------------------------------------------------------------------
    def _flush_locked(self) -> None:
        try:
            self._writer.flush()  # closes the open chunk (with its message index) and flushes the stream
        except OSError as e:
            # a failed write (disk full, I/O error) may leave a partial record: stop here, so that the file stays
            # readable up to its last complete chunk instead of growing past a damaged one
            self.failed = f"{e.strerror or e}"
            self._closed = True
            self.counters["write_errors"] += 1
            log.error("recording %s: cannot write (%s): recording stopped; the file holds what came before",
                      self.file, self.failed)
            try:
                self._file.close()
            except OSError:
                pass
            raise
        self._pending = 0
        self._unsynced = True

    def _sync(self) -> None:
        try:
            os.fsync(self._file.fileno())
        except (OSError, ValueError):  # closed meanwhile, or a file system without fsync
            pass

    def _flush_loop(self) -> None:
        period = min(0.25, self.flush_interval_s / 4)
        while not self._wake.wait(period):
            with self._lock:
                if self._closed:
                    return
                if self._pending and time.monotonic() - self._chunk_opened >= self.flush_interval_s:
                    try:
                        self._flush_locked()
                    except OSError:  # counted and logged; the recorder is closed
                        return
                sync, self._unsynced = self._unsynced and self._fsync, False
            if sync:
                self._sync()

    def flush(self) -> None:
        """Close the open chunk and write it out now (OSError when that fails; the recorder then stops)."""
        with self._lock:
            if self._closed:
                return
            self._flush_locked()
            self._unsynced = False
        if self._fsync:
            self._sync()

    def close(self) -> None:
        """Write the open chunk, the summary and the footer, and close the file (idempotent; a write error is
        logged and kept in ``failed``, not raised)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            except OSError as e:  # logged, not raised: the file still holds every complete chunk
                self.failed = f"{e.strerror or e}"
                self.counters["write_errors"] += 1
                log.error("recording %s: cannot finish (%s); readable up to its last complete chunk", self.file,
                          self.failed)
            finally:
                try:
                    self._file.close()
                except OSError:
                    pass
            if self.failed is None:
                self._complete()
        self._wake.set()
        if self._flusher is not threading.current_thread():
            self._flusher.join(5)

    def _complete(self) -> None:
        """``<path>.partial`` becomes ``path`` (never over a file that appeared there meanwhile)."""
        try:
            os.link(self.file, self.path)  # fails if ``path`` exists: nothing is overwritten
            os.unlink(self.file)
        except FileExistsError:
            log.error("recording %s: %s appeared meanwhile; the recording stays %s", self.path, self.path, self.file)
            return
        except OSError:  # a file system without hard links
            try:
                if self.path.exists():
                    raise FileExistsError(self.path)
                os.replace(self.file, self.path)
            except OSError as e:
                log.error("recording %s: cannot rename %s to it (%s); the recording stays there", self.path,
                          self.file, e.strerror or e)
                return
        self.file = self.path

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- reading -------------------------------------------------------------------------------------------
# what the streaming reader raises at a truncated or damaged tail: a short read, a short struct, a chunk
# whose CRC or compression does not check out, a record length past the end
_TAIL_ERRORS = (McapError, struct.error, ValueError, EOFError, OverflowError, MemoryError)
try:
    import zstandard

    _TAIL_ERRORS += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover - mcap's writer needs it for zstd anyway
    pass


class Reading:
    """An iterator of ``(topic, doc, log_time_ns, publish_time_ns)`` in file order. After it is exhausted,
    ``truncated`` says whether the file ended inside a record (or before its footer), ``problem`` what stopped
    it, and ``count`` how many messages it gave."""

    def __init__(self, path):
        self.path = Path(path)
        self.truncated = False
        self.problem: str | None = None
        self.count = 0
        try:
            f = open(self.path, "rb")  # noqa: SIM115 - closed when the iteration ends
        except OSError as e:
            cut = partial_path(self.path)
            hint = f"; {cut} is a recording cut short" if not self.path.exists() and cut.is_file() else ""
            raise DataError(self.path, f"cannot read ({e.strerror or e}{hint})") from None
        head = f.read(len(MAGIC))
        if head != MAGIC:
            f.close()
            raise DataError(self.path, "not an MCAP file (empty)" if not head else
                            f"not an MCAP file (starts with {head[:8]!r})")
        f.seek(0)
        self._file = f
        self._it = self._messages()

    def __iter__(self) -> Reading:
        return self

    def __next__(self) -> tuple[str, dict, int, int]:
        return next(self._it)

    def close(self) -> None:
        self._it.close()
        self._file.close()

    def _messages(self) -> Iterator[tuple[str, dict, int, int]]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        records = StreamReader(self._file, validate_crcs=True, record_size_limit=MAX_RECORD_BYTES).records
        first = True
        footer = False
        try:
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    footer = True
                    break
                except InvalidMagic:  # the footer's closing magic is damaged
                    self._stop("damaged end magic")
                    break
                except _TAIL_ERRORS as e:
                    if first and not isinstance(e, EndOfFile | struct.error):  # not merely cut short
                        raise DataError(self.path, f"MCAP magic, but no readable header ({type(e).__name__})") from None
                    self._stop(f"{type(e).__name__}: {e}" if str(e) else type(e).__name__)
                    break
                if first:
                    first = False
                    if not isinstance(rec, Header):
                        raise DataError(self.path, f"MCAP magic, but the first record is a {type(rec).__name__}")
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        self._stop(f"a message of unknown channel {rec.channel_id}")
                        break
                    if ch.message_encoding != MessageEncoding.JSON or ch.topic.startswith("/"):
                        continue  # a view of the messages (or not one of ours): skipped
                    try:
                        doc = json.loads(rec.data)
                    except ValueError:
                        self._stop(f"a message on {ch.topic} that is not JSON")
                        break
                    self.count += 1
                    yield ch.topic, doc, rec.log_time, rec.publish_time
        finally:
            self._file.close()
        if not footer and not self.truncated:
            self.truncated = True

    def _stop(self, problem: str) -> None:
        self.truncated = True
        self.problem = problem
        log.info("%s: truncated (%s): read the %d messages before it", self.path, problem, self.count)


def read(path) -> Reading:
    """The messages of an MCAP recording as ``(topic, doc, log_time_ns, publish_time_ns)``, in file order (the JSON
    channels; topics that begin with ``/`` hold views, passed over).

    A truncated file gives the messages of its complete chunks (see :class:`Reading`). A missing file, an empty
    one, or one that is not MCAP raises :class:`DataError` naming it (at once, before any iteration)."""
    return Reading(path)
