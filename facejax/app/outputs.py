"""Where results go: the one policy for every command's ``--out``, and the writing helpers.

A results folder (:func:`results_folder`) is built under a temporary name beside ``--out`` and
takes its place only when every file is written; an old folder there is moved aside and removed
only after that. ``.facejax.json`` inside names the command that wrote it. Before any work,
:func:`check_out` refuses (one line, exit 2) an ``--out`` that is:

- the current folder, one of its ancestors, the home folder or a filesystem root;
- a file, or below a file;
- an existing folder that is not empty and not a results folder of the same command (unless
  ``--force``: then it is replaced, but never one of the folders above);
- in a folder that cannot be written;
- below a folder that does not exist outside the current folder's tree: facejax creates
  missing parent folders only inside the current folder (``results/demo`` makes ``results/``),
  so a mistyped absolute path never plants folders elsewhere.

Single-file outputs (``neck export-mjcf --out x.xml``, ``transducer generate --out x.npz``) go
through :func:`check_out_file`: the same rules for the file's folder, and never a folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import equinox
import jax
import jaxlib
import numpy as np

from facejax import __version__
from facejax.atomic import atomic_folder, write_json
from facejax.errors import FacejaxError

MARKER = ".facejax.json"


def _commands_of(folder: Path) -> set[str] | None:
    """The command(s) that wrote a results folder, or None when it is not one."""
    try:
        return {json.loads((folder / MARKER).read_text())["command"]}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    try:  # folders written before the marker: their config.json says what wrote them
        data = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    if isinstance(data.get("command"), str):
        return {data["command"].removeprefix("facejax ")}
    if isinstance(data.get("experiment"), dict):  # facejax run (or a transducer folder)
        return {"run", "transducer train"}
    return None


def _protected(out: Path) -> str | None:
    """Why ``out`` may never be replaced (None when it may)."""
    p = out.resolve()
    cwd = Path.cwd().resolve()
    if p == cwd:
        return "is the current folder"
    if p in cwd.parents:
        return "is an ancestor of the current folder"
    if p == Path.home().resolve():
        return "is your home folder"
    if p.parent == p:
        return "is a filesystem root"
    return None


def _check_parent(opt: str, out: Path) -> None:
    """The folder ``out`` goes into exists and is writable, or may be created."""
    for anc in out.absolute().parents:
        if anc.exists():
            if not anc.is_dir():
                raise FacejaxError(f"{opt} {out}: {anc} is a file, not a folder; choose "
                                   "another path")
            if not os.access(anc, os.W_OK | os.X_OK):
                raise FacejaxError(f"{opt} {out}: cannot write in {anc} (permission denied); "
                                   "choose another path")
            missing = out.absolute().parent
            if missing != anc and not missing.resolve().is_relative_to(Path.cwd().resolve()):
                raise FacejaxError(f"{opt} {out}: its folder {missing} does not exist (facejax "
                                   "creates missing folders only inside the current folder); "
                                   "create it first")
            return


def check_out(out: Path, command: str, force: bool = False, opt: str = "--out") -> None:
    """Refuse a results-folder path that breaks the policy of this module (a one-line
    :class:`FacejaxError`); ``command`` is the command that will write it (``"simulate"``,
    ``"neck simulate"``, ...)."""
    out = Path(out)
    if str(out).strip() == "":
        raise FacejaxError(f"{opt}: expected a folder path, got an empty one")
    why = _protected(out)
    if why:
        raise FacejaxError(f"{opt} {out} {why}; results go into a folder of their own (e.g. "
                           f"{opt} results/{command.split()[-1]})")
    _check_parent(opt, out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise FacejaxError(f"{opt} {out} exists and is not a folder; choose another path")
    if not out.exists():
        return
    if not os.access(out, os.W_OK | os.X_OK):
        raise FacejaxError(f"{opt} {out}: cannot write there (permission denied)")
    if force or not any(out.iterdir()):
        return
    made_by = _commands_of(out)
    if made_by is None:
        raise FacejaxError(f"{opt} {out} is a non-empty folder that is not a facejax results "
                           "folder; choose another path or pass --force to replace it")
    if command not in made_by:
        raise FacejaxError(f"{opt} {out} holds the results of `facejax {sorted(made_by)[0]}`, "
                           f"not of `facejax {command}`; choose another path or pass --force "
                           "to replace it")


def check_out_file(out: Path, suffix: str | None = None, opt: str = "--out") -> None:
    """Refuse a single-file output path that is a folder, below a file, in a folder that
    cannot be written or would be created outside the current folder's tree, or (with
    ``suffix``) has another suffix."""
    out = Path(out)
    if str(out).strip() == "" or out.name in ("", ".", ".."):
        raise FacejaxError(f"{opt} {str(out)!r}: expected a file name")
    if out.is_dir():
        raise FacejaxError(f"{opt} {out} is a folder; expected a file name")
    if suffix is not None and out.suffix.lower() != suffix:
        raise FacejaxError(f"{opt} {out}: expected a {suffix} file name")
    _check_parent(opt, out)
    if out.exists() and not os.access(out, os.W_OK):
        raise FacejaxError(f"{opt} {out}: cannot overwrite it (permission denied)")


@contextlib.contextmanager
def results_folder(out: Path, command: str, force: bool = False) -> Iterator[Path]:
    """Build a results folder for ``command``: check ``out`` (:func:`check_out`), yield a
    temporary folder beside it to write into, then put it in place (:func:`atomic_folder`:
    an old folder is removed only once the new one is complete). On an error or interrupt the
    temporary is removed and ``out`` is left as it was."""
    check_out(out, command, force)
    with atomic_folder(out) as tmp:
        yield tmp
        write_json(tmp / MARKER, {"command": command, "facejax": __version__})


# ----------------------------------------------------------------------------- writing


def versions() -> dict:
    """Package versions and the jax backend, for config.json files."""
    return {"facejax": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "equinox": equinox.__version__, "numpy": np.__version__,
            "python": platform.python_version(), "backend": jax.default_backend(),
            "device": str(jax.devices()[0].device_kind)}


def compiled(fn, *args):
    """``(callable, compile seconds)``: ahead-of-time compile of a jitted ``fn`` for ``args``."""
    t = time.perf_counter()
    try:
        c = fn.lower(*args).compile()
    except Exception:  # not AOT-compilable here: compile on the first call instead
        return fn, None
    return c, time.perf_counter() - t


def scale(img, factor: float):
    """``img`` resized by ``factor`` (area interpolation)."""
    h, w = img.shape[:2]
    return cv2.resize(img, (int(w * factor), int(h * factor)), interpolation=cv2.INTER_AREA)


def write_png(path: Path, rgb) -> None:
    """Write an RGB uint8 image as PNG."""
    if not cv2.imwrite(str(path), rgb[:, :, ::-1]):
        raise FacejaxError(f"cannot write {path}")


def write_table(path: Path, header: list[str], times, rows, frames=None) -> None:
    """``frame,time,<header>`` CSV: one row per frame (numbered ``frames``, default 0, 1, ...)."""
    frames = range(len(rows)) if frames is None else frames
    with open(path, "w") as fh:
        fh.write("frame,time," + ",".join(header) + "\n")
        for k, t, r in zip(frames, times, rows, strict=True):
            fh.write(f"{k},{t:.6f}," + ",".join(f"{x:.6g}" for x in r) + "\n")
