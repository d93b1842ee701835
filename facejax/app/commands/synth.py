"""``facejax synth``: synthetic face videos with their ground truth (for tracking and fitting).

``facejax synth TIMELINE.toml --out DIR [--head-motion none|nod|shake|turn|random]
[--head-amplitude DEG] [--noise SIGMA] [--size W H] [--fps F] [--duration S] [--light NAME]
[--light-azimuth DEG] [--light-elevation DEG] [--level N | --mesh ...] [--seed N] [--lossless]``
simulates the timeline (format: :mod:`facejax.face.expressions`), renders every frame (texture,
eyes following the gaze controls, the rigid head motion folded into the camera), adds Gaussian image
noise and writes a clip folder that ``facejax track`` reads:

  video.mp4              the clip (MPEG-4 'mp4v'); with --lossless also video.mkv (FFV1, exact)
  camera.json            intrinsics and extrinsics (facejax.render.camera.camera_to_json)
  clip.json              point ids -> mesh vertices, size, fps, face (facejax.vision.tracks_io)
  face_neutral.ply       the face's neutral skin in this clip (rest under gravity, frame 0),
                         the model `facejax track` starts from
  truth/activations.csv  frame,time,<controls> (as `facejax simulate`); muscle_activation.csv
  truth/landmarks3d.csv  frame,landmark,x,y,z: face frame, m (ids 0-67 iBUG-68, >= 68 skin points)
  truth/landmarks2d.csv  frame,landmark,u,v: the same points through the camera and head pose, px
  truth/head_pose.csv    frame,rx,ry,rz,tx,ty,tz: axis-angle rad, m; x_world = R(r) x_face + t
  contact_sheet.png      eight frames in a grid
  summary.json           model figures, displacement and head-motion statistics, wall times
  config.json            what was run (written with the rest: marks a facejax results folder)

Head motion, lighting and noise: :mod:`facejax.synth`. The folder is written as
:mod:`facejax.app.outputs` describes.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from rich.console import Console

from facejax.app.args import add_face_arguments, face_spec, integer_arg, number_arg, out_path
from facejax.app.commands.simulate import clip_summary, write_clip_tables
from facejax.app.outputs import check_out, results_folder, versions, write_png
from facejax.app.progress import progress
from facejax.atomic import write_json
from facejax.config.choices import CLIP_PX, HEAD_MOTIONS, MAX_FRAMES
from facejax.errors import FacejaxError
from facejax.face.build import build
from facejax.face.expressions import load_timeline
from facejax.mesh import save_mesh
from facejax.render.camera import camera_to_json, rodrigues
from facejax.render.raster import contact_sheet
from facejax.render.scene import FaceRenderer
from facejax.synth import (
    LIGHTS,
    MAX_NOISE,
    head_motion,
    make_light,
    render_frames,
    simulate_clip,
    truth_2d,
)
from facejax.vision import points as P
from facejax.vision import tracks_io as io
from facejax.vision.tracks_io import write_head_pose_csv
from facejax.vision.video import write_video

DEFAULT_OUT = "results/synth"
# ----------------------------------------------------------------------------- registration


NEUTRAL_MESH = "face_neutral.ply"  # read by facejax track beside clip.json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth", help="render a synthetic face clip with its ground truth",
        description="Simulate a keyframed timeline (TOML; format in `facejax expressions "
                    "--format`), render it with rigid head motion, lighting and image noise, and "
                    "write video.mp4, camera.json, clip.json and truth/ (activations, 3D and 2D "
                    "landmarks, head pose): a clip folder `facejax track` reads.")
    p.add_argument("timeline", metavar="TIMELINE", help="a timeline TOML file")
    p.add_argument("--out", type=out_path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"results folder (default {DEFAULT_OUT})")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it is not a facejax results folder")
    m = p.add_argument_group("head motion")
    m.add_argument("--head-motion", choices=HEAD_MOTIONS, default="none",
                   help="rigid head motion: none (default), nod (pitch), shake (yaw), turn (one "
                        "slow yaw cycle over the clip) or random (smooth, every axis, --seed)")
    m.add_argument("--head-amplitude", type=number_arg("--head-amplitude"), default=15.0,
                   metavar="DEG", help="peak rotation of the head motion, degrees (default 15)")
    r = p.add_argument_group("rendering")
    r.add_argument("--size", type=integer_arg("--size"), nargs=2, default=(512, 512),
                   metavar=("W", "H"), help="frame width and height, pixels (default 512 512)")
    r.add_argument("--fps", type=number_arg("--fps"), default=None, metavar="F",
                   help="frame rate of the rollout and video (default: the timeline's, else 30)")
    r.add_argument("--duration", type=number_arg("--duration"), default=None, metavar="S",
                   help="seconds to simulate (default: the timeline's)")
    r.add_argument("--light", choices=tuple(LIGHTS), default="default",
                   help="lighting preset: default (key light from the upper left), frontal, "
                        "left, right, top, flat (ambient only)")
    r.add_argument("--light-azimuth", type=number_arg("--light-azimuth"), default=None,
                   metavar="DEG", help="key-light direction: degrees toward image right "
                                       "(0 = from the camera; -90..90)")
    r.add_argument("--light-elevation", type=number_arg("--light-elevation"), default=None,
                   metavar="DEG", help="key-light direction: degrees up (-90..90)")
    r.add_argument("--noise", type=number_arg("--noise"), default=0.0, metavar="SIGMA",
                   help="Gaussian image noise, standard deviation in [0, 1] intensity units "
                        "(e.g. 0.0196 = 5/255; default 0)")
    r.add_argument("--seed", type=integer_arg("--seed"), default=0, metavar="N",
                   help="seed of the image noise and of --head-motion random (default 0)")
    r.add_argument("--lossless", action="store_true",
                   help="also write video.mkv (FFV1, lossless): exact pixels for accuracy tests")
    add_face_arguments(p)
    p.set_defaults(handler=cmd_synth)


# ----------------------------------------------------------------------------- library


def write_truth(folder: Path, model, face, clip, landmark_vertices, uv, poses) -> None:
    """truth/: activations.csv, muscle_activation.csv, landmarks3d.csv, landmarks2d.csv,
    head_pose.csv."""
    folder.mkdir(parents=True, exist_ok=True)
    write_clip_tables(folder, model, face, clip)  # activations as `facejax simulate` writes them
    lv = np.asarray(landmark_vertices)
    with open(folder / "landmarks3d.csv", "w") as fh:  # every point, not only the iBUG-68
        fh.write("frame,landmark,x,y,z\n")
        for k, x in enumerate(clip.skin):
            p = x[lv]
            fh.writelines(f"{k},{i},{p[i, 0]:.9g},{p[i, 1]:.9g},{p[i, 2]:.9g}\n"
                          for i in range(len(lv)))
    with open(folder / "landmarks2d.csv", "w") as fh:
        fh.write("frame,landmark,u,v\n")
        for k, q in enumerate(uv):
            fh.writelines(f"{k},{i},{q[i, 0]:.6f},{q[i, 1]:.6f}\n" for i in range(len(lv)))
    write_head_pose_csv(folder / "head_pose.csv", poses)


def write_clip_folder(folder: Path, built, clip, spec: dict, fps: float, size, poses,
                      light=None, noise: float = 0.0, seed: int = 0, lossless: bool = False,
                      tick=None, extra_config: dict | None = None, fourcc: str = "mp4v",
                      supersample: int = 2, sheet: bool = True,
                      integrator: str = "implicit") -> dict:
    """Render ``clip`` (a :class:`facejax.face.simulation.Clip` of ``built``'s model, rolled out
    with ``integrator``) into ``folder`` (created) as ``facejax synth`` does: video.mp4 in codec
    ``fourcc`` rendered at ``supersample`` times the size per axis, contact_sheet.png with
    ``sheet``; returns the summary (also written)."""
    w, h = size
    face = built.face
    timings = {}
    folder.mkdir(parents=True, exist_ok=True)
    renderer = FaceRenderer(face, w, h, light=light, supersample=supersample)
    camera = renderer.camera
    t = time.perf_counter()
    frames = render_frames(renderer, clip.controls, clip.skin, poses, noise, seed, tick)
    timings["render_s"] = time.perf_counter() - t
    t = time.perf_counter()
    write_video(folder / "video.mp4", frames, fps=fps, fourcc=fourcc)
    if lossless:
        write_video(folder / "video.mkv", frames, fps=fps, fourcc="FFV1")
    timings["encode_s"] = time.perf_counter() - t
    n = len(frames)
    if sheet:
        pick = np.unique(np.linspace(0, n - 1, min(8, n)).round().astype(int))
        write_png(folder / "contact_sheet.png", contact_sheet(
            [frames[i] for i in pick], ncols=4,
            labels=[f"frame {i}  t = {clip.times[i]:.2f} s" for i in pick]))
    lv = P.default_landmark_vertices(face)
    uv = truth_2d(camera, clip.skin, lv, poses)
    write_truth(folder / "truth", built.model, face, clip, lv, uv, poses)
    write_json(folder / "camera.json", camera_to_json(camera))
    # The model's neutral face (the rest state under gravity, frame 0 without expression): the
    # "known model" a tracker starts from, as a real user's neutral scan would be.

    save_mesh(clip.skin[0], face.faces, folder / NEUTRAL_MESH)
    io.write_clip_json(folder / "clip.json", io.clip_metadata(
        lv, w, h, fps, n, spec, head_pose0=poses[0], noise=float(noise),
        lossless_video="video.mkv" if lossless else None))
    summary = clip_summary(built, clip, fps, integrator, dict(timings))
    rot = np.degrees(np.linalg.norm(poses[:, :3], axis=1))
    R = np.asarray(rodrigues(poses[:, :3]))
    ypr = np.degrees(np.stack([np.arcsin(np.clip(R[:, 0, 2], -1, 1)),
                               np.arctan2(-R[:, 1, 2], R[:, 2, 2]),
                               np.arctan2(-R[:, 0, 1], R[:, 0, 0])], 1))
    summary.update({
        "size": [int(w), int(h)], "noise": float(noise), "seed": int(seed),
        "points": int(len(lv)),
        "head_motion": {"max_rotation_deg": float(rot.max()),
                        "max_abs_yaw_pitch_roll_deg": np.abs(ypr).max(0).round(4).tolist(),
                        "max_translation_mm": float(np.abs(poses[:, 3:]).max() * 1e3)},
        "truth_uv_range_px": [float(uv[..., 0].min()), float(uv[..., 0].max()),
                              float(uv[..., 1].min()), float(uv[..., 1].max())],
        "videos": ["video.mp4"] + (["video.mkv"] if lossless else []),
    })
    write_json(folder / "summary.json", summary)
    cfg = {"command": "synth", "face": spec, "fps": fps, "size": [int(w), int(h)],
           "noise": float(noise), "seed": int(seed), "lossless": bool(lossless)}
    cfg.update(extra_config or {})
    cfg["versions"] = versions()
    write_json(folder / "config.json", cfg)
    return summary


# ----------------------------------------------------------------------------- command


def _validate(args):
    """Every check that needs no simulation: (spec, timeline, fps, duration, light)."""
    spec = face_spec(args)
    w, h = args.size
    lo, hi = CLIP_PX
    if not (lo <= w <= hi and lo <= h <= hi):
        raise FacejaxError(f"--size must be two integers W H in {lo}-{hi} pixels, got {w} {h}")
    if not 0.0 <= args.noise <= MAX_NOISE:
        raise FacejaxError(f"--noise must be a standard deviation in [0, {MAX_NOISE}] intensity "
                           f"units (e.g. 0.0196 for 5/255), got {args.noise:g}")
    if not 0.0 <= args.head_amplitude <= 60.0:
        raise FacejaxError(f"--head-amplitude must be in 0-60 degrees, got "
                           f"{args.head_amplitude:g}")
    if args.seed < 0:
        raise FacejaxError(f"--seed must be a non-negative integer, got {args.seed}")
    if args.fps is not None and not 0.0 < args.fps <= 1000.0:
        raise FacejaxError(f"--fps must be in (0, 1000] frames per second, got {args.fps:g}")
    if args.duration is not None and not args.duration > 0.0:
        raise FacejaxError(f"--duration must be a positive number of seconds, got "
                           f"{args.duration:g}")
    light = make_light(args.light, args.light_azimuth, args.light_elevation)
    path = Path(args.timeline)
    if not path.exists():
        raise FacejaxError(f"{path}: no such timeline file (expected a TOML timeline; format in "
                           "`facejax expressions --format`)")
    if path.is_dir():
        raise FacejaxError(f"{path}: is a directory, expected a TOML timeline file")
    tl = load_timeline(path)
    fps = args.fps or tl.fps or 30.0
    if not 0.0 < fps <= 1000.0:
        raise FacejaxError(f"{path}: fps must be in (0, 1000], got {fps:g}")
    duration = args.duration or tl.duration
    nframe = int(round(duration * fps))
    if nframe < 1:
        raise FacejaxError(f"--duration {duration:g} s at {fps:g} fps gives no frame")
    if nframe > MAX_FRAMES:
        raise FacejaxError(f"--duration {duration:g} s at {fps:g} fps gives {nframe} frames; "
                           f"at most {MAX_FRAMES} are simulated")
    return spec, tl, fps, duration, light


def cmd_synth(args) -> int:
    spec, tl, fps, duration, light = _validate(args)
    out = Path(args.out)
    check_out(out, "synth", args.force)
    console = Console(stderr=True)
    t0 = time.perf_counter()
    timings = {}
    with progress(console) as prog:
        task = prog.add_task("building face, lattice, muscles", total=None)
        b = build(spec)
        timings["build_s"] = sum(b.times.values())
        prog.update(task, total=1, completed=1)
        nframe = int(round(duration * fps))
        task = prog.add_task(f"rollout, {nframe} frames", total=nframe)
        t = time.perf_counter()
        clip = simulate_clip(b.model, tl, fps, duration,
                             on_chunk=lambda n: prog.advance(task, n))
        timings["rollout_s"] = time.perf_counter() - t
        poses = head_motion(args.head_motion, args.head_amplitude, clip.times, args.seed,
                            duration)
        with results_folder(out, "synth", args.force) as tmp:
            task = prog.add_task("rendering", total=len(clip.times))
            summary = write_clip_folder(
                tmp, b, clip, spec, fps, args.size, poses, light, args.noise, args.seed,
                args.lossless, tick=lambda: prog.advance(task),
                extra_config={
                    "duration": duration, "head_motion": args.head_motion,
                    "head_amplitude_deg": args.head_amplitude,
                    "light": {"preset": args.light, "azimuth_deg": args.light_azimuth,
                              "elevation_deg": args.light_elevation},
                    "timeline": {"source": tl.source, "times": tl.times.tolist(),
                                 "easing": list(tl.easing)}})
            timings.update(summary["timings_s"])
            timings["total_s"] = time.perf_counter() - t0
            summary["timings_s"] = {k: round(v, 4) for k, v in timings.items()}
            summary["realtime_factor"] = summary["simulated_s"] / max(timings["rollout_s"], 1e-9)

            write_json(tmp / "summary.json", summary)
    console.print(f"{len(clip.times)} frames ({args.size[0]}x{args.size[1]}, {fps:g} fps), head "
                  f"motion {args.head_motion}, noise {args.noise:g}; rollout "
                  f"{timings['rollout_s']:.1f} s, render {timings['render_s']:.1f} s")
    print(f"results: {out}")
    return 0
