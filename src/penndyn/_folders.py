"""Output folders that penndyn owns: a manifest, a lock, and replacement by rename.

Every folder penndyn writes carries ``penndyn.json`` (what wrote it, when, with which
settings, the SHA-256 of each file). The rules, shared by the CLI and the Python API:

* a folder that does not exist or is empty is penndyn's to write;
* a folder with penndyn's manifest of the same kind is replaced only when asked
  (``force``), and only if it holds nothing but the files its manifest lists, each
  unchanged since (its SHA-256 the manifest's; a folder still being written, status
  ``running``, is not compared);
  the new content is written beside it and swapped in by rename after the work
  succeeded, so a failure leaves the old folder as it was;
* any other folder (no manifest, another kind, or files the manifest does not list) is
  refused with its name and never changed;
* one writer at a time: ``lock`` holds an ``fcntl`` lock beside the folder for the run.

``writing`` is the one sequence every writer of an output folder goes through (lock,
ownership, where to write, manifest, swap); ``recover`` finishes or drops what a kill
left of a swap. Callers never name the hidden siblings these use.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from penndyn._io import atomic_write_text
from penndyn.errors import PenndynError

MANIFEST = "penndyn.json"
#: Folders penndyn wrote before manifests existed, by kind: (files that must be there,
#: the only files allowed at the top level, or None for any).
LEGACY = {
    "model": ({"config.json", "weights.safetensors"},
              {"config.json", "weights.safetensors", "metrics.json", "train_log.jsonl"}),
    "export": ({"export.json", "penndyn_model.c"},
               {"export.json", "penndyn_model.c", "penndyn_model.h", "penndyn_rt.h"}),
    "search": ({"search.json"}, None),
    "table-build": ({"settings.json"}, None),
}


class FolderError(PenndynError):
    """An output folder that penndyn may not write (not its own, or in use)."""


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _files(folder: Path) -> list[str]:
    """Every file under ``folder`` (relative, POSIX), the manifest excluded."""
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.is_file() and p.name != MANIFEST)


def read_manifest(folder: Path) -> dict[str, Any] | None:
    """The manifest of ``folder``, or None when it has none (or an unreadable one)."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return manifest if isinstance(manifest, dict) and "kind" in manifest else None


def write_manifest(folder: Path, kind: str, settings: dict[str, Any] | None = None,
                   status: str = "complete") -> dict[str, Any]:
    """Write ``folder``'s manifest with the SHA-256 of every file in it (atomically)."""
    from penndyn import __version__  # noqa: PLC0415 (the package imports this module)

    folder = Path(folder)
    manifest = {
        "kind": kind,
        "status": status,
        "writer": f"penndyn {__version__}",
        "written": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "settings": settings or {},
        "files": {name: sha256(folder / name) for name in _files(folder)},
    }
    atomic_write_text(folder / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


def _legacy(folder: Path, kind: str) -> bool:
    """A folder of ``kind`` that penndyn wrote before manifests existed."""
    if kind not in LEGACY:
        return False
    required, allowed = LEGACY[kind]
    names = {p.name for p in folder.iterdir()}
    if not required <= names or (allowed is not None and not names <= allowed):
        return False
    if kind != "model":
        return True
    try:
        return "model" in json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, TypeError):
        return False


def ownership(folder: Path, kind: str, compare: bool = True) -> str:
    """``new`` (absent or empty), ``ours`` (penndyn's folder of this kind, nothing else in
    it, and with ``compare`` none of its files changed since) or raises ``FolderError``
    naming why penndyn may not write it. ``compare=False``: for a caller that adds to
    the folder (a resumed search) and replaces none of it."""
    folder = Path(folder)
    if not folder.exists():
        return "new"
    if not folder.is_dir():
        raise FolderError(f"{folder} exists and is not a folder")
    if not any(folder.iterdir()):
        return "new"
    manifest = read_manifest(folder)
    if manifest is None:
        if _legacy(folder, kind):
            return "ours"
        raise FolderError(
            f"{folder} is not empty and penndyn did not write it (no {MANIFEST}); "
            "penndyn never changes such a folder: choose another --out")
    if manifest["kind"] != kind:
        raise FolderError(f"{folder} holds a penndyn {manifest['kind']}, not a {kind}; "
                          "choose another --out")
    listed = set(manifest.get("files") or {})
    extra = [name for name in _files(folder) if name not in listed
             and not (manifest.get("status") == "running")]
    if extra:
        shown = ", ".join(extra[:5]) + (" ..." if len(extra) > 5 else "")
        raise FolderError(f"{folder} holds files penndyn did not write ({shown}); "
                          "move them away or choose another --out")
    if compare and manifest.get("status") != "running":
        changed = _changed(folder, manifest.get("files") or {})
        if changed:
            shown = ", ".join(changed[:5]) + (" ..." if len(changed) > 5 else "")
            raise FolderError(f"{folder}: {shown} changed since penndyn wrote it; penndyn "
                              "replaces only what nobody changed: move the folder away or "
                              "choose another --out")
    return "ours"


def _changed(folder: Path, listed: dict[str, Any]) -> list[str]:
    """The listed files that are there and whose SHA-256 is not the manifest's (a file
    the user deleted is no loss)."""
    changed = []
    for name, digest in sorted(listed.items()):
        path = folder / name
        if path.is_file() and (not isinstance(digest, str) or sha256(path) != digest):
            changed.append(name)
    return changed


def _absolute(folder: Path) -> Path:
    """``folder`` absolute and normalized (``.``, ``..`` and ``a/..`` removed): its name
    and parent are those of the folder itself."""
    return Path(os.path.abspath(folder))


def staging_path(folder: Path) -> Path:
    """Where the replacement of ``folder`` is built: a hidden sibling."""
    folder = _absolute(folder)
    return folder.parent / f".{folder.name}.partial"


def swap_in(staging: Path, folder: Path) -> None:
    """Replace ``folder`` (the caller checked that it is penndyn's) by ``staging`` with
    renames; the old folder is removed last. It is first renamed onto a fresh, empty
    folder of a name no one else holds, so nothing but it is ever removed."""
    staging, folder = Path(staging), _absolute(folder)
    if not folder.exists():
        os.replace(staging, folder)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{folder.name}.old-", dir=folder.parent))
    os.replace(folder, old)  # onto the empty folder made for it
    os.replace(staging, folder)
    shutil.rmtree(old)


def _lock_path(folder: Path) -> Path:
    folder = _absolute(folder)
    return folder.parent / f".{folder.name}.lock"


def drop_lock(folder: Path) -> None:
    """Remove the lock file beside ``folder`` (no one may hold it): for a folder written
    inside another output folder, whose own lock covers it."""
    _lock_path(folder).unlink(missing_ok=True)


@contextlib.contextmanager
def lock(folder: Path) -> Iterator[None]:
    """Hold the lock of ``folder`` (a file beside it) for the block; a second writer gets
    a ``FolderError`` naming the holder. ``.`` and ``..`` are resolved first, so the lock
    of ``--out .`` lies beside the current folder, never in it."""
    folder = _absolute(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    path = _lock_path(folder)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
            raise FolderError(f"{folder} is being written by {holder}; wait for it or "
                              "choose another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"penndyn process {os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


def _finished(folder: Path) -> bool:
    """``folder`` (penndyn's) holds finished work: its manifest says complete, or it is a
    legacy folder written before manifests."""
    manifest = read_manifest(folder)
    return manifest is None or manifest.get("status") != "running"


def _fsync_tree(folder: Path) -> None:
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            with open(path, "rb") as fh:
                os.fsync(fh.fileno())


@dataclass
class Writing:
    """An output folder being written by ``writing``: the work goes into ``path`` (the
    folder itself, or its hidden sibling when it replaces finished work, swapped in at
    the end); ``settings`` go into the manifest when the work succeeded; ``resumed``
    says that ``path`` holds stopped work of penndyn's to continue."""

    folder: Path
    path: Path
    kind: str
    settings: dict[str, Any] = field(default_factory=dict)
    resumed: bool = False
    manifest: bool = True  # False: the caller writes the final manifest itself

    @property
    def replaces(self) -> bool:
        """The work is built beside ``folder`` and swapped in when it ends."""
        return self.path != self.folder


@contextlib.contextmanager
def writing(folder: Path, kind: str, *, force: bool = False, resumable: bool = False,
            resume: bool = False, exists: str | Exception | None = None
            ) -> Iterator[Writing]:
    """Write the output folder ``folder`` of ``kind`` under penndyn's rules (see the
    module docstring): one writer at a time, a folder penndyn did not write refused
    (``FolderError``), finished work replaced only with ``force`` (else ``exists`` is
    raised: a message for a ``FolderError``, or an exception), and only after the block
    succeeded.

    Not ``resumable`` (a job that starts over): the work is built beside ``folder`` and,
    when the block succeeds, its manifest written (every file synced first) and it is
    renamed in (an empty folder is filled instead, so it stays the user's); a failure
    removes it and leaves ``folder`` as it was.

    ``resumable`` (a job that checkpoints): a new folder, or penndyn's stopped work in it,
    is written in place and kept on failure, for a later ``resume``; finished work that
    ``force`` replaces is built beside and kept there on failure too. ``resume``: continue
    what is there, in place or in that stopped replacement, finished or not (the caller
    checks that there is something to continue). The block writes the manifests itself (set
    ``Writing.manifest`` False) or leaves the final one to this."""
    folder = Path(folder)
    with lock(folder):
        owner = ownership(folder, kind, compare=not resume)
        staging = staging_path(folder)
        path, resumed = folder, False
        if resume and resumable:
            if staging.is_dir() and not _finished(staging):
                ownership(staging, kind)  # a stopped replacement: continued where it is
                path = staging
            resumed = owner == "ours" or path == staging
        elif owner == "ours" and _finished(folder):
            if not force:
                raise exists if isinstance(exists, Exception) else FolderError(
                    exists or f"{folder} already holds a penndyn {kind}; use --force to "
                    "replace it (after the new one is done) or another --out")
            path = staging
        elif (owner == "ours" and force) or not resumable:
            path = staging  # penndyn's stopped work replaced, or a job that starts over
        if path == staging and not resumed:
            if staging.exists():  # a replacement that was stopped: penndyn's, started over
                ownership(staging, kind)
                shutil.rmtree(staging)
            staging.mkdir(parents=True)
            write_manifest(staging, kind, status="running")
        session = Writing(folder, path, kind, resumed=resumed)
        try:
            yield session
        except BaseException:
            if path == staging and not resumable:  # nothing half-written is left
                shutil.rmtree(staging, ignore_errors=True)
            raise
        if session.manifest:
            _fsync_tree(path)
            write_manifest(path, kind, session.settings)
        if path == staging:
            if folder.is_dir() and not any(folder.iterdir()):  # the user's empty folder
                for item in staging.iterdir():
                    os.replace(item, folder / item.name)
                staging.rmdir()
            else:
                swap_in(staging, folder)


def recover(folder: Path, kind: str, whole: bool) -> None:
    """After a kill, what ``writing`` or ``swap_in`` left of a replacement of ``folder``:
    a staged copy that ``whole`` says is complete is renamed in where the cut came
    between the renames (``folder`` gone), else dropped; an old folder left by a swap
    (empty, or penndyn's of ``kind``) is removed. Anything else is left alone. For a
    ``folder`` inside an output folder penndyn owns and holds the lock of (the search's
    ``best/``): there its hidden staging name is penndyn's alone."""
    folder = _absolute(folder)
    staging = staging_path(folder)
    if staging.exists():
        if not folder.exists() and whole:
            os.replace(staging, folder)
        elif (read_manifest(staging) or {}).get("kind") in (kind, None):
            shutil.rmtree(staging)  # a copy cut short may not have its manifest yet
    for old in folder.parent.glob(f".{folder.name}.old-*"):  # swap_in's names
        manifest = read_manifest(old) if old.is_dir() else None
        if old.is_dir() and (not any(old.iterdir()) or (manifest or {}).get("kind") == kind):
            shutil.rmtree(old)
