"""``facejax synth``: synthetic face videos with their ground truth (for tracking and fitting).

``facejax synth TIMELINE.toml --out DIR [--head-motion none|nod|shake|turn|random]
[--head-amplitude DEG] [--noise SIGMA] [--size W H] [--fps F] [--duration S] [--light NAME]
[--light-azimuth DEG] [--light-elevation DEG] [--level N | --mesh ...] [--seed N] [--lossless]``
simulates the timeline (format: :mod:`facejax.face.expressions`), renders every frame (texture, eyes
following the gaze controls, the rigid head motion folded into the camera), adds Gaussian image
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

Head motion (about the face-frame origin, the jaw-hinge midpoint; amplitude A degrees):
``nod`` pitch (rx) A sin(2 pi t / 1.5 s); ``shake`` yaw (ry) A sin(2 pi t / 1.5 s); ``turn`` one
slow yaw cycle over the clip, A sin(2 pi t / duration); ``random`` smooth random rotations about
every axis (yaw up to A, pitch 0.6 A, roll 0.3 A) and translations (up to 4 mm x A / 15 deg),
each a sum of three seeded sinusoids of periods 0.8-4 s. Image noise: N(0, sigma) in [0, 1]
intensity units on every channel of every pixel (seeded), then rounded to 8 bits.

The folder is built beside ``--out`` and renamed onto it when complete.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from facejax.app.outputs import integer_arg, number_arg
from facejax.errors import FacejaxError

DEFAULT_OUT = "results/synth"
HEAD_MOTIONS = ("none", "nod", "shake", "turn", "random")
OSCILLATION_PERIOD_S = 1.5  # nod and shake
# Key-light presets: (azimuth, elevation) degrees of the key light seen from the face (azimuth
# toward image right, elevation up; (0, 0) = from the camera), and fill/ambient levels.
LIGHTS = {
    "default": None,  # facejax.render.raster.Light() as is: key from the upper left
    "frontal": {"azimuth": 0.0, "elevation": 10.0},
    "left": {"azimuth": -55.0, "elevation": 20.0},
    "right": {"azimuth": 55.0, "elevation": 20.0},
    "top": {"azimuth": 0.0, "elevation": 60.0},
    "flat": {"flat": True},
}
MAX_NOISE = 0.5


# ----------------------------------------------------------------------------- registration


NEUTRAL_MESH = "face_neutral.ply"  # read by facejax track beside clip.json


def register(subparsers) -> None:
    from facejax.app.commands.face import add_face_arguments

    p = subparsers.add_parser(
        "synth", help="render a synthetic face clip with its ground truth",
        description="Simulate a keyframed timeline (TOML; format in `facejax expressions "
                    "--format`), render it with rigid head motion, lighting and image noise, and "
                    "write video.mp4, camera.json, clip.json and truth/ (activations, 3D and 2D "
                    "landmarks, head pose): a clip folder `facejax track` reads.")
    p.add_argument("timeline", metavar="TIMELINE", help="a timeline TOML file")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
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


def head_motion(kind: str, amplitude_deg: float, times, seed: int = 0,
                duration: float | None = None) -> np.ndarray:
    """(nframe, 6) head poses ``rx, ry, rz, tx, ty, tz`` (rad, m) at ``times`` (s).

    Smooth sinusoids (see the module docstring); every kind starts at the identity pose at t = 0
    (``random`` too: its sinusoids are offset so that frame 0 is the identity).
    """
    t = np.asarray(times, dtype=float)
    poses = np.zeros((len(t), 6))
    a = math.radians(amplitude_deg)
    if kind == "none" or a == 0.0 and kind != "random":
        return poses
    if kind == "nod":
        poses[:, 0] = a * np.sin(2 * np.pi * t / OSCILLATION_PERIOD_S)
    elif kind == "shake":
        poses[:, 1] = a * np.sin(2 * np.pi * t / OSCILLATION_PERIOD_S)
    elif kind == "turn":
        span = duration if duration else (t[-1] - t[0] if len(t) > 1 else 1.0)
        poses[:, 1] = a * np.sin(2 * np.pi * (t - t[0]) / max(span, 1e-9))
    elif kind == "random":
        rng = np.random.default_rng(seed)
        scale = np.array([0.6 * a, a, 0.3 * a, *(0.004 * amplitude_deg / 15.0,) * 3])
        for j in range(6):
            period = rng.uniform(0.8, 4.0, 3)
            phase = rng.uniform(0, 2 * np.pi, 3)
            w = rng.uniform(0.5, 1.0, 3)
            w /= w.sum()
            s = (w[:, None] * (np.sin(2 * np.pi * t[None] / period[:, None] + phase[:, None])
                               - np.sin(phase[:, None]))).sum(0)
            poses[:, j] = scale[j] * s / 2.0  # |s| <= 2: stays within the scale
    else:
        raise FacejaxError(f"--head-motion must be one of {', '.join(HEAD_MOTIONS)}, got {kind!r}")
    return poses


def make_light(preset: str = "default", azimuth: float | None = None,
               elevation: float | None = None):
    """A :class:`facejax.render.raster.Light` from a preset and an optional key-light direction."""
    from facejax.render.raster import Light

    if preset not in LIGHTS:
        raise FacejaxError(f"--light must be one of {', '.join(LIGHTS)}, got {preset!r}")
    p = LIGHTS[preset] or {}
    if p.get("flat"):
        if azimuth is not None or elevation is not None:
            raise FacejaxError("--light flat has no key light: drop --light-azimuth/"
                               "--light-elevation")
        return Light(intensity=0.0, fill=0.0, ambient=1.0, specular=0.0)
    az = azimuth if azimuth is not None else p.get("azimuth")
    el = elevation if elevation is not None else p.get("elevation")
    if az is None and el is None:
        return Light()
    base = Light()
    d = np.asarray(base.direction, float)
    az0 = math.degrees(math.atan2(d[0], -d[2]))
    el0 = math.degrees(math.atan2(-d[1], math.hypot(d[0], d[2])))
    az = az0 if az is None else az
    el = el0 if el is None else el
    for opt, v in (("--light-azimuth", az), ("--light-elevation", el)):
        if not -90.0 <= v <= 90.0:
            raise FacejaxError(f"{opt} must be in -90..90 degrees, got {v:g}")
    a, e = math.radians(az), math.radians(el)
    # Camera coordinates: x right, y down, z forward; the direction points toward the light.
    direction = (math.sin(a) * math.cos(e), -math.sin(e), -math.cos(a) * math.cos(e))
    return Light(direction=direction)


def add_noise(frame: np.ndarray, sigma: float, rng) -> np.ndarray:
    """``frame`` (uint8) + N(0, sigma) in [0, 1] units, rounded and clipped to uint8."""
    if sigma <= 0:
        return frame
    f = frame.astype(np.float64) + rng.normal(0.0, 255.0 * sigma, frame.shape)
    return np.clip(np.rint(f), 0, 255).astype(np.uint8)


def truth_2d(camera, skin: np.ndarray, landmark_vertices, poses) -> np.ndarray:
    """(nframe, n, 2) pixels: the landmark vertices of every frame through camera and pose."""
    from facejax.render.camera import posed_camera, project

    lv = np.asarray(landmark_vertices)
    return np.stack([np.asarray(project(posed_camera(camera, p[:3], p[3:]), x[lv]), float)
                     for x, p in zip(skin, poses, strict=True)])


def visibility(camera, face, skin: np.ndarray, landmark_vertices, poses) -> np.ndarray:
    """(nframe, n) bool: landmark vertices the renderer sees (not behind the face)."""
    from facejax.render.camera import posed_camera
    from facejax.render.raster import Mesh, Renderer

    lv = np.asarray(landmark_vertices)
    out = []
    for x, p in zip(skin, poses, strict=True):
        r = Renderer(posed_camera(camera, p[:3], p[3:]))
        out.append(r.visible([Mesh(x, face.faces)], x[lv]))
    return np.stack(out)


def render_frames(renderer, controls: np.ndarray, skin: np.ndarray, poses: np.ndarray,
                  noise: float = 0.0, seed: int = 0, tick=None) -> list[np.ndarray]:
    """Render every frame (gaze from the controls, head pose folded into the camera) + noise."""
    from facejax.face.controls import CONTROL_NAMES

    gi = CONTROL_NAMES.index("gaze_yaw")
    gp = CONTROL_NAMES.index("gaze_pitch")
    rng = np.random.default_rng([seed, 1])
    frames = []
    for k, x in enumerate(skin):
        img = renderer.render(x, gaze=(controls[k, gi], controls[k, gp]),
                              head_pose=(poses[k, :3], poses[k, 3:]))
        frames.append(add_noise(np.ascontiguousarray(img), noise, rng))
        if tick is not None:
            tick()
    return frames


def write_truth(folder: Path, model, face, clip, landmark_vertices, uv, poses) -> None:
    """truth/: activations.csv, muscle_activation.csv, landmarks3d.csv, landmarks2d.csv,
    head_pose.csv."""
    from facejax.app.commands.simulate import write_clip_tables
    from facejax.vision.tracks_io import write_head_pose_csv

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
    from facejax.app.commands.simulate import clip_summary
    from facejax.app.outputs import versions, write_png
    from facejax.atomic import write_json
    from facejax.render.camera import camera_to_json, rodrigues
    from facejax.render.raster import contact_sheet
    from facejax.render.scene import FaceRenderer
    from facejax.vision import track as T
    from facejax.vision import tracks_io as io
    from facejax.vision.video import write_video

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
    lv = T.default_landmark_vertices(face)
    uv = truth_2d(camera, clip.skin, lv, poses)
    write_truth(folder / "truth", built.model, face, clip, lv, uv, poses)
    write_json(folder / "camera.json", camera_to_json(camera))
    # The model's neutral face (the rest state under gravity, frame 0 without expression): the
    # "known model" a tracker starts from, as a real user's neutral scan would be.
    from facejax.mesh import save_mesh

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


def simulate_clip(built, timeline, fps: float, duration: float, on_chunk=None):
    """The rollout of ``timeline`` on ``built.model`` (implicit Euler at the frame step)."""
    from facejax.face.simulation import rollout_timeline

    try:
        return rollout_timeline(built.model, timeline, fps, duration, "implicit",
                                on_chunk=on_chunk)
    except (RuntimeError, ValueError) as err:
        from facejax.app.outputs import diverged

        raise diverged(err) from None


# ----------------------------------------------------------------------------- command


def _validate(args):
    """Every check that needs no simulation: (spec, timeline, fps, duration, light)."""
    from facejax.app.commands.face import face_spec
    from facejax.face.expressions import load_timeline

    spec = face_spec(args)
    w, h = args.size
    if not (64 <= w <= 4096 and 64 <= h <= 4096):
        raise FacejaxError(f"--size must be two integers W H in 64-4096 pixels, got {w} {h}")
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
    if nframe > 100_000:
        raise FacejaxError(f"--duration {duration:g} s at {fps:g} fps gives {nframe} frames "
                           "(at most 100000)")
    return spec, tl, fps, duration, light


def cmd_synth(args) -> int:
    from rich.console import Console

    from facejax.app.commands.face import build
    from facejax.app.outputs import check_out, progress
    from facejax.atomic import atomic_path

    spec, tl, fps, duration, light = _validate(args)
    out = Path(args.out)
    check_out(out, args.force)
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
        clip = simulate_clip(b, tl, fps, duration, on_chunk=lambda n: prog.advance(task, n))
        timings["rollout_s"] = time.perf_counter() - t
        poses = head_motion(args.head_motion, args.head_amplitude, clip.times, args.seed,
                            duration)
        with atomic_path(out) as tmp:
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
            from facejax.atomic import write_json

            write_json(tmp / "summary.json", summary)
    console.print(f"{len(clip.times)} frames ({args.size[0]}x{args.size[1]}, {fps:g} fps), head "
                  f"motion {args.head_motion}, noise {args.noise:g}; rollout "
                  f"{timings['rollout_s']:.1f} s, render {timings['render_s']:.1f} s")
    print(f"results: {out}")
    return 0
