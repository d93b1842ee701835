"""Expression benchmark: a muscle-driven smile in real time, and the renderer's frame rate.

    python experiments/bench/bench_expressions.py [--json PATH] [--level N] [--seconds S]

- ``realtime_factor``: simulated seconds per wall second for ``--seconds`` (1 s) of a smile
  (neutral → happiness over 0.4 s, held) at 30 fps with implicit Euler at the frame step, on the
  generic face at ``--level`` (default level), after compilation.
- ``realtime_factor_reduced`` (``_reduced2``): the same smile with the reduced-subspace
  implicit Euler (``integrator = "reduced"``, 1 and 2 Newton iterations per step), every frame
  of a second run timed, its basis and control stiffness loaded from the cache (built first
  when missing, not timed), and
  ``reduced_skin_error_max_mm`` / ``_mean_mm``: its skin's distance from the full implicit
  rollout over every frame, against the smile's ``smile_skin_disp_max_mm``.
- ``realtime_factor_explicit``: the same smile with explicit Euler at the stable step, over
  ``--explicit-frames`` frames (after the first, which compiles; the rate extrapolates).
- ``render_fps``: textured face with eyes and mouth at 512×512 (``FaceRenderer``, one sample per
  pixel), and ``render_fps_supersampled`` (2×2 supersampling, the videos' anti-aliased
  default) measured in the same run, with their ratio.
Targets on this 2-core CPU: real-time factor ≥ 1 and render ≥ 30 fps.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from facejax.xla_flags import set_xla_cpu_flags

set_xla_cpu_flags()

import numpy as np  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--level", type=int, default=None)
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--explicit-frames", type=int, default=3)
    args = ap.parse_args(argv)


    from facejax.face.expressions import expression_timeline
    from facejax.face.model import build_face_model
    from facejax.face.simulation import make_integrator, neutral_state, rollout_timeline
    from facejax.mesh.generic import DEFAULT_LEVEL, generic_face
    from facejax.render.scene import FaceRenderer

    level = DEFAULT_LEVEL if args.level is None else args.level
    face = generic_face(level)
    model = build_face_model(face)
    neutral = neutral_state(model)
    fps = 30.0
    tl = expression_timeline("happiness", 1.0, args.seconds)
    res = {"level": level, "surface_vertices": face.nvert, "fps": fps, "seconds": args.seconds}

    # Time every chunk of frames; the first one includes compilation and is left out.
    stamps = []
    clip = rollout_timeline(model, tl, fps, args.seconds, start=neutral,
                            on_chunk=lambda n: stamps.append((time.perf_counter(), n)))
    frames = sum(n for _, n in stamps[1:])
    wall = stamps[-1][0] - stamps[0][0]
    res["implicit_wall_s_per_frame"] = wall / frames
    res["realtime_factor"] = (frames / fps) / wall
    res["smile_corner_lift_mm"] = float(
        1e3 * (clip.skin[-1, face.landmarks["cheilion_l"], 1]
               - clip.skin[0, face.landmarks["cheilion_l"], 1]))

    disp = np.linalg.norm(clip.skin - clip.skin[0], axis=-1).max()
    res["smile_skin_disp_max_mm"] = float(1e3 * disp)
    t = time.perf_counter()
    reduced, _ = make_integrator(model, "reduced", fps)  # basis, stiffness: cached after one run
    res["reduced_setup_s"] = time.perf_counter() - t
    for iters, suffix in ((1, ""), (2, "2")):
        integ = (dataclasses.replace(reduced, iterations=iters), 1)
        rollout_timeline(model, tl, fps, args.seconds, integ, start=neutral)  # compiles
        # Every frame timed (the onset costs more Newton work than the hold), chunks included.
        t = time.perf_counter()
        red = rollout_timeline(model, tl, fps, args.seconds, integ, start=neutral)
        res[f"realtime_factor_reduced{suffix}"] = args.seconds / (time.perf_counter() - t)
        err = np.linalg.norm(red.skin - clip.skin, axis=-1)
        res[f"reduced{suffix}_skin_error_max_mm"] = float(1e3 * err.max())
        res[f"reduced{suffix}_skin_error_mean_mm"] = float(1e3 * err.mean())

    exp_s = args.explicit_frames / fps
    stamps = []
    rollout_timeline(model, tl, fps, exp_s, "explicit", start=neutral,
                     on_chunk=lambda n: stamps.append((time.perf_counter(), n)))
    frames = sum(n for _, n in stamps[1:])
    res["explicit_frames_timed"] = frames
    res["realtime_factor_explicit"] = (frames / fps) / (stamps[-1][0] - stamps[0][0])
    for key, ss in (("render_fps", 1), ("render_fps_supersampled", 2)):
        r = FaceRenderer(face, 512, 512, supersample=ss)
        r.render(clip.skin[0])
        t = time.perf_counter()
        n = 10
        for k in range(n):
            r.render(clip.skin[k % len(clip.skin)])
        res[key] = n / (time.perf_counter() - t)
    res["targets"] = {"realtime_factor": 1.0, "realtime_factor_reduced": 1.0,
                      "render_fps": 30.0}
    res["render_ratio_vs_supersampled"] = res["render_fps"] / res["render_fps_supersampled"]

    width = max(len(k) for k in res)
    for k, v in res.items():
        print(f"{k:<{width}}  {v:.4g}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    if args.json:
        from facejax.atomic import write_json

        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
