"""``facejax config``: print the resolved configuration, or validate config files.

  facejax config show [FILE] [--json] [--plain] [--set KEY=VALUE ...]
  facejax config validate FILE [FILE ...] [--set KEY=VALUE ...]

``show`` prints the config of FILE (the defaults without one) with ``--set`` overrides applied:
as TOML with each key's doc and unit as a comment (``--plain`` drops the comments), or as JSON.
``validate`` prints ``FILE: ok`` for each good file and the one-line error
(``FILE:section.key: expected X, got Y``) for each bad one, and exits 2 if any was bad.
Neither imports jax.
"""

from __future__ import annotations

import json
import sys

from facejax.config import config_to_dict, dump_toml, load_config, parse_override
from facejax.errors import FacejaxError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "config", help="show the resolved configuration or validate config files",
        description="Every facejax command reads the same typed config (TOML, YAML or JSON): "
                    "see the facejax.config module for the reference.")
    sub = p.add_subparsers(dest="config_command", metavar="SUBCOMMAND")
    sub.required = True
    s = sub.add_parser("show", help="print the resolved config (defaults without FILE)",
                       description="Print the config of FILE, or the defaults, with --set "
                                   "overrides applied: commented TOML, plain TOML or JSON.")
    s.add_argument("file", nargs="?", metavar="FILE", help="a .toml, .yaml/.yml or .json config")
    s.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    s.add_argument("--plain", action="store_true", help="TOML without the comments")
    _add_set(s)
    s.set_defaults(handler=cmd_show)
    v = sub.add_parser("validate", help="check config files (exit 2 if any is bad)",
                       description="Check each FILE: print 'FILE: ok' or its one-line error; "
                                   "exit 2 if any file is bad.")
    v.add_argument("files", nargs="+", metavar="FILE", help="config files to check")
    _add_set(v)
    v.set_defaults(handler=cmd_validate)


def _add_set(parser) -> None:
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key, e.g. --set fit.solver=bfgs (repeatable; the value "
                             "is read as TOML, 'none' unsets a key)")


def _overrides(args) -> dict:
    return dict(parse_override(text) for text in args.set)


def cmd_show(args) -> int:
    cfg = load_config(args.file, _overrides(args), overrides_source="--set")
    if args.json:
        print(json.dumps(config_to_dict(cfg), indent=2))
    else:
        sys.stdout.write(dump_toml(cfg, comments=not args.plain))
    return 0


def cmd_validate(args) -> int:
    overrides = _overrides(args)
    bad = 0
    for path in args.files:
        try:
            load_config(path, overrides, overrides_source=f"{path} --set")
        except FacejaxError as err:
            print(err, file=sys.stderr)
            bad += 1
        else:
            print(f"{path}: ok")
    return 2 if bad else 0
