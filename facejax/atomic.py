"""Atomic output: a file or folder appears complete or not at all."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only on success.

    Works for files and folders. The temporary keeps the final suffix so that writers that
    choose a format by extension (trimesh, OpenCV, matplotlib) still do the right thing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.stem}.{secrets.token_hex(4)}.part{path.suffix}"
    try:
        yield tmp
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def load_or_build(path: str | os.PathLike, load: Callable, build: Callable, save: Callable):
    """A cached artifact: ``load(path)``, or, where that gives None (missing or damaged),
    ``build()`` written by ``save(obj, file)`` atomically. Builds happen under an exclusive
    lock beside ``path``, so processes that ask for the same artifact together (parallel runs,
    test workers) build it once: the others wait and load its file."""
    path = Path(path)
    obj = load(path)
    if obj is not None:
        return obj
    path.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(path.with_name(path.name + ".lock")):
        obj = load(path)
        if obj is None:
            obj = build()
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as fh:
                    save(obj, fh)
    return obj


@contextlib.contextmanager
def _exclusive(lock_path: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``lock_path`` (POSIX ``flock``; none on platforms
    without it, where concurrent builds each write the same file atomically)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    with open(lock_path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
