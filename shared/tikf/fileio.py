"""Writing files so that a failure leaves nothing that looks complete; reading a JSON object with one clear error.

A file is written under a temporary name in its own folder (``.<name>.<random>.tmp``) and renamed into place
(``os.replace``) once whole; on any failure the temporary is removed and an old file of that name is left as it
was. A path that exists but is no regular file (``/dev/null``, a pipe) is written in place. Every failure is an
:class:`~tikf.errors.OutputError` naming the path (and the flag it came from) and the reason."""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from tikf.errors import OutputError


def reason(e: OSError, path) -> str:
    """Why ``e`` happened to ``path``, in a few words (the part of the path that is a file, not a folder, is
    named)."""
    if e.errno in (errno.ENOTDIR, errno.EEXIST):
        for p in (Path(path), *Path(path).parents):
            if p.exists():
                if not p.is_dir():
                    return f"{p} is not a folder"
                break
    return e.strerror or str(e)


def ensure_dir(path, what: str | None = None) -> Path:
    """The folder ``path``, made with its parents if need be; one that cannot be is an OutputError."""
    p = Path(path)
    if p.is_dir():
        return p
    if p.exists():
        raise OutputError(p, "cannot create it (a file of that name is there)", what)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(p, f"cannot create it ({reason(e, p)})", what) from None
    return p


def ensure_parent(path, what: str | None = None) -> Path:
    """``Path(path)``, its folder made if need be (following links); one that cannot be is an OutputError naming
    ``path``."""
    folder = Path(os.path.realpath(path)).parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(path, f"cannot create its folder ({reason(e, folder)})", what) from None
    return Path(path)


def _in_place(real: Path, target, what, text: bool) -> Iterator[IO]:
    if real.is_dir():
        raise OutputError(target, "cannot write it (it is a folder)", what)
    try:
        with open(real, "w" if text else "wb", encoding="utf-8" if text else None) as f:  # noqa: SIM115
            yield f
    except OSError as e:
        raise OutputError(target, f"cannot write it ({reason(e, real)})", what) from None


@contextlib.contextmanager
def atomic_output(path, what: str | None = None, text: bool = False, mode: int = 0o666,
                  fsync: bool = True) -> Iterator[IO]:
    """A file (binary, or text with ``text``) whose content becomes ``path`` when the block ends without an
    error; its folder is made if need be. ``mode`` before the umask (``0o600`` for a key); ``fsync``: on disk
    before the rename. A symbolic link is followed (its target is replaced, not the link)."""
    real = Path(os.path.realpath(path))
    if real.exists() and not real.is_file():
        yield from _in_place(real, path, what, text)
        return
    ensure_parent(path, what)
    tmp = real.with_name(f".{real.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    except OSError as e:
        raise OutputError(path, f"cannot write it ({reason(e, real)})", what) from None
    try:
        with os.fdopen(fd, "w" if text else "wb", encoding="utf-8" if text else None) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, real)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OutputError(path, f"cannot write it ({reason(e, real)})", what) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path, data: bytes, what: str | None = None, mode: int = 0o666) -> Path:
    """``data`` as the file ``path``, whole or not at all (see :func:`atomic_output`); returns ``Path(path)``."""
    with atomic_output(path, what, mode=mode) as f:
        f.write(data)
    return Path(path)


def write_text_atomic(path, text: str, what: str | None = None, mode: int = 0o666) -> Path:
    """``text`` (UTF-8) as the file ``path``, whole or not at all; returns ``Path(path)``."""
    return write_bytes_atomic(path, text.encode(), what, mode)


def append_line(path, line: str, what: str | None = None) -> None:
    """Append one line (``line`` without its newline, UTF-8) to ``path`` in a single ``write`` on a file opened for
    appending, then sync it: a line is there whole or, cut short by a crash, is the file's last, unterminated one
    (:func:`repair_lines` removes it before the next append)."""
    data = (line.rstrip("\n") + "\n").encode()
    ensure_parent(path, what)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            if os.write(fd, data) != len(data):
                raise OSError(errno.EIO, "short write")
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as e:
        raise OutputError(path, f"cannot append to it ({reason(e, path)})", what) from None


def repair_lines(path) -> int:
    """Cut an unterminated last line (a write cut short) off the file ``path``; the bytes removed (0 if none or no
    file)."""
    p = Path(path)
    if not p.is_file():
        return 0
    data = p.read_bytes()
    if not data or data.endswith(b"\n"):
        return 0
    keep = data.rfind(b"\n") + 1
    with open(p, "r+b") as f:
        f.truncate(keep)
    return len(data) - keep


def read_json_object(path, what: str, error: type[Exception]) -> dict:
    """The JSON object in file ``path`` (a ``what``, e.g. ``model file``); ``error`` naming the path otherwise: no
    such file, unreadable or not JSON, or JSON that is not an object."""
    import json

    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise error(f"{path}: not a readable JSON {what} ({e})") from None
    if not isinstance(doc, dict):
        raise error(f"{path}: a {what} holds a JSON object, found {type(doc).__name__}")
    return doc
