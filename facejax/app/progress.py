"""Progress for long commands: rich bars on a terminal, plain lines everywhere else.

Library functions take any object with ``add_task(description, total)``, ``advance(task, n)``
and ``update(task, completed=, total=, description=)`` (rich's ``Progress`` interface); this
module makes one. Without a terminal (a log file, CI, ``nohup``) :class:`LineProgress` prints a
line when each stage starts, one every :data:`INTERVAL_S` seconds while it runs, and one when it
ends, so a long run is never silent.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from facejax.face.reduced_dynamics import build_steps

INTERVAL_S = 10.0


def progress(console: Console | None = None):
    """A progress display: rich bars on ``console`` (default: stderr) when it is a terminal,
    else :class:`LineProgress` lines on stderr."""
    console = console or Console(stderr=True)
    if not console.is_terminal:
        return LineProgress(sys.stderr)  # diagnostics: stdout stays the command's output
    return Progress(SpinnerColumn(finished_text="[green]✓"), TextColumn("{task.description}"),
                    BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(),
                    console=console, transient=False)


def _clock(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}:{s:02d}"


class _Task:
    def __init__(self, description: str, total: float | None):
        self.description, self.total = description, total
        self.completed = 0.0
        self.start = self.last = time.monotonic()
        self.done = False


class LineProgress:
    """rich's ``Progress`` interface as plain lines on ``stream`` (see the module docstring)."""

    def __init__(self, stream: TextIO | None = None, interval: float = INTERVAL_S):
        self.stream = stream or sys.stderr
        self.interval = interval
        self.tasks: list[_Task] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._beat: threading.Thread | None = None

    def _line(self, task: _Task, state: str) -> None:
        elapsed = time.monotonic() - task.start
        count = ""
        if task.total:
            count = f" {task.completed:g}/{task.total:g}"
            if 0 < task.completed < task.total:
                eta = elapsed * (task.total - task.completed) / task.completed
                count += f", about {_clock(eta)} left"
        print(f"[{state}] {task.description}{count} ({_clock(elapsed)})", file=self.stream,
              flush=True)

    def add_task(self, description: str, total: float | None = None, **_) -> int:
        task = _Task(description, total)
        self.tasks.append(task)
        print(f"[start] {description}", file=self.stream, flush=True)
        return len(self.tasks) - 1

    def _tick(self, task: _Task) -> None:
        with self._lock:
            now = time.monotonic()
            if task.total is not None and task.completed >= task.total and not task.done:
                task.done = True
                self._line(task, "done")
            elif not task.done and now - task.last >= self.interval:
                task.last = now
                self._line(task, "running")

    def _heartbeat(self) -> None:
        """A line for every running task every interval, also while no one ticks (a compile,
        a long solve)."""
        while not self._stop.wait(self.interval / 4):
            for task in list(self.tasks):
                if not task.done:
                    self._tick(task)

    def advance(self, task_id: int, advance: float = 1) -> None:
        task = self.tasks[task_id]
        task.completed += advance
        self._tick(task)

    def update(self, task_id: int, completed: float | None = None, total: float | None = None,
               description: str | None = None, **_) -> None:
        task = self.tasks[task_id]
        if total is not None:
            task.total = total
        if completed is not None:
            task.completed = completed
        if description is not None:
            task.description = description
        self._tick(task)

    def __enter__(self):
        self._beat = threading.Thread(target=self._heartbeat, daemon=True)
        self._beat.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        return False


class NullProgress:
    """rich's ``Progress`` interface, doing nothing (library calls, tests)."""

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


def rollout_integrator(prog, model, kind: str, make, label: str = ""):
    """``make(on_progress)``: the rollout's ``(integrator, substeps)``, with a task on the
    progress display ``prog`` while the ``reduced`` integrator's basis and control stiffness
    are built (they tick only when not cached)."""
    if kind != "reduced":
        return make(None)
    total = build_steps(model)
    task = prog.add_task(f"{label}reduced basis and stiffness (cached after the first run)",
                         total=total)
    integrator = make(lambda: prog.advance(task))
    prog.update(task, completed=total)
    return integrator
