"""Atomic output: a file or folder appears complete or not at all.

Temporaries are named ``.NAME.<pid>-<hex>.part[.SUFFIX]`` beside their target, so a rerun can
tell a stale one (its process is gone) from one being written now (:func:`remove_stale`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

from facejax.errors import FacejaxError

log = logging.getLogger("facejax")

# The temporaries this process is writing now: what an interrupted command removes before it
# exits (facejax.app.cli), when it cannot unwind the code that is writing them.
LIVE: set[Path] = set()


def _temporary(path: Path, tag: str = "part") -> Path:
    return path.parent / f".{path.stem}.{os.getpid()}-{secrets.token_hex(3)}.{tag}{path.suffix}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale(path: Path) -> None:
    """Remove the temporaries of ``path`` left by processes that no longer run (a killed run)."""
    path = Path(path)
    if not path.parent.is_dir():
        return
    for p in path.parent.glob(f".{path.stem}.*-*.*"):
        pid = p.name[len(path.stem) + 2:].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def remove_live() -> None:
    """Remove every temporary this process is writing (:data:`LIVE`)."""
    for p in list(LIVE):
        _remove(p)
        LIVE.discard(p)


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    elif p.exists() or p.is_symlink():
        p.unlink()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary file path beside ``path``; rename it onto ``path`` only on success.

    The temporary keeps the final suffix so that writers that choose a format by extension
    (trimesh, OpenCV, matplotlib) still do the right thing. A folder at ``path`` is never
    replaced (that is :func:`atomic_folder`'s job): it is an error.
    """
    path = Path(path)
    if path.is_dir():
        raise FacejaxError(f"{path} is a folder; expected a file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    LIVE.add(tmp)
    try:
        yield tmp
        if tmp.is_dir():
            raise FacejaxError(f"{path}: a folder was written where a file was expected")
        os.replace(tmp, path)
    finally:
        _remove(tmp)
        LIVE.discard(tmp)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a new, empty temporary folder beside ``path``; on success it takes ``path``'s
    place. An existing ``path`` is moved aside first and removed only once the new folder is
    in place, so at every moment ``path`` holds a complete folder (the old or the new one).
    On failure or interrupt the temporary is removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    tmp = _temporary(path)
    tmp.mkdir()
    LIVE.add(tmp)
    old = None
    try:
        yield tmp
        if path.exists() or path.is_symlink():
            old = _temporary(path, "old")
            os.replace(path, old)
        os.replace(tmp, path)
    finally:
        _remove(tmp)
        LIVE.discard(tmp)
        if old is not None:
            _remove(old)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def load_or_build(path: str | os.PathLike, load: Callable, build: Callable, save: Callable,
                  what: str = "cached artifact"):
    """A cached artifact: ``load(path)``, or, where that gives None (missing or damaged),
    ``build()`` written by ``save(obj, file)`` atomically. Builds happen under an exclusive
    lock beside ``path``, so processes that ask for the same artifact together (parallel runs,
    test workers) build it once: the others wait (saying so on the ``facejax`` logger, naming
    ``what`` and the building process) and load its file."""
    path = Path(path)
    obj = load(path)
    if obj is not None:
        return obj
    path.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(path.with_name(path.name + ".lock"), what):
        obj = load(path)
        if obj is None:
            obj = build()
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as fh:
                    save(obj, fh)
    return obj


@contextlib.contextmanager
def _exclusive(lock_path: Path, what: str) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``lock_path`` (POSIX ``flock``; none on platforms
    without it, where concurrent builds each write the same file atomically). The holder's
    pid is written into the lock file, so a waiter can say whom it waits for."""
    try:
        import fcntl  # POSIX only
    except ImportError:
        yield
        return
    with open(lock_path, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "?"
            log.warning("waiting for the %s being built by process %s", what, holder)
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            fh.seek(0)
            fh.truncate()
            fh.write(str(os.getpid()))
            fh.flush()
            yield
        finally:
            fh.seek(0)
            fh.truncate()
            fh.flush()
            fcntl.flock(fh, fcntl.LOCK_UN)
