"""Benchmark the transducer: its time per frame, and its activation RMSE against the gradient
fit's in and out of the training distribution.

    python experiments/bench/bench_transducer.py [--json PATH] [--transducer DIR]
        [--frames N] [--samples N] [--config configs/transducer_vs_gradient.toml]

Runs :func:`facejax.transducer.compare.compare_into` (a temporary folder) on the level-0 face:
in_distribution and the out-of-distribution conditions unseen_au_pairs, other_face, wide_pose
and more_noise, ``--frames`` fitted frames each (gradient = :func:`facejax.fit.frame.
fit_frames` with the config's ``[fit]``), the transducer alone on ``--samples`` more. Without
``--transducer`` it trains the config's small one first (a few minutes). Reports:

- ``transducer_seconds_per_frame_single`` / ``_batched``: one frame alone (median of 5,
  compilation excluded) and a batch of frames;
- ``gradient_seconds_per_frame``, ``hybrid_seconds_per_frame``: the fits' (mean over the
  conditions);
- ``rmse_ratio_in_distribution``, ``rmse_ratio_out_of_distribution``: transducer / gradient
  RMSE of the muscle activations on the same frames (out: geometric mean over the OOD
  conditions; below 1, the transducer is closer to the truth).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

from facejax.xla_flags import set_xla_cpu_flags

set_xla_cpu_flags()  # before jax is imported

ROOT = Path(__file__).resolve().parents[2]


def main(argv=None) -> int:
    import warnings

    warnings.filterwarnings("ignore", message=".*[Jj][Aa][Xx]opt.*")
    import numpy as np

    from facejax.atomic import write_json
    from facejax.config import apply_overrides, load_config
    from facejax.transducer.compare import CompareSettings, compare_into

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results here as JSON")
    ap.add_argument("--transducer", metavar="DIR", help="a trained transducer folder")
    ap.add_argument("--config", default=str(ROOT / "configs" / "transducer_vs_gradient.toml"))
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--samples", type=int, default=48)
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    if args.transducer:
        cfg = apply_overrides(cfg, {"fit.transducer": args.transducer}, "--transducer")
    with tempfile.TemporaryDirectory() as tmp:
        m = compare_into(Path(tmp), cfg, None,
                         CompareSettings(frames=args.frames, samples=args.samples))
        rows = json.loads((Path(tmp) / "summary.json").read_text())["rows"]
    sec = {meth: float(np.mean([r["seconds_per_frame"] for r in rows if r["method"] == meth]))
           for meth in ("gradient", "hybrid")}
    out = {k: m.get(k) for k in ("transducer_seconds_per_frame_single",
                                  "transducer_seconds_per_frame_batched",
                                  "rmse_ratio_in_distribution", "rmse_ratio_out_of_distribution",
                                  "rmse_ratio_transducer_gradient", "winners")}
    out.update({f"{k}_seconds_per_frame": v for k, v in sec.items()})
    out.update(frames=args.frames, samples=args.samples, fit_solver=cfg.fit.solver,
               fit_max_steps=cfg.fit.max_steps, machine=platform.machine(),
               cpus=__import__("os").cpu_count(), rows=rows)
    for k, v in out.items():
        if k != "rows":
            print(f"{k}: {v}")
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
