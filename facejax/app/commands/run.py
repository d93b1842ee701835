"""``facejax run``: run the experiment a config describes and write its results folder.

  facejax run CONFIG [--out DIR] [--set KEY=VALUE ...] [--force]

CONFIG is a facejax config (TOML, YAML or JSON; :mod:`facejax.config`); ``experiment.command``
picks the kind (simulate, synth, track, fit, train, compare, neck_simulate, neck_fit). ``--set``
overrides keys (``--set video.fps=15``, repeatable). ``--out`` defaults to ``output.dir``, else
``results/<CONFIG name>``. A ``[sweep]`` table runs one sub-folder per point and writes
``summary.csv``; a killed sweep started again resumes. The folder layout:
:mod:`facejax.app.experiments`.
"""

from __future__ import annotations

import json
from pathlib import Path

from rich.console import Console

from facejax.app import experiments as X
from facejax.app.args import out_path
from facejax.app.progress import progress
from facejax.config import load_config, parse_override


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run the experiment of a config file (and its sweep) into a results folder",
        description="Run the experiment kind named by experiment.command in CONFIG and write "
                    "config.toml, config.json, environment.json, metrics.json and the kind's "
                    "files into --out; a [sweep] table runs one sub-folder per point and "
                    "writes summary.csv (a killed sweep resumes where it stopped).")
    p.add_argument("config", metavar="CONFIG", help="a .toml, .yaml/.yml or .json config")
    p.add_argument("--out", type=out_path, metavar="DIR",
                   help="results folder (default: output.dir, else results/<CONFIG name>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a key, e.g. --set video.fps=15 (repeatable; the value is read "
                        "as TOML, 'none' unsets a key)")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it is not a facejax results folder")
    p.set_defaults(handler=cmd_run)


def cmd_run(args) -> int:
    overrides = dict(parse_override(text) for text in args.set)
    cfg = load_config(args.config, overrides, overrides_source=f"{args.config} --set")
    source = str(args.config)
    if cfg.sweep.axes:
        for c in X.sweep_configs(cfg, source):
            X.kind_of(c, source)
    else:
        X.kind_of(cfg, source)
    out = Path(args.out or cfg.output.dir or Path("results") / Path(args.config).stem)
    console = Console(stderr=True)
    with progress(console) as prog:
        result = X.run(cfg, out, force=args.force or cfg.output.force, progress=prog,
                       source=source)
    rows = result["summary"] if cfg.sweep.axes else [result]
    unread = sorted({k for r in rows for k in _unread(r)})
    if unread:
        console.print(f"warning: {source}: {', '.join(unread)} set but not read by the "
                      f"{cfg.experiment.command} kind (no effect; see metrics.json)",
                      style="yellow", markup=False, highlight=False)
    if cfg.sweep.axes:
        console.print(f"{result['points']} points ({result['skipped']} finished before); "
                      f"summary: {out / 'summary.csv'}")
    print(f"results: {out}")
    return 0


def _unread(metrics: dict) -> list[str]:
    """``config_keys_not_read`` of a run's metrics (a sweep row holds it as JSON text)."""
    keys = metrics.get("config_keys_not_read") or []
    return json.loads(keys) if isinstance(keys, str) else keys
