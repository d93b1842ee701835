"""``facejax fit``: muscle activations from video features by gradient optimisation.

``facejax fit INPUT --out DIR [--config FILE] [--mode frame] [--solver NAME] [--level N]
[--method gradient|transducer|hybrid --transducer DIR] [--retarget FACE]`` where INPUT is a
video (tracked first with the default tracker, using the ``camera.json`` beside it when there is
one), a ``facejax track`` results folder, or its ``features.csv``. Writes:

  activations.csv      frame,time,<controls> (the header of `facejax simulate`; gaze is not
                       observable from skin features and is written as 0)
  activations_std.csv  frame,time,<controls>: standard deviations from the Gauss–Newton
                       Hessian of the fit's cost (features and priors), within the bounds
                       (with --mode sequence: of the per-frame fit the sequence starts from)
  aus.csv              frame,time,AU1,...: FACS intensities (non-negative least squares)
  head_pose.csv        frame,rx,ry,rz,tx,ty,tz: the fitted head pose
  summary.json         per-frame residual (px), convergence flag, iterations, time per frame,
                       totals; recovered-vs-true errors when the input is a synth clip
  identifiability.json which controls the features alone cannot pin down or tell apart
  activations.png      activation curves with ±2σ bands (the most active controls)
  residuals.png        reprojection residual and solver iterations per frame
  resynthesis.mp4      input | resynthesized face | input with tracked (red) and fitted (green)
                       points
  retarget.mp4         with --retarget FACE: the recovered controls on another face, a generic
                       level (``--retarget 2``) or an imported mesh (``--retarget head.obj
                       --retarget-landmarks head.landmarks.json [--retarget-units cm]``),
                       frame by frame at static equilibrium (of the muscles' activations
                       after their dynamics, with --mode sequence); retarget_face.png its
                       frame of the largest skin displacement
  tracking/            the tracker's results when INPUT was a video
  config.json          what was run (written last)

A frame whose solve did not converge is flagged in summary.json (``converged``) and
activations.csv keeps it; it is never dropped. The folder is built beside --out and renamed
onto it when complete.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from facejax.app.outputs import check_out, progress, versions
from facejax.errors import FacejaxError

DEFAULT_OUT = "results/fit"
VIDEO_SUFFIXES = (".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v")
FIT_LEVEL = 0  # the fit's default face level: the reduced model of level 0 is the fast path


def register(subparsers) -> None:
    from facejax.config import FIT_SOLVERS as SOLVERS  # the parser must not import jax

    p = subparsers.add_parser(
        "fit", help="recover muscle activations from a video or tracked features",
        description="Fit the face's muscle activations, jaw, eyelids and head pose to 2D "
                    "features by gradient optimisation through the differentiable simulator.")
    p.add_argument("input", metavar="INPUT",
                   help="a video, a `facejax track` folder or its features.csv")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
                   help=f"results folder (default {DEFAULT_OUT})")
    p.add_argument("--config", metavar="FILE", help="a config file (its [fit] section)")
    p.add_argument("--mode", choices=("frame", "sequence"), default=None,
                   help="frame: quasi-static per frame (default); sequence: then the whole "
                        "clip's excitations through the dynamic rollout (activation dynamics "
                        "and tissue lag modelled)")
    p.add_argument("--solver", choices=SOLVERS, default=None,
                   help="optimiser (default: the config's, else box_gauss_newton)")
    p.add_argument("--method", choices=("gradient", "transducer", "hybrid"), default=None,
                   help="gradient (default), transducer (the learned network) or hybrid "
                        "(network prediction refined by gradient)")
    p.add_argument("--transducer", metavar="DIR", help="trained transducer folder")
    p.add_argument("--level", type=int, default=None, metavar="N",
                   help="Loop level of the generic face used in the fit (default: the "
                        "tracker's face, else 0)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="fit only the first N frames")
    p.add_argument("--retarget", default=None, metavar="FACE",
                   help="also resynthesize the recovered controls on another face "
                        "(retarget.mp4): a generic-face level 0-3, or an imported mesh file "
                        "(OBJ, PLY, STL, GLB, glTF, OFF) with --retarget-landmarks")
    p.add_argument("--retarget-landmarks", default=None, metavar="FILE",
                   help="landmark JSON of the --retarget mesh: landmark name or iBUG index -> "
                        "vertex index")
    p.add_argument("--retarget-units", default=None, metavar="UNIT",
                   help="length unit of the --retarget mesh: m, cm or mm (default m)")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it is not a facejax results folder")
    p.set_defaults(handler=cmd_fit)


# ----------------------------------------------------------------------------- library


def settings_from(args):
    from facejax.fit.frame import FitSettings

    s = FitSettings()
    if args.config:
        from facejax.config import load_config

        cfg = load_config(args.config)
        s = FitSettings.from_config(cfg.fit)
    if args.solver:
        s = FitSettings(**{**s.__dict__, "solver": args.solver})
    return s


def observer_for(face_spec: dict, camera, vertices, prog=None):
    """(built, Observer): the face's model, its reduced basis (cached) and the camera."""
    import jax
    import jax.numpy as jnp

    from facejax.app.commands.face import build_with_basis
    from facejax.fit.observe import Observer

    b, rb = build_with_basis(face_spec, prog)
    verts = np.asarray(vertices)
    if verts.max() >= b.face.nvert:
        raise FacejaxError(f"feature vertex {int(verts.max())} is beyond this face's "
                           f"{b.face.nvert} vertices (features tracked on another face?)")
    dtype = b.model.rest.dtype  # the camera in the model's precision: one dtype in the fit
    camera = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), camera)
    return b, Observer(b.model, rb, camera, jnp.asarray(verts))


def au_intensities(u: np.ndarray) -> tuple[list[str], np.ndarray]:
    """(AU names, (nframe, nAU) intensities in [0, 1]): bounded non-negative least squares of
    the fitted controls on the AU → control matrix."""
    from scipy.optimize import lsq_linear

    from facejax.face.expressions import ACTION_UNITS, au_controls
    from facejax.fit.observe import FIT_INDEX

    names = list(ACTION_UNITS)
    a = np.stack([au_controls({n: 1.0}, clip=False)[FIT_INDEX] for n in names], 1)
    out = np.stack([lsq_linear(a, row, bounds=(0.0, 1.0)).x for row in u])
    return names, out


def _write_table(path: Path, header: list[str], times, rows) -> None:
    with open(path, "w") as fh:
        fh.write("frame,time," + ",".join(header) + "\n")
        for k, (t, r) in enumerate(zip(times, rows, strict=True)):
            fh.write(f"{k},{t:.6f}," + ",".join(f"{x:.6g}" for x in r) + "\n")


def _plot_activations(path: Path, times, full_u, full_std, full_feature_std, dpi=130) -> None:
    """The 8 most active controls, one panel each, with their ±2σ band (``full_std``) cut to
    the control's bounds; frames where the features' σ alone (``full_feature_std``) exceeds
    the identifiability limit are shaded grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facejax.face.controls import CONTROL_NAMES, control_bounds
    from facejax.fit.uncertainty import STD_LIMIT

    lo, hi = control_bounds()
    top = np.argsort(-full_u.max(0))[:8]
    half = (times[1] - times[0]) / 2 if len(times) > 1 else 0.02
    fig, axes = plt.subplots(2, 4, figsize=(11, 4.8), sharex=True)
    for ax, i in zip(axes.ravel(), top, strict=False):
        u, sd = full_u[:, i], full_std[:, i]
        # A grey span per frame the features do not pin down.
        for t in times[full_feature_std[:, i] > STD_LIMIT]:
            ax.axvspan(t - half, t + half, color="0.88", lw=0)
        ax.fill_between(times, np.maximum(u - 2 * sd, lo[i]), np.minimum(u + 2 * sd, hi[i]),
                        color="C0", alpha=0.25, lw=0)
        ax.plot(times, u, color="C0", lw=1.8)
        ax.set_ylim(lo[i] - 0.05 * (hi[i] - lo[i]), hi[i] + 0.05 * (hi[i] - lo[i]))
        ax.set_title(CONTROL_NAMES[i], fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(top):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)", fontsize=8)
    fig.suptitle(f"recovered controls (the 8 most active; activation 0–1, jaw rad): band ±2σ "
                 f"within the bounds, grey where the features' σ > {STD_LIMIT} (not "
                 "identifiable)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def _plot_residuals(path: Path, times, fit, dpi=130) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
    a.plot(times, fit.residual_px, "o-", ms=3)
    bad = ~fit.converged
    if bad.any():
        a.plot(times[bad], fit.residual_px[bad], "rx", ms=8, label="not converged")
        a.legend()
    a.set_ylabel("mean residual (px)")
    a.set_title("reprojection residual per frame")
    a.grid(alpha=0.3)
    b.bar(times, fit.iterations, width=0.8 * (times[1] - times[0]) if len(times) > 1 else 0.02)
    b.set_ylabel("solver iterations")
    b.set_xlabel("time (s)")
    b.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def _input_frames(video: Path | None, n: int, w: int, h: int):
    if video is None or not Path(video).is_file():
        return [np.full((h, w, 3), 40, np.uint8)] * n
    from facejax.vision.video import iter_video

    frames = []
    for f in iter_video(video):
        frames.append(f)
        if len(frames) == n:
            break
    return frames + [frames[-1]] * (n - len(frames))


def write_resynthesis(path: Path, b, obs, fit, feats, frames, tick=None) -> None:
    """input | resynthesized face | overlay (tracked red, fitted green), side by side."""
    import cv2
    import jax.numpy as jnp

    from facejax.fit.observe import feature_points, project_points, skin
    from facejax.render.scene import FaceRenderer
    from facejax.vision.video import write_video

    h, w = frames[0].shape[:2]
    renderer = FaceRenderer(b.face, w, h, camera=obs.camera, supersample=1)
    dtype = obs.basis.origin.dtype
    out = []
    for k in range(len(fit.u)):
        u, p, q = (jnp.asarray(a[k], dtype) for a in (fit.u, fit.pose, fit.q))
        x = np.asarray(skin(obs, u, q), np.float64)
        img = renderer.render(x, head_pose=(fit.pose[k, :3], fit.pose[k, 3:]))
        uv = np.asarray(project_points(obs, p, feature_points(obs, jnp.asarray(x, dtype))))
        over = frames[k].copy()
        for (a, c), conf in zip(feats.uv[k], feats.confidence[k], strict=True):
            if conf > 0:
                cv2.circle(over, (int(round(a)), int(round(c))), 2, (230, 40, 40), -1)
        for a, c in uv:
            cv2.circle(over, (int(round(a)), int(round(c))), 1, (40, 230, 40), -1)
        row = np.concatenate([frames[k], np.ascontiguousarray(img), over], 1)
        cv2.putText(row, f"frame {k}  residual {fit.residual_px[k]:.2f} px", (8, 20),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        out.append(row)
        if tick is not None:
            tick()
    write_video(path, out, fps=feats.fps)


def retarget_spec(args) -> dict | None:
    """The face of ``--retarget`` as a :func:`facejax.app.commands.face.face_spec` (``{"level"}``
    or ``{"mesh", "landmarks", "units"}``), or None without it; a bad value is a
    :class:`FacejaxError` naming the option."""
    from facejax.app.commands.face import MAX_LEVEL, MIN_LEVEL, UNITS

    face = getattr(args, "retarget", None)
    landmarks = getattr(args, "retarget_landmarks", None)
    units = getattr(args, "retarget_units", None)
    if face is None:
        if landmarks is not None or units is not None:
            raise FacejaxError("--retarget-landmarks and --retarget-units apply to an imported "
                               "face: give it with --retarget MESH")
        return None
    if face.strip().lstrip("-").isdigit():
        level = int(face)
        if not MIN_LEVEL <= level <= MAX_LEVEL:
            raise FacejaxError(f"--retarget {face}: a generic-face level must be in "
                               f"{MIN_LEVEL}-{MAX_LEVEL}")
        if landmarks is not None or units is not None:
            raise FacejaxError(f"--retarget {face} is a generic-face level: "
                               "--retarget-landmarks and --retarget-units apply to a mesh")
        return {"level": level}
    mesh = Path(face)
    if not mesh.is_file():
        raise FacejaxError(f"--retarget {face}: expected a generic-face level "
                           f"({MIN_LEVEL}-{MAX_LEVEL}) or a mesh file, and no such file exists")
    if landmarks is None:
        raise FacejaxError(f"--retarget {face} needs --retarget-landmarks FILE (its landmark "
                           "JSON)")
    if not Path(landmarks).is_file():
        raise FacejaxError(f"--retarget-landmarks {landmarks}: no such file")
    if units is not None and units not in UNITS:
        raise FacejaxError(f"--retarget-units must be one of {', '.join(UNITS)}, got {units!r}")
    return {"mesh": str(mesh.resolve()), "landmarks": str(Path(landmarks).resolve()),
            "units": units}


def write_retarget(folder: Path, b, full_u: np.ndarray, fps: float, size: int,
                   tick=None) -> dict:
    """``retarget.mp4`` and ``retarget_face.png`` (its frame of the largest skin displacement)
    in ``folder``: the controls ``full_u`` (nframe, ncontrol) on the face ``b`` (a
    :class:`~facejax.app.commands.face.Built`), each frame at its static equilibrium, warm-started
    from the one before. Returns the figures for the summary."""
    from facejax.app.outputs import write_png
    from facejax.face.model import skin_positions
    from facejax.face.simulation import static_poses
    from facejax.render.scene import FaceRenderer
    from facejax.vision.video import write_video

    renderer = FaceRenderer(b.face, size, size, supersample=1)
    frames, disp = [], []
    rest = np.asarray(skin_positions(b.model, b.model.rest), np.float64)
    t = time.perf_counter()
    for skin in static_poses(b.model, full_u):
        if not np.all(np.isfinite(skin)):
            raise FacejaxError(f"retargeting onto {b.face.name}: the equilibrium of frame "
                               f"{len(frames)} is not finite")
        disp.append(float(np.max(np.linalg.norm(skin - rest, axis=1))))
        frames.append(np.ascontiguousarray(renderer.render(skin)))
        if tick is not None:
            tick()
    write_video(folder / "retarget.mp4", frames, fps=fps)
    write_png(folder / "retarget_face.png", frames[int(np.argmax(disp))])
    return {"face": b.face.name, "vertices": int(b.face.nvert), "frames": len(frames),
            "max_skin_displacement_mm": round(1e3 * max(disp), 3),
            "seconds": round(time.perf_counter() - t, 3)}


def fit_errors(full_u, truth, nframe, against: str = "activation", std=None) -> dict:
    """Recovered-vs-true RMSE (all controls but gaze) against a synth clip's truth: the
    muscles' activations (what the tissue saw; per-frame fits recover these) or their
    excitations (the controls; sequence fits recover these). With ``std`` (nframe, NFIT), the
    fit's standard deviations, also over the frames and muscles where it is at most
    :data:`~facejax.fit.uncertainty.STD_LIMIT` (the ones the features identify)."""
    from facejax.fit.observe import FIT_INDEX
    from facejax.fit.uncertainty import STD_LIMIT

    if truth is None:
        return {}
    exc, act = truth
    n = min(nframe, len(exc))
    true = exc[:n].copy()
    if act is not None and against == "activation":
        true[:, : act.shape[1]] = act[:n]
    d = full_u[:n, FIT_INDEX] - true[:, FIT_INDEX]
    dm = d[:, :35]
    out = {"rmse_activation": float(np.sqrt(np.mean(dm**2))),
           "rmse_controls": float(np.sqrt(np.mean(d**2))),
           "max_abs_error_activation": float(np.abs(dm).max()),
           "jaw_rmse_rad": float(np.sqrt(np.mean(d[:, 35] ** 2))),
           "against": against}
    if std is not None:
        seen = np.asarray(std)[:n, :35] <= STD_LIMIT
        out["rmse_activation_identifiable"] = (float(np.sqrt(np.mean(dm[seen] ** 2)))
                                               if seen.any() else float("nan"))
        out["identifiable_share"] = float(np.mean(seen))
    return out


def fit_into(folder: Path, args, prog, feats=None, settings=None) -> dict:
    """Run the fit of ``args`` (the options of ``facejax fit``) into ``folder``; the summary.
    ``feats``: already-read :class:`facejax.fit.io.Features`; ``settings``: a FitSettings
    (default: from ``args``)."""
    from facejax.atomic import write_json
    from facejax.face.controls import CONTROL_NAMES
    from facejax.fit import io as fio
    from facejax.fit.frame import fit_frames
    from facejax.fit.observe import FIT_INDEX, NFIT, with_window
    from facejax.fit.uncertainty import frame_std, identifiability
    from facejax.render.camera import intrinsics_from_fov

    t_start = time.perf_counter()
    timings = {}
    settings = settings_from(args) if settings is None else settings
    method = args.method or "gradient"
    if method != "gradient" and not args.transducer:
        raise FacejaxError(f"--method {method} needs --transducer DIR (a trained transducer)")
    retarget, retarget_face = retarget_spec(args), None
    if retarget is not None:  # a bad mesh fails here, before the fit
        from facejax.app.commands.face import build

        t = time.perf_counter()
        retarget_face = build(retarget)
        timings["retarget_model_s"] = time.perf_counter() - t
    inp = Path(args.input)
    video = None
    if feats is None:
        if inp.is_file() and inp.suffix.lower() in VIDEO_SUFFIXES:
            video = inp
            feats = _track_video(inp, folder / "tracking", prog)
        else:
            feats = fio.read_features(inp)
    if video is None and feats.video is not None and feats.video.is_file():
        video = feats.video
    n = len(feats.uv) if args.max_frames is None else min(len(feats.uv), args.max_frames)
    if n < 1:
        raise FacejaxError("--max-frames must be at least 1")
    uv, conf = feats.uv[:n], feats.confidence[:n]
    camera = feats.camera
    if camera is None:  # a pinhole from the image size; the pose's depth fits the scale
        from facejax.render.camera import Camera

        fx, fy, cx, cy = intrinsics_from_fov(feats.width, feats.height, 30.0)
        camera = Camera(fx, fy, cx, cy, np.eye(3), np.zeros(3), feats.width, feats.height)
    fio.check_camera(camera, feats.width, feats.height, str(feats.source))
    level = args.level if args.level is not None else (
        feats.face.get("level", FIT_LEVEL) if feats.face else FIT_LEVEL)
    spec = dict(feats.face) if feats.face and args.level is None else {"level": int(level)}
    t = time.perf_counter()
    b, obs = observer_for(spec, camera, feats.vertices, prog)
    timings["model_s"] = time.perf_counter() - t
    pose0 = feats.head_pose[:n] if feats.head_pose is not None else None
    if pose0 is None or not np.all(np.isfinite(pose0)):
        pose0 = _initial_pose(obs, uv, conf, pose0)
    if settings.window_average and feats.window_sigma_px:
        obs = with_window(obs, b.face.faces, pose0[0], feats.window_sigma_px)
    u0 = None
    if method in ("transducer", "hybrid"):
        from facejax.transducer import load_transducer, predict

        tr = load_transducer(args.transducer)
        t = time.perf_counter()
        u0 = np.asarray(predict(tr, obs, uv, pose0), np.float64)
        timings["transducer_s"] = time.perf_counter() - t
    task = prog.add_task(f"fitting ({settings.solver})", total=n)
    t = time.perf_counter()
    if method == "transducer":
        fit = _transducer_fit(obs, u0, pose0, uv, conf)
    else:
        fit = fit_frames(obs, uv, conf, pose0, settings, u0=u0,
                         on_frame=lambda k: prog.advance(task, k))
    prog.update(task, completed=n)
    timings["fit_s"] = time.perf_counter() - t
    mode = args.mode or "frame"
    seq = None
    if mode == "sequence":
        from facejax.fit.sequence import fit_sequence

        task = prog.add_task("sequence fit through the rollout", total=None)
        seq = fit_sequence(obs, uv, conf, fit.pose, fit, feats.fps, settings,
                           max_steps=settings.sequence_steps)
        prog.update(task, total=1, completed=1)
        timings["sequence_s"] = seq.seconds
    t = time.perf_counter()
    unc = frame_std(obs, fit, uv, conf, settings)
    ident = identifiability(unc.fisher, unc.sigma)
    seen_std = unc.feature_std  # the features' σ alone judges which controls they identify
    timings["uncertainty_s"] = time.perf_counter() - t
    times = np.arange(n) / feats.fps
    frame_u = _scatter(fit.u, n)
    full_u = frame_u if seq is None else _scatter(seq.excitation, n)
    full_std, full_feature_std = np.zeros_like(full_u), np.zeros_like(full_u)
    full_std[:, FIT_INDEX] = unc.std
    full_feature_std[:, FIT_INDEX] = unc.feature_std
    _write_table(folder / "activations.csv", list(CONTROL_NAMES), times, full_u)
    _write_table(folder / "activations_std.csv", list(CONTROL_NAMES), times, full_std)
    au_names, aus = au_intensities(fit.u)
    _write_table(folder / "aus.csv", au_names, times, aus)
    from facejax.vision.tracks_io import write_head_pose_csv

    write_head_pose_csv(folder / "head_pose.csv", fit.pose)
    write_json(folder / "identifiability.json", ident)
    _plot_activations(folder / "activations.png", times, full_u, full_std, full_feature_std)
    _plot_residuals(folder / "residuals.png", times, fit)
    frames = _input_frames(video, n, feats.width, feats.height)
    t = time.perf_counter()
    task = prog.add_task("writing resynthesis.mp4", total=n)
    write_resynthesis(folder / "resynthesis.mp4", b, obs, fit, _slice(feats, n), frames,
                      lambda: prog.advance(task))
    retarget_figures = None
    if retarget_face is not None:
        task = prog.add_task(f"retargeting onto {retarget_face.face.name}", total=n)
        # Static poses: of what the tissue saw, so a sequence fit's activation lag carries over.
        shown = full_u if seq is None else _scatter(seq.activation, n)
        retarget_figures = write_retarget(folder, retarget_face, shown, feats.fps,
                                          min(512, feats.height), lambda: prog.advance(task))
    timings["video_s"] = time.perf_counter() - t
    truth = fio.read_truth(feats.clip_folder or (video.parent if video else None), n)
    if seq is not None:
        _write_table(folder / "muscle_activation.csv", list(CONTROL_NAMES), times,
                     _scatter(seq.activation, n))
    timings["total_s"] = time.perf_counter() - t_start
    summary = {
        "command": "facejax fit", "method": method, "mode": mode,
        "solver": settings.solver, "settings": settings.__dict__, "frames": n,
        "fps": feats.fps, "points": int(uv.shape[1]), "face": spec,
        "reduced_rank": int(obs.basis.rank), "fitted_controls": NFIT,
        "window_average_sigma_px": feats.window_sigma_px if obs.stencil is not None else None,
        "residual_px": [round(float(r), 4) for r in fit.residual_px],
        "mean_residual_px": float(np.mean(fit.residual_px)),
        "converged": [bool(c) for c in fit.converged],
        "frames_not_converged": [int(k) for k in np.flatnonzero(~fit.converged)],
        "iterations": [int(i) for i in fit.iterations],
        "seconds_per_frame": fit.seconds_per_frame,
        "first_frame_s_including_compile": fit.compile_s,
        "feature_noise_px": float(np.median(unc.sigma)),
        "unidentifiable": ident["unidentifiable"],
        "errors_vs_truth": (fit_errors(frame_u, truth, n, std=seen_std) if seq is None
                            else fit_errors(full_u, truth, n, "excitation")),
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
    if retarget_figures is not None:
        summary["retarget"] = {"spec": retarget, **retarget_figures}
    if seq is not None:
        summary["mode"] = "sequence"
        summary["sequence"] = {
            "residual_px": [round(float(r), 4) for r in seq.residual_px],
            "mean_residual_px": float(np.mean(seq.residual_px)),
            "iterations": seq.iterations, "converged": seq.converged,
            "seconds": round(seq.seconds, 3),
            "errors_vs_truth_activation": fit_errors(_scatter(seq.activation, n), truth, n),
        }
        summary["frame_mode"] = {"mean_residual_px": float(np.mean(fit.residual_px)),
                                 "errors_vs_truth": fit_errors(frame_u, truth, n, std=seen_std),
                                 "errors_vs_truth_excitation": fit_errors(frame_u, truth, n,
                                                                          "excitation")}
    write_json(folder / "summary.json", summary)
    cfg = {"command": "fit", "input": str(inp), "method": method, "mode": mode,
           "settings": settings.__dict__, "face": spec, "max_frames": args.max_frames,
           "retarget": retarget, "versions": versions()}
    write_json(folder / "config.json", cfg)
    return summary


def _scatter(u_fit, n):
    """(n, ncontrol) control vectors of fitted controls (gaze 0)."""
    from facejax.face.controls import CONTROL_NAMES
    from facejax.fit.observe import FIT_INDEX

    out = np.zeros((n, len(CONTROL_NAMES)))
    out[:, FIT_INDEX] = u_fit
    return out


def _slice(feats, n):
    import dataclasses

    return dataclasses.replace(feats, uv=feats.uv[:n], confidence=feats.confidence[:n])


def _initial_pose(obs, uv, conf, pose0):
    """Head poses by PnP on the neutral model's points where the features carry none."""
    import jax.numpy as jnp

    from facejax.fit.observe import NFIT, points_3d
    from facejax.vision.headpose import solve_head_pose

    p3 = np.asarray(points_3d(obs, jnp.zeros(NFIT, obs.basis.origin.dtype),
                              jnp.zeros(obs.basis.rank, obs.basis.origin.dtype)), np.float64)
    out = np.zeros((len(uv), 6))
    for k in range(len(uv)):
        if pose0 is not None and np.all(np.isfinite(pose0[k])):
            out[k] = pose0[k]
            continue
        r = solve_head_pose(uv[k], p3, obs.camera, confidence=conf[k])
        out[k] = r.pose
    return out


def _transducer_fit(obs, u0, pose0, uv, conf):
    """A :class:`FrameFit` of the network's prediction alone (residuals of its controls)."""
    import jax.numpy as jnp

    from facejax.fit.frame import FrameFit, reprojection_px
    from facejax.fit.observe import equilibrium_q

    dtype = obs.basis.origin.dtype
    qs, res = [], []
    t = time.perf_counter()
    for k in range(len(u0)):
        u = jnp.asarray(u0[k], dtype)
        q = equilibrium_q(obs, u)
        qs.append(np.asarray(q))
        res.append(float(reprojection_px(obs, u, jnp.asarray(pose0[k], dtype), q,
                                         jnp.asarray(uv[k], dtype), jnp.asarray(conf[k], dtype))))
    n = len(u0)
    return FrameFit(u=np.asarray(u0), pose=np.asarray(pose0), q=np.stack(qs),
                    residual_px=np.asarray(res), converged=np.ones(n, bool),
                    iterations=np.zeros(n, np.int64),
                    seconds=np.full(n, (time.perf_counter() - t) / n))


def _track_video(video: Path, folder: Path, prog, settings=None):
    """Track a video with ``facejax track``'s defaults (or tracker ``settings``) into
    ``folder``; its Features."""
    from facejax.app.commands import track as track_cmd
    from facejax.fit.io import read_features

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    track_cmd.register(sub)
    targs = parser.parse_args(["track", str(video), "--out", str(folder)])
    folder.mkdir(parents=True)
    track_cmd.track_into(folder, targs, prog=prog, settings=settings)
    return read_features(folder)


# ----------------------------------------------------------------------------- command


def cmd_fit(args) -> int:
    from rich.console import Console

    from facejax.atomic import atomic_path

    inp = Path(args.input)
    if not inp.exists():
        raise FacejaxError(f"{inp}: no such video, features folder or file")
    if args.level is not None and not 0 <= args.level <= 3:
        raise FacejaxError(f"--level must be in 0-3, got {args.level}")
    retarget_spec(args)
    settings_from(args)  # config errors before any work
    out = Path(args.out)
    check_out(out, args.force)
    console = Console(stderr=True)
    with progress(console) as prog, atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        s = fit_into(tmp, args, prog)
    err = s["errors_vs_truth"]
    msg = (f"fit {s['frames']} frames: mean residual {s['mean_residual_px']:.3f} px, "
           f"{s['seconds_per_frame']:.2f} s/frame, {len(s['frames_not_converged'])} not "
           "converged")
    if err:
        msg += f"; activation RMSE vs truth {err['rmse_activation']:.4f}"
        if "rmse_activation_identifiable" in err:
            msg += f" ({err['rmse_activation_identifiable']:.4f} where identifiable)"
    console.print(msg)
    print(f"results: {out}")
    return 0


# ----------------------------------------------------------------------------- the demo's job


DEMO_TIMELINE = {"fps": 10, "duration": 0.8, "easing": "smooth", "keyframe": [
    {"time": 0.0, "expression": "neutral"},
    {"time": 0.5, "expression": "happiness", "intensity": 0.8},
    {"time": 0.8, "expression": "happiness", "intensity": 0.8}]}


def inverse_demo(folder: Path, prog, level: int = 0, size: int = 384,
                 solver: str = "box_gauss_newton", max_steps: int = 8) -> dict:
    """Synthesize a short smile with hidden truth (``clip/``), track it (``tracking/``), fit it
    (``fit/``); returns the fit's summary (recovered-vs-true errors in ``errors_vs_truth``)."""
    from facejax.app.commands.face import build
    from facejax.app.commands.synth import simulate_clip, write_clip_folder
    from facejax.face.expressions import timeline_from_dict

    tl = timeline_from_dict(DEMO_TIMELINE, "demo timeline")
    spec = {"level": int(level)}
    task = prog.add_task("inverse demo: synthesizing a clip with hidden truth", total=None)
    b = build(spec)
    clip = simulate_clip(b, tl, tl.fps, tl.duration)
    n = len(clip.times)
    poses = np.zeros((n, 6))
    write_clip_folder(folder / "clip", b, clip, spec, tl.fps, (size, size), poses)
    prog.update(task, total=1, completed=1)
    feats = _track_video(folder / "clip" / "video.mp4", folder / "tracking", prog)
    args = argparse.Namespace(input=str(folder / "tracking"), config=None, solver=solver,
                              method=None, transducer=None, level=level, max_frames=None,
                              mode=None)
    (folder / "fit").mkdir()
    feats.clip_folder = folder / "clip"
    from facejax.fit.frame import FitSettings

    s = FitSettings(solver=solver, max_steps=max_steps)
    return fit_into(folder / "fit", args, prog, feats=feats, settings=s)
