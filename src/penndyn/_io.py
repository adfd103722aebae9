"""Atomic file writing (a temporary file in the same folder, fsynced, then renamed) and
append-only JSON-lines journals."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """Open ``path`` for binary writing so that it appears whole or not at all.

    The data goes to a temporary file beside ``path``; on success it is flushed, fsynced
    and renamed over ``path``. On any exception the temporary file is removed and an
    existing ``path`` is left untouched.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    # mkstemp makes the file private (0600); give it the mode a plain open() would.
    os.chmod(tmp, _existing_mode(target) or (0o666 & ~_umask()))
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise _naming(exc, target) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(target.parent)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path) as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _naming(exc: OSError, path: Path) -> OSError:
    """``exc`` with ``path`` as its file name where it had none (a full disk's write
    says only "No space left on device")."""
    if exc.filename is not None or exc.errno is None:
        return exc
    return type(exc)(exc.errno, exc.strerror, str(path))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _existing_mode(target: Path) -> int | None:
    try:
        return target.stat().st_mode & 0o777
    except FileNotFoundError:
        return None


def _fsync_dir(folder: Path) -> None:
    # Makes the rename itself durable; not every platform lets a folder be opened.
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def append_json_line(path: str | os.PathLike[str], record: dict) -> None:
    """Append one JSON line to a journal, flushed and fsynced. The file is only ever
    appended to; a torn last line (a kill mid-write) is closed with a newline first so
    that the new record starts on a line of its own."""
    target = Path(path)
    try:
        with open(target, "ab") as fh:
            if fh.tell() > 0:
                with open(target, "rb") as check:
                    check.seek(-1, os.SEEK_END)
                    if check.read(1) != b"\n":
                        fh.write(b"\n")
            fh.write((json.dumps(record) + "\n").encode("utf-8"))
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise _naming(exc, target) from None


def read_json_lines(path: str | os.PathLike[str]) -> tuple[list[dict], list[int]]:
    """The records of a JSON-lines journal and the numbers (from 1) of the lines that
    could not be read: a bad line anywhere is skipped, never ends the reading."""
    target = Path(path)
    if not target.exists():
        return [], []
    records, bad = [], []
    for number, line in enumerate(target.read_bytes().split(b"\n"), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            bad.append(number)
            continue
        if isinstance(record, dict):
            records.append(record)
        else:
            bad.append(number)
    return records, bad


def read_json(path: str | os.PathLike[str], what: str,
              required: dict[str, type | tuple[type, ...]] | None = None) -> dict:
    """A JSON object from ``path``, checked: UTF-8, valid JSON, an object, and each key of
    ``required`` present with a value of its type. Anything else is one ``DataError``
    naming the file (``what`` says what it should be, e.g. "a search's settings")."""
    from penndyn.errors import DataError  # noqa: PLC0415 (errors imports nothing of ours)

    target = Path(path)
    try:
        value = json.loads(target.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise DataError(f"{target}: not UTF-8 text (byte {exc.start}); it is not {what}"
                        ) from None
    except json.JSONDecodeError as exc:
        raise DataError(f"{target}: not valid JSON ({exc.msg}, line {exc.lineno}); it is "
                        f"not {what}") from None
    if not isinstance(value, dict):
        raise DataError(f"{target}: holds a JSON {type(value).__name__}, not {what}")
    for key, kind in (required or {}).items():
        if key not in value:
            raise DataError(f"{target}: no {key!r}; it is not {what}")
        if not isinstance(value[key], kind) or (
                isinstance(value[key], bool) and kind in (int, float, (int, float))):
            raise DataError(f"{target}: {key!r} is {value[key]!r}; it is not {what}")
    return value
