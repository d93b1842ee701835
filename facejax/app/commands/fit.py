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
  landmarks2d_model.csv frame,landmark,u,v: the fitted model's points in the video's pixels
                       (ids 0-67 the iBUG-68), every fitted frame
  overlay.mp4          the video with the tracked (red) and the fitted model's (green) points
  retarget.mp4         with --retarget FACE: the recovered controls on another face, a generic
                       level (``--retarget 2``) or an imported mesh (``--retarget head.obj
                       --retarget-landmarks head.landmarks.json [--retarget-units cm]``),
                       frame by frame at static equilibrium (of the muscles' activations
                       after their dynamics, with --mode sequence); retarget_face.png its
                       frame of the largest skin displacement
  tracking/            the tracker's results when INPUT was a video
  config.json          what was run (written last)

A frame whose solve did not converge is flagged in summary.json (``converged``) and
activations.csv keeps it; it is never dropped. Frames without a face (``frames_without_face``
of the tracker) are not fitted: the tables' ``frame`` column numbers the video's frames. For a
real person's video the fit first finds the clip's neutral frames and the person's identity
offsets (:mod:`facejax.fit.neutral`; ``--neutral-frame N``, ``--no-neutral``), so that the
controls are the expression relative to the person's own neutral (``neutral`` in
summary.json). The folder is built beside --out and renamed onto it when complete.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np

from facejax.app.args import (
    add_face_arguments,
    face_spec,
    integer_arg,
    out_path,
    positive_integer,
    retarget_spec,
)
from facejax.app.commands import track as track_cmd
from facejax.app.commands.synth import write_clip_folder
from facejax.app.outputs import (
    check_out,
    results_folder,
    versions,
    write_png,
    write_table,
)
from facejax.app.progress import progress
from facejax.atomic import write_json
from facejax.config import load_config
from facejax.config.choices import FIT_METHODS, FIT_SOLVERS
from facejax.errors import FacejaxError
from facejax.face.build import MuscleParams, build, face_mesh
from facejax.face.controls import CONTROL_NAMES, control_bounds
from facejax.face.expressions import timeline_from_dict
from facejax.face.model import skin_positions
from facejax.face.simulation import static_poses
from facejax.fit.clip import ClipFit, fit_clip
from facejax.fit.frame import FitSettings
from facejax.fit.io import Features, read_features
from facejax.fit.observe import feature_points, points_3d, project_points, skin
from facejax.fit.uncertainty import STD_LIMIT
from facejax.plotting import pyplot
from facejax.render.scene import FaceRenderer
from facejax.synth import simulate_clip
from facejax.tissue.lattice import TissueParams
from facejax.transducer.model import load_transducer
from facejax.vision.tracks_io import write_head_pose_csv
from facejax.vision.video import iter_video, write_video

DEFAULT_OUT = "results/fit"
VIDEO_SUFFIXES = (".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit", help="recover muscle activations from a video or tracked features",
        description="Fit the face's muscle activations, jaw, eyelids and head pose to 2D "
                    "features by gradient optimisation through the differentiable simulator.")
    p.add_argument("input", metavar="INPUT",
                   help="a video, a `facejax track` folder or its features.csv")
    p.add_argument("--out", type=out_path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"results folder (default {DEFAULT_OUT})")
    p.add_argument("--config", metavar="FILE", help="a config file (its [fit] section)")
    p.add_argument("--mode", choices=("frame", "sequence"), default=None,
                   help="frame: quasi-static per frame (default); sequence: then the whole "
                        "clip's excitations through the dynamic rollout (activation dynamics "
                        "and tissue lag modelled)")
    p.add_argument("--solver", choices=FIT_SOLVERS, default=None,
                   help="optimiser (default: the config's, else box_gauss_newton)")
    p.add_argument("--method", choices=FIT_METHODS, default=None,
                   help="gradient (default), transducer (the learned network) or hybrid "
                        "(network prediction refined by gradient)")
    p.add_argument("--transducer", metavar="DIR", help="trained transducer folder")
    add_face_arguments(p)
    p.add_argument("--max-frames", type=positive_integer("--max-frames"), default=None,
                   metavar="N", help="fit only the first N frames")
    n = p.add_mutually_exclusive_group()
    n.add_argument("--neutral-frame", type=integer_arg("--neutral-frame"), default=None,
                   metavar="N", help="the video frame of the person's neutral face (default: "
                                     "the frames of least non-rigid motion, for a real "
                                     "person's video)")
    n.add_argument("--no-neutral", action="store_true",
                   help="fit the generic face as it is, without the person's identity offsets")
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
                   help="replace --out even if it is not a facejax fit results folder")
    p.set_defaults(handler=cmd_fit)


# ----------------------------------------------------------------------------- inputs


def settings_from(args) -> FitSettings:
    """The fit settings of ``--config`` (its [fit] section) with ``--solver`` on top."""
    s = FitSettings() if not args.config else FitSettings.from_config(load_config(args.config).fit)
    if args.solver:
        s = FitSettings(**{**s.to_json(), "solver": args.solver})
    return s


def user_face(args) -> dict | None:
    """The face the user chose with the face options, or None (the tracker's)."""
    if all(getattr(args, k, None) is None for k in ("level", "mesh", "landmarks", "units")):
        return None
    return face_spec(args)


def track_video(video: Path, folder: Path, prog, settings=None) -> Features:
    """Track ``video`` with ``facejax track``'s defaults (or tracker ``settings``) into
    ``folder``; its :class:`~facejax.fit.io.Features`."""
    folder.mkdir(parents=True)
    track_cmd.track_into(folder, track_cmd.TrackOptions(video=str(video)), prog=prog,
                         settings=settings)
    return read_features(folder)


def read_input(inp: Path, folder: Path, prog, face: dict | None) -> tuple[Features, Path | None]:
    """The features of INPUT (a video is tracked into ``folder/tracking``) and its video."""
    if inp.is_file() and inp.suffix.lower() in VIDEO_SUFFIXES:
        return track_video(inp, folder / "tracking", prog), inp
    feats = read_features(inp, face=face_mesh(face if face is not None else {"level": 0}))
    video = feats.video if feats.video is not None and feats.video.is_file() else None
    return feats, video


# ----------------------------------------------------------------------------- outputs


def _plot_activations(path: Path, times, full_u, full_std, full_feature_std, dpi=130) -> None:
    """The 8 most active controls, one panel each, with their ±2σ band (``full_std``) cut to
    the control's bounds; frames where the features' σ alone (``full_feature_std``) exceeds
    the identifiability limit are shaded grey."""
    plt = pyplot()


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
    plt = pyplot()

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


def _input_frames(video: Path | None, index, w: int, h: int) -> list[np.ndarray]:
    """The video's frames numbered ``index`` (a grey stand-in without the video)."""
    if video is None or not Path(video).is_file():
        return [np.full((h, w, 3), 40, np.uint8)] * len(index)
    wanted = {int(k): i for i, k in enumerate(index)}
    frames = [None] * len(index)
    for k, f in enumerate(iter_video(video)):
        if k in wanted:
            frames[wanted[k]] = f
        if k >= max(wanted):
            break
    last = next((f for f in reversed(frames) if f is not None), np.full((h, w, 3), 40, np.uint8))
    return [last if f is None else f for f in frames]


def write_resynthesis(path: Path, b, obs, fit, feats, frames, tick=None) -> None:
    """input | resynthesized face | overlay (tracked red, fitted green), side by side."""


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


def model_landmarks(fit: ClipFit) -> np.ndarray:
    """(nframe, npoint, 2) px: every feature point of the fitted model, projected."""
    obs, fr = fit.observer, fit.frames
    dtype = obs.basis.origin.dtype
    return np.stack([np.asarray(project_points(obs, jnp.asarray(fr.pose[k], dtype), points_3d(
        obs, jnp.asarray(fr.u[k], dtype), jnp.asarray(fr.q[k], dtype))), np.float64)
        for k in range(fit.nframe)])


def write_model_landmarks(path: Path, frames, model_uv: np.ndarray) -> None:
    """``frame,landmark,u,v``: the fitted model's points (the first 68: iBUG) in the video."""
    with open(path, "w") as fh:
        fh.write("frame,landmark,u,v\n")
        for k, uv in zip(frames, model_uv, strict=True):
            fh.writelines(f"{k},{i},{uv[i, 0]:.3f},{uv[i, 1]:.3f}\n" for i in range(len(uv)))


def write_overlay(path: Path, frames, feats: Features, model_uv, residual_px, index,
                  tick=None) -> None:
    """The video with the tracked points (red) and the fitted model's points (green)."""
    out = []
    for k, frame in enumerate(frames):
        img = np.ascontiguousarray(frame.copy())
        for (a, c), conf in zip(feats.uv[k], feats.confidence[k], strict=True):
            if conf > 0:
                cv2.circle(img, (int(round(a)), int(round(c))), 3, (230, 40, 40), 1,
                           cv2.LINE_AA)
        for a, c in model_uv[k]:
            if np.isfinite(a) and np.isfinite(c):
                cv2.circle(img, (int(round(a)), int(round(c))), 2, (40, 230, 40), -1,
                           cv2.LINE_AA)
        cv2.putText(img, f"frame {int(index[k])}  residual {residual_px[k]:.2f} px  "
                    "(red: tracked, green: fitted model)", (8, 18), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (255, 255, 255), 1, cv2.LINE_AA)
        out.append(img)
        if tick is not None:
            tick()
    write_video(path, out, fps=feats.fps)


def write_fit(folder: Path, fit: ClipFit, video: Path | None, prog, dpi: int = 130) -> None:
    """The fit's tables, plots and resynthesis.mp4 into ``folder``."""
    times, n, index = fit.times, fit.nframe, fit.features.frame_index
    write_table(folder / "activations.csv", list(CONTROL_NAMES), times, fit.controls, index)
    write_table(folder / "activations_std.csv", list(CONTROL_NAMES), times, fit.std, index)
    au_names, aus = fit.aus()
    write_table(folder / "aus.csv", au_names, times, aus, index)
    write_head_pose_csv(folder / "head_pose.csv", fit.frames.pose, index)
    write_json(folder / "identifiability.json", fit.identifiability)
    _plot_activations(folder / "activations.png", times, fit.controls, fit.std, fit.feature_std,
                      dpi)
    _plot_residuals(folder / "residuals.png", times, fit.frames, dpi)
    if fit.activation is not None:
        write_table(folder / "muscle_activation.csv", list(CONTROL_NAMES), times, fit.activation,
                    index)
    feats = fit.features
    model_uv = model_landmarks(fit)
    write_model_landmarks(folder / "landmarks2d_model.csv", index, model_uv)
    frames = _input_frames(video, index, feats.width, feats.height)
    task = prog.add_task("writing resynthesis.mp4 and overlay.mp4", total=2 * n)
    write_resynthesis(folder / "resynthesis.mp4", fit.face, fit.observer, fit.frames, feats,
                      frames, lambda: prog.advance(task))
    write_overlay(folder / "overlay.mp4", frames, feats, model_uv, fit.frames.residual_px,
                  index, lambda: prog.advance(task))


def write_retarget(folder: Path, b, full_u: np.ndarray, fps: float, size: int,
                   tick=None) -> dict:
    """``retarget.mp4`` and ``retarget_face.png`` (its frame of the largest skin displacement)
    in ``folder``: the controls ``full_u`` (nframe, ncontrol) on the face ``b`` (a
    :class:`~facejax.face.build.BuiltFace`), each frame at its static equilibrium, warm-started
    from the one before. Returns the figures for the summary."""
    renderer = FaceRenderer(b.face, size, size, supersample=1)
    frames, disp = [], []
    rest = np.asarray(skin_positions(b.model, b.model.rest), np.float64)
    t = time.perf_counter()
    for posed in static_poses(b.model, full_u):
        if not np.all(np.isfinite(posed)):
            raise FacejaxError(f"retargeting onto {b.face.name}: the equilibrium of frame "
                               f"{len(frames)} is not finite")
        disp.append(float(np.max(np.linalg.norm(posed - rest, axis=1))))
        frames.append(np.ascontiguousarray(renderer.render(posed)))
        if tick is not None:
            tick()
    write_video(folder / "retarget.mp4", frames, fps=fps)
    write_png(folder / "retarget_face.png", frames[int(np.argmax(disp))])
    return {"face": b.face.name, "vertices": int(b.face.nvert), "frames": len(frames),
            "max_skin_displacement_mm": round(1e3 * max(disp), 3),
            "seconds": round(time.perf_counter() - t, 3)}


def fit_into(folder: Path, inp: Path, prog, *, settings: FitSettings | None = None,
             method: str = "gradient", mode: str = "frame", transducer=None,
             face: dict | None = None, max_frames: int | None = None,
             retarget: dict | None = None, feats: Features | None = None,
             tissue: TissueParams | None = None, muscles: MuscleParams | None = None,
             neutral: str | int = "auto") -> dict:
    """Fit INPUT ``inp`` (or the already-read ``feats``) into ``folder`` as ``facejax fit``
    does; returns the summary. ``face``: the face spec to fit on (default: the tracker's);
    ``retarget``: a face spec to also resynthesize the controls on; ``tissue``, ``muscles``:
    the model options of the clip (the defaults when None)."""
    t_start = time.perf_counter()
    retarget_face = None
    timings = {}
    if retarget is not None:  # a bad mesh fails here, before the fit
        t = time.perf_counter()
        retarget_face = build(retarget)
        timings["retarget_model_s"] = time.perf_counter() - t
    video = None
    if feats is None:
        feats, video = read_input(inp, folder, prog, face)
    elif feats.video is not None and feats.video.is_file():
        video = feats.video
    fit = fit_clip(feats, settings, method, mode, transducer, face=face, max_frames=max_frames,
                   tissue=tissue, muscles=muscles, neutral=neutral, progress=prog)
    t = time.perf_counter()
    write_fit(folder, fit, video, prog)
    summary = fit.summary()
    if retarget_face is not None:
        task = prog.add_task(f"retargeting onto {retarget_face.face.name}", total=fit.nframe)
        # Static poses: of what the tissue saw, so a sequence fit's activation lag carries over.
        shown = fit.controls if fit.activation is None else fit.activation
        summary["retarget"] = {"spec": retarget, **write_retarget(
            folder, retarget_face, shown, feats.fps, min(512, feats.height),
            lambda: prog.advance(task))}
    timings["video_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start
    summary["timings_s"].update({k: round(v, 3) for k, v in timings.items()})
    write_json(folder / "summary.json", summary)
    write_json(folder / "config.json", {
        "command": "fit", "input": str(inp), "method": fit.method, "mode": fit.mode,
        "settings": fit.settings.to_json(), "face": fit.face.spec, "max_frames": max_frames,
        "retarget": retarget, "versions": versions()})
    return summary


# ----------------------------------------------------------------------------- command


def cmd_fit(args) -> int:
    inp = Path(args.input)
    if not inp.exists():
        raise FacejaxError(f"{inp}: no such video, features folder or file")
    face = user_face(args)
    retarget = retarget_spec(args)
    settings = settings_from(args)  # config errors before any work
    method = args.method or "gradient"
    if method != "gradient" and not args.transducer:
        raise FacejaxError(f"--method {method} needs --transducer DIR (a trained transducer)")
    transducer = load_transducer(args.transducer) if method != "gradient" else None
    out = Path(args.out)
    check_out(out, "fit", args.force)
    if inp.is_file() and inp.suffix.lower() in VIDEO_SUFFIXES:
        track_cmd.check_video(inp)
    with progress() as prog, results_folder(out, "fit", args.force) as tmp:
        s = fit_into(tmp, inp, prog, settings=settings, method=method,
                     mode=args.mode or "frame", transducer=transducer, face=face,
                     max_frames=args.max_frames, retarget=retarget,
                     neutral="off" if args.no_neutral else (
                         "auto" if args.neutral_frame is None else args.neutral_frame))
    err = s["errors_vs_truth"]
    msg = (f"fit {s['frames']} frames: mean residual {s['mean_residual_px']:.3f} px, "
           f"{s['seconds_per_frame']:.2f} s/frame, {len(s['frames_not_converged'])} not "
           "converged")
    if err:
        msg += f"; activation RMSE vs truth {err['rmse_activation']:.4f}"
        if "rmse_activation_identifiable" in err:
            msg += f" ({err['rmse_activation_identifiable']:.4f} where identifiable)"
    print(msg, flush=True)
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
    tl = timeline_from_dict(DEMO_TIMELINE, "demo timeline")
    spec = {"level": int(level)}
    task = prog.add_task("inverse demo: synthesizing a clip with hidden truth", total=None)
    b = build(spec)
    clip = simulate_clip(b.model, tl, tl.fps, tl.duration)
    poses = np.zeros((len(clip.times), 6))
    write_clip_folder(folder / "clip", b, clip, spec, tl.fps, (size, size), poses)
    prog.update(task, total=1, completed=1)
    feats = track_video(folder / "clip" / "video.mp4", folder / "tracking", prog)
    feats.clip_folder = folder / "clip"
    (folder / "fit").mkdir()
    return fit_into(folder / "fit", folder / "tracking", prog, feats=feats, face=spec,
                    settings=FitSettings(solver=solver, max_steps=max_steps))
