"""The ``facejax`` command. The only module that sets global jax configuration.

Each command group lives in its own module and registers itself with ``register(subparsers)``;
its handler takes the parsed ``argparse.Namespace`` and returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# Command modules, each exposing register(subparsers); imported when the parser is built, so
# importing facejax.app.cli stays cheap.
COMMAND_MODULES = (
    "facejax.app.commands.face",
    "facejax.app.commands.simulate",
    "facejax.app.commands.synth",
    "facejax.app.commands.neck",
    "facejax.app.commands.track",
    "facejax.app.commands.fit",
    "facejax.app.commands.transducer",
    "facejax.app.commands.config",
    "facejax.app.commands.run",
)


def _configure_jax() -> None:
    from facejax.xla_flags import set_xla_cpu_flags

    set_xla_cpu_flags()
    import warnings

    warnings.filterwarnings("ignore", message=".*JAXopt.*")
    warnings.filterwarnings("ignore", message=".*jaxopt.*")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="facejax",
        description="Differentiable biomechanical face and neck simulator (JAX).",
    )
    from facejax import __version__

    parser.add_argument("--version", action="version", version=f"facejax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    _configure_jax()
    from facejax.errors import FacejaxError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except FacejaxError as err:
        print(f"facejax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"facejax {args.command}: interrupted", file=sys.stderr)
        return 130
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
    import tempfile
    import traceback

    fd, path = tempfile.mkstemp(prefix=f"facejax-{command}-", suffix=".traceback.txt")
    with os.fdopen(fd, "w") as fh:
        fh.write(f"facejax {' '.join(sys.argv[1:])}\n\n{traceback.format_exc()}")
    return path


if __name__ == "__main__":
    sys.exit(main())
