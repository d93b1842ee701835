"""``facejax transducer``: train the learned baseline (and generate its data).

  facejax transducer train --config FILE --out DIR [--set KEY=VALUE ...] [--force]
  facejax transducer generate --config FILE --out DATA.npz [--samples N] [--set KEY=VALUE ...]

The ``[transducer]`` section of the config holds the keys (network, optimiser, sampler,
samples, pose range, noise; ``dataset`` trains on an existing file); ``face``, ``tissue``,
``muscles`` and ``camera`` give the observer. An interrupted generation resumes when the same
command runs again. The folder layout: :mod:`facejax.transducer.pipeline`. Importing this
module also registers the ``train`` and ``compare`` kinds of ``facejax run``.
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console

from facejax.app.args import out_path, positive_integer
from facejax.app.outputs import check_out, check_out_file, results_folder
from facejax.app.progress import progress
from facejax.config import load_config, parse_override
from facejax.transducer.data import save_dataset
from facejax.transducer.pipeline import build_observer, generate, generator_of, train_into


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "transducer", help="the learned baseline: train an MLP from features to controls",
        description="Train the neural-network transducer (features -> muscle controls) on "
                    "data the simulator generates.")
    sub = p.add_subparsers(dest="transducer_command", metavar="SUBCOMMAND")
    sub.required = True

    def common(q):
        q.add_argument("--config", metavar="FILE", required=True,
                       help="a facejax config (.toml/.yaml/.json); its [transducer] section")
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a key, e.g. --set transducer.samples=2000 (repeatable)")

    t = sub.add_parser("train", help="generate data (or read transducer.dataset) and train",
                       description="Generate training data from the simulator (or read "
                                   "transducer.dataset), train the MLP with Adam and early "
                                   "stopping, and write a transducer folder.")
    common(t)
    t.add_argument("--out", type=out_path, metavar="DIR", required=True,
                   help="the transducer folder to write")
    t.add_argument("--force", action="store_true",
                   help="replace --out even if it is not a facejax results folder")
    t.set_defaults(handler=cmd_train)

    g = sub.add_parser("generate", help="generate a training dataset (.npz + .json)",
                       description="Sample controls and head poses and compute their 2D "
                                   "features through the simulator; write DATA.npz and "
                                   "DATA.json. Interrupted, it resumes when run again.")
    common(g)
    g.add_argument("--out", type=out_path, metavar="DATA.npz", required=True,
                   help="the dataset file")
    g.add_argument("--samples", type=positive_integer("--samples"), default=None,
                   help="samples to generate (default transducer.samples)")
    g.set_defaults(handler=cmd_generate)


def _config(args):
    overrides = dict(parse_override(text) for text in args.set)
    return load_config(args.config, overrides, overrides_source=f"{args.config} --set")


def cmd_train(args) -> int:
    cfg = _config(args)
    out = Path(args.out)
    force = args.force or cfg.output.force
    check_out(out, "transducer train", force)
    console = Console(stderr=True)
    with progress(console) as prog, results_folder(out, "transducer train", force) as tmp:
        m = train_into(tmp, cfg, prog, str(args.config))
    console.print(f"validation RMSE (muscle activations): {m['val_rmse_muscles']:.4f}; best "
                  f"epoch {m['best_epoch']} of {m['epochs_run']}; "
                  f"{sum(m['timings_s'].values()):.0f} s")
    print(f"transducer: {out}")
    return 0


def cmd_generate(args) -> int:
    cfg = _config(args)
    out = Path(args.out)
    check_out_file(out, ".npz")
    changes = {} if args.samples is None else {"samples": args.samples}
    console = Console(stderr=True)
    with progress(console) as prog:
        _, obs = build_observer(cfg, prog)
        ds = generate(obs, generator_of(cfg, **changes), prog)
    save_dataset(out, ds)
    c = ds.meta["counts"]
    console.print(f"{c['samples']} samples ({c['equilibria']} equilibria x {c['views']} views), "
                  f"{c['unconverged']} unconverged, {c['nonfinite']} non-finite; "
                  f"{ds.meta['seconds']:.0f} s")
    print(f"dataset: {out}")
    return 0
