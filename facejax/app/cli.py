"""The ``facejax`` command. The only module that sets global jax configuration.

Each command lives in its own module under :mod:`facejax.app.commands` and registers itself with
``register(subparsers)``; its handler takes the parsed ``argparse.Namespace`` and returns an
exit code. Only the module of the command being run is imported (``facejax --help`` imports
none), so a command's checks run seconds after it starts.

Errors: a :class:`~facejax.errors.FacejaxError` is one line and exit 2; argparse's errors too;
an unexpected exception is one line and exit 1 with its traceback saved to a file. SIGINT and
SIGTERM stop the command cleanly (its temporary results folder removed) with exit 130 / 143.
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import sys
import tempfile
import threading
import traceback
import warnings

from facejax import __version__
from facejax.app.args import Parser
from facejax.atomic import remove_live
from facejax.errors import FacejaxError
from facejax.xla_flags import set_xla_cpu_flags

# name -> (module, one-line help), in the order `facejax --help` lists them.
COMMANDS = {
    "info": ("face", "build a face model and print its figures"),
    "demo": ("face", "gravity sag and the six basic expressions, written to a results folder"),
    "simulate": ("simulate", "simulate an expression or a timeline and render it"),
    "expressions": ("simulate", "list the expression presets, action units and control names"),
    "synth": ("synth", "render a synthetic face clip with its ground truth"),
    "neck": ("neck", "the biomechanical neck (C1–C7, skull, 72 muscles)"),
    "track": ("track", "track face feature points and head pose through a video"),
    "fit": ("fit", "recover muscle activations from a video or tracked features"),
    "transducer": ("transducer", "the learned baseline: train an MLP from features to controls"),
    "config": ("config", "show the resolved configuration or validate config files"),
    "run": ("run", "run the experiment of a config file (and its sweep) into a results folder"),
}


class Interrupted(BaseException):
    """SIGINT or SIGTERM: unwinds the command (its ``finally`` blocks and context managers
    remove temporaries) and exits with 128 + the signal number."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _configure_jax() -> None:
    set_xla_cpu_flags()
    warnings.filterwarnings("ignore", message=".*JAXopt.*")
    warnings.filterwarnings("ignore", message=".*jaxopt.*")


def _command_of(argv: list[str]) -> str | None:
    """The command named in ``argv`` (the first word that is one), if any."""
    return next((a for a in argv if a in COMMANDS), None)


def build_parser(argv: list[str] | None = None) -> Parser:
    """The ``facejax`` parser: every command listed, the one named in ``argv`` (all of them
    when ``argv`` is None) registered with its options."""
    parser = Parser(prog="facejax",
                    description="Differentiable biomechanical face and neck simulator (JAX).")
    parser.add_argument("--version", action="version", version=f"facejax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    chosen = None if argv is None else _command_of(argv)
    wanted = [m for m, _ in COMMANDS.values()] if argv is None else (
        [COMMANDS[chosen][0]] if chosen else [])
    for module in dict.fromkeys(wanted):
        # Imported here, not at the top: only the command being run pays for its modules (jax,
        # OpenCV, the simulator).
        importlib.import_module(f"facejax.app.commands.{module}").register(sub)
    for name, (_, help_text) in COMMANDS.items():
        if name not in sub.choices:  # not the command being run: listed by name only
            sub.add_parser(name, help=help_text, add_help=False)
    # Subparsers registered by a module list themselves in its order: restore the table's.
    sub._choices_actions.sort(key=lambda a: list(COMMANDS).index(a.dest))
    return parser


def _raise_interrupted(signum, _frame) -> None:
    raise Interrupted(signum)


def _exit_now(code: int) -> None:
    """Exit without the interpreter's teardown: after an interrupt, jax's runtime threads may
    still be inside a computation, and tearing it down under them crashes (SIGSEGV)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def main(argv: list[str] | None = None, exit_on_interrupt: bool = False) -> int:
    """Run ``facejax ARGV``; the exit code. ``exit_on_interrupt`` (the console script): the
    command runs in a worker thread, and SIGINT or SIGTERM remove its temporaries and exit the
    process at once with 128 + the signal number, even while the worker is inside a long
    compiled computation (a Python signal handler runs only between bytecodes); otherwise the
    signal unwinds the command where it is and 128 + the signal number is returned."""
    _configure_jax()
    argv = sys.argv[1:] if argv is None else list(argv)
    logging.basicConfig(format="facejax: %(message)s", level=logging.WARNING)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not hasattr(args, "handler"):  # a stub: the command's module was not registered
        parser = build_parser(None)
        args = parser.parse_args(argv)
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, _raise_interrupted)
    try:
        if exit_on_interrupt:
            return _run_in_worker(args)
        return _run(args)
    except (Interrupted, KeyboardInterrupt) as err:
        signum = err.signum if isinstance(err, Interrupted) else signal.SIGINT
        print(f"facejax {args.command}: interrupted", file=sys.stderr)
        if exit_on_interrupt:
            remove_live()
            _exit_now(128 + int(signum))
        return 128 + int(signum)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run_in_worker(args) -> int:
    """:func:`_run` in a daemon thread; the main thread waits, ready for signals."""
    result = {}

    def work():
        try:
            result["code"] = _run(args)
        except BaseException as err:  # handed to the main thread
            result["error"] = err

    worker = threading.Thread(target=work, name="facejax-command", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.2)
    if "error" in result:
        raise result["error"]
    return result["code"]


def _run(args) -> int:
    """The command's handler with its errors turned into one line and an exit code."""
    try:
        return int(args.handler(args) or 0)
    except FacejaxError as err:
        print(f"facejax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and closed early: not an error
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (silence the flush at exit)
        return 0
    except Exception as err:  # a bug, or the machine (memory): one line, the traceback kept
        if os.environ.get("FACEJAX_DEBUG"):
            raise
        path = _save_traceback(args.command)
        print(f"facejax {args.command}: internal error: {type(err).__name__}: "
              f"{str(err).splitlines()[0] if str(err) else ''} (the traceback is in {path}; "
              "FACEJAX_DEBUG=1 shows it here)", file=sys.stderr)
        return 1


def _save_traceback(command: str) -> str:
    """Write the current exception's traceback to a new file in the temp folder; its path."""
    fd, path = tempfile.mkstemp(prefix=f"facejax-{command}-", suffix=".traceback.txt")
    with os.fdopen(fd, "w") as fh:
        fh.write(f"facejax {' '.join(sys.argv[1:])}\n\n{traceback.format_exc()}")
    return path


def entry() -> None:
    """The ``facejax`` console script."""
    sys.exit(main(exit_on_interrupt=True))


if __name__ == "__main__":
    entry()
