"""Helpers every results-writing command shares: output-folder policy, progress, timing."""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from facejax.errors import FacejaxError


def check_out(out: Path, force: bool) -> None:
    if not out.exists() and not out.is_symlink():
        return
    if out.is_symlink() or not out.is_dir():
        raise FacejaxError(f"--out {out} exists and is not a folder; choose another path")
    if force or not any(out.iterdir()):
        return
    cfg = out / "config.json"
    try:
        data = json.loads(cfg.read_text())
        # a command's config.json names it; `facejax run` writes the resolved config itself
        ok = isinstance(data.get("command"), str) or isinstance(data.get("experiment"), dict)
    except (OSError, ValueError, AttributeError):
        ok = False
    if not ok:
        raise FacejaxError(
            f"--out {out} is a non-empty folder that is not a facejax results folder; choose "
            "another path or pass --force to replace it")


# ----------------------------------------------------------------------------- argparse types


def number_arg(name):
    """An argparse type for a finite float (range checks come later, as one-line errors)."""
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number, got {text!r}")
        return value
    return parse


def positive_number(name):
    """An argparse type for a finite float > 0."""
    base = number_arg(name)

    def parse(text):
        value = base(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be positive, got {text!r}")
        return value
    return parse


def integer_arg(name):
    """An argparse type for an integer (range checks come later, as one-line errors)."""
    def parse(text):
        try:
            return int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
    return parse


def positive_integer(name):
    """An argparse type for an integer > 0."""
    base = integer_arg(name)

    def parse(text):
        value = base(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {text!r}")
        return value
    return parse


# ----------------------------------------------------------------------------- results


def versions() -> dict:
    import platform

    import equinox
    import jax
    import jaxlib
    import numpy as np

    from facejax import __version__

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


def diverged(err: Exception) -> FacejaxError:
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    if "diverged" in str(err):
        return FacejaxError("simulation diverged (non-finite positions); try a higher --fps")
    return FacejaxError(f"simulation failed: {first}")


def rollout_integrator(prog, model, kind: str, make, label: str = ""):
    """``make(on_progress)``: the rollout's ``(integrator, substeps)``, with a task on the
    progress display ``prog`` while the ``reduced`` integrator's basis and control stiffness
    are built (they tick only when not cached)."""
    if kind != "reduced":
        return make(None)
    from facejax.face.reduced_dynamics import build_steps

    total = build_steps(model)
    task = prog.add_task(f"{label}reduced basis and stiffness (cached after the first run)",
                         total=total)
    integrator = make(lambda: prog.advance(task))
    prog.update(task, completed=total)
    return integrator


def progress(console):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(SpinnerColumn(finished_text="[green]✓"), TextColumn("{task.description}"),
                    BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(),
                    console=console, transient=False)


class NullProgress:
    """The part of rich's ``Progress`` that kinds use, doing nothing (library calls, tests)."""

    def add_task(self, description: str, total: float | None = None, **_) -> int:
        return 0

    def advance(self, task: int, advance: float = 1) -> None:
        pass

    def update(self, task: int, **_) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def scale(img, factor: float):
    import cv2

    h, w = img.shape[:2]
    return cv2.resize(img, (int(w * factor), int(h * factor)), interpolation=cv2.INTER_AREA)


def write_png(path: Path, rgb) -> None:
    import cv2

    if not cv2.imwrite(str(path), rgb[:, :, ::-1]):
        raise FacejaxError(f"cannot write {path}")
