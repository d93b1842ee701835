"""Transducer vs gradient vs hybrid fitting, in and out of the training distribution (issue 6).

    python experiments/compare_transducer.py --out DIR
        [--config configs/transducer_vs_gradient.toml] [--transducer DIR] [--frames N]
        [--samples N] [--conditions a,b,...] [--force]

Trains the config's transducer (``[transducer]``; or uses ``--transducer`` / ``fit.transducer``,
a trained folder), then on each condition — in_distribution, unseen_au_pairs, other_face,
wide_pose, more_noise (:mod:`facejax.transducer.compare`) — scores the transducer, the gradient
fit (``[fit]``, :func:`facejax.fit.frame.fit_frames`) and the hybrid (the transducer's
prediction as the fit's initial guess) on ``compare.frames`` synthetic clip frames with ground
truth, and the transducer alone on ``compare.samples`` more (the flags override the config's
``[compare]``). Writes into ``--out`` (atomically):
``comparison.csv``, ``comparison.md`` (the table and who wins where), ``comparison.png``,
``summary.json``, the transducer (``transducer/``, when trained here) and ``config.toml``.
The same runs as ``facejax run configs/transducer_vs_gradient.toml`` (kind ``compare``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from facejax.xla_flags import set_xla_cpu_flags

set_xla_cpu_flags()  # before jax is imported

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "transducer_vs_gradient.toml"


def main(argv=None) -> int:
    import warnings

    warnings.filterwarnings("ignore", message=".*[Jj][Aa][Xx]opt.*")
    from rich.progress import Progress

    from facejax.atomic import atomic_folder, write_json, write_text
    from facejax.config import apply_overrides, config_to_dict, dump_toml, load_config
    from facejax.errors import FacejaxError
    from facejax.transducer.compare import compare_into

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--config", default=str(DEFAULT_CONFIG), metavar="FILE")
    ap.add_argument("--transducer", metavar="DIR", help="a trained transducer folder")
    ap.add_argument("--frames", type=int, help="fitted frames per condition (default: the "
                                                "config's compare.frames)")
    ap.add_argument("--samples", type=int, help="extra transducer-only frames per condition "
                                                "(default: compare.samples)")
    ap.add_argument("--conditions", help="comma-separated conditions (default: "
                                         "compare.conditions)")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        if args.transducer:
            cfg = apply_overrides(cfg, {"fit.transducer": args.transducer}, "--transducer")
        flags = {"compare.frames": args.frames, "compare.samples": args.samples,
                 "compare.conditions": None if args.conditions is None else
                 [c for c in args.conditions.split(",") if c]}
        cfg = apply_overrides(cfg, {k: v for k, v in flags.items() if v is not None},
                              "compare_transducer.py flags")
        out = Path(args.out)
        if out.exists() and any(out.iterdir()) and not args.force:
            raise FacejaxError(f"--out {out} is not empty; choose another folder or pass "
                               "--force to replace it")
        with Progress() as prog, atomic_folder(out) as tmp:
            m = compare_into(tmp, cfg, prog)
            write_text(tmp / "config.toml", dump_toml(cfg))
            write_json(tmp / "config.json", config_to_dict(cfg))
    except FacejaxError as err:
        print(f"compare_transducer: error: {err}", file=sys.stderr)
        return 2
    print((out / "comparison.md").read_text())
    print(f"ratio transducer/gradient RMSE: in {m.get('rmse_ratio_in_distribution')}, "
          f"out {m.get('rmse_ratio_out_of_distribution')}; results: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
