"""``facejax simulate`` and ``facejax expressions``: muscle-driven expressions, rendered.

``facejax simulate --expression NAME | --timeline FILE [--level N] [--fps F] [--duration S]
[--yaw DEG] [--pitch DEG] [--show-landmarks] [--out DIR]`` rolls the face out under the controls
of a preset expression (neutral → the expression over 0.4 s, then held) or of a keyframed
timeline (format: :mod:`facejax.face.expressions`) and writes a results folder:

  video.mp4          the rendered face (texture, eyes following the gaze), frontal or seen
                     turned (--yaw, --pitch), with the visible landmarks (--show-landmarks)
  contact_sheet.png  eight frames in a grid
  activations.csv    frame,time,<control names>: the commanded controls of every frame
  muscle_activation.csv  frame,time,<muscles>: activations after activation dynamics
  landmarks3d.csv    frame,landmark,x,y,z: iBUG-68 points (ids 0-67), face frame, m
  face_final.glb/.obj  the final skin with its texture
  summary.json       model figures, displacement statistics, wall times
  config.json        what was run (face, timeline, integrator, versions)

The folder is built beside ``--out`` and renamed onto it when complete (see ``facejax demo``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from facejax.app.args import (
    add_face_arguments,
    check_image_px,
    face_spec,
    out_path,
    positive_number,
)
from facejax.app.outputs import check_out, results_folder, versions, write_png
from facejax.app.progress import progress, rollout_integrator
from facejax.atomic import write_json
from facejax.config.choices import INTEGRATORS, MAX_FRAMES
from facejax.errors import FacejaxError
from facejax.face import expressions as X
from facejax.face.build import build, figures
from facejax.face.controls import CONTROL_NAMES, dict_from_vector
from facejax.face.expressions import EXPRESSIONS, expression_timeline, load_timeline
from facejax.face.simulation import divergence_error, make_integrator, rollout_timeline
from facejax.mesh import save_mesh
from facejax.render.raster import contact_sheet, overlay_points
from facejax.render.scene import FaceRenderer, view_pose
from facejax.vision.video import write_video

DEFAULT_OUT = "results/simulate"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="simulate an expression or a timeline and render it",
        description="Roll the face out under a preset expression (--expression) or a keyframed "
                    "timeline TOML (--timeline; format in `facejax expressions --format`) and "
                    "write video.mp4, contact_sheet.png, activations.csv, landmarks3d.csv, the "
                    "final mesh (GLB, OBJ) and summary.json.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--expression", choices=sorted(EXPRESSIONS), metavar="NAME",
                     help=f"a preset: {', '.join(EXPRESSIONS)}")
    src.add_argument("--timeline", metavar="FILE", help="a timeline TOML file")
    p.add_argument("--intensity", type=positive_number("--intensity"), default=1.0,
                   help="scale of the --expression preset, 0-1 (default 1)")
    add_face_arguments(p)
    p.add_argument("--fps", type=positive_number("--fps"), default=None, metavar="F",
                   help="frame rate of the rollout and video (default: the timeline's, else 30)")
    p.add_argument("--duration", type=positive_number("--duration"), default=None, metavar="S",
                   help="seconds to simulate (default: the timeline's; 1.0 for --expression)")
    p.add_argument("--integrator", choices=INTEGRATORS,
                   default="implicit",
                   help="implicit Euler at the frame step (default); reduced: the same in the "
                        "face's reduced subspace, real time on level 1 (its basis is built "
                        "and cached on first use, minutes); or explicit Euler at the stable "
                        "step")
    p.add_argument("--size", type=int, default=512, metavar="PX",
                   help="video width and height, pixels (default 512)")
    p.add_argument("--yaw", type=float, default=0.0, metavar="DEG",
                   help="view the head turned by DEG degrees about the vertical axis (-90 to "
                        "90; positive: toward the subject's left; default 0, frontal)")
    p.add_argument("--pitch", type=float, default=0.0, metavar="DEG",
                   help="and tilted by DEG degrees (-60 to 60; positive: chin up)")
    p.add_argument("--show-landmarks", action="store_true",
                   help="draw the 68 iBUG landmarks on the video and contact sheet")
    p.add_argument("--out", type=out_path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"results folder (default {DEFAULT_OUT})")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it is not a facejax results folder")
    p.set_defaults(handler=cmd_simulate)

    e = subparsers.add_parser(
        "expressions", help="list the expression presets, action units and control names",
        description="List the expression presets (EMFACS prototypes as action units), the FACS "
                    "action units with the muscles they drive, and every control name.")
    e.add_argument("--json", action="store_true", help="print a JSON object")
    e.add_argument("--format", action="store_true", help="print the timeline file format")
    e.set_defaults(handler=cmd_expressions)


def cmd_expressions(args) -> int:
    if args.format:
        print("Timelines" + X.__doc__.split("**Timelines**", 1)[1].rstrip())
        return 0
    info = X.describe()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    con = Console()
    t = Table(title="expressions (EMFACS prototypes)")
    t.add_column("name")
    t.add_column("action units (intensity)")
    for name, aus in info["expressions"].items():
        t.add_row(name, ", ".join(f"{k} {v:g}" for k, v in aus.items()) or "-")
    con.print(t)
    t = Table(title="FACS action units")
    for c in ("AU", "name", "controls (weight)"):
        t.add_column(c)
    for au, d in info["action_units"].items():
        t.add_row(au, d["name"], ", ".join(f"{k} {v:g}" for k, v in d["controls"].items()))
    con.print(t)
    con.print("[bold]controls[/bold] (_l/_r: subject's left/right): " + ", ".join(info["controls"]))
    return 0


def _timeline(args):
    if args.expression is not None:
        if args.intensity > 1:
            raise FacejaxError(f"--intensity must be in [0, 1], got {args.intensity}")
        tl = expression_timeline(args.expression, args.intensity, args.duration or 1.0)
    else:
        tl = load_timeline(args.timeline)
    fps = args.fps or tl.fps or 30.0
    duration = args.duration or tl.duration
    return tl, fps, duration


def cmd_simulate(args) -> int:
    spec = face_spec(args)
    check_image_px("--size", args.size)
    for name, value, limit in (("--yaw", args.yaw, 90.0), ("--pitch", args.pitch, 60.0)):
        if not -limit <= value <= limit:  # (NaN fails too)
            raise FacejaxError(f"{name} must be in [-{limit:g}, {limit:g}] degrees, got {value}")
    tl, fps, duration = _timeline(args)
    if fps > 1000:
        raise FacejaxError(f"--fps must be in (0, 1000], got {fps}")
    nframe = int(round(duration * fps))
    if nframe < 1:
        raise FacejaxError(f"--duration {duration} s at {fps} fps gives no frame")
    if nframe > MAX_FRAMES:
        raise FacejaxError(f"--duration {duration:g} s at {fps:g} fps gives {nframe} frames; "
                           f"at most {MAX_FRAMES} are simulated")
    out = Path(args.out)
    check_out(out, "simulate", args.force)
    console = Console()
    timings = {}
    t0 = time.perf_counter()
    with progress(console) as prog:
        task = prog.add_task("building face, lattice, muscles", total=None)
        b = build(spec)
        timings["build_s"] = sum(b.times.values())
        prog.update(task, total=1, completed=1)
        integrator = rollout_integrator(
            prog, b.model, args.integrator,
            lambda tick: make_integrator(b.model, args.integrator, fps, on_progress=tick))
        task = prog.add_task(f"rollout ({args.integrator}), {nframe} frames", total=nframe)
        t = time.perf_counter()
        try:
            clip = rollout_timeline(b.model, tl, fps, duration, integrator,
                                    on_chunk=lambda n: prog.advance(task, n))
        except (RuntimeError, ValueError) as err:
            raise divergence_error(err) from None
        timings["rollout_s"] = time.perf_counter() - t
        with results_folder(out, "simulate", args.force) as tmp:
            task = prog.add_task("rendering", total=len(clip.times))
            t = time.perf_counter()
            view = None
            if args.yaw or args.pitch:
                view = view_pose(b.face, args.yaw, args.pitch)
            write_clip_media(tmp, b.face, clip, fps, args.size, lambda: prog.advance(task),
                             title=tl.source, landmarks=args.show_landmarks, head_pose=view)
            timings["render_s"] = time.perf_counter() - t
            write_clip_tables(tmp, b.model, b.face, clip)
            timings["total_s"] = time.perf_counter() - t0
            summary = clip_summary(b, clip, fps, args.integrator, timings)
            write_json(tmp / "summary.json", summary)
            write_json(tmp / "config.json", {
                "command": "simulate", "face": spec, "fps": fps, "duration": duration,
                "integrator": args.integrator, "size": args.size,
                "view_deg": {"yaw": args.yaw, "pitch": args.pitch},
                "show_landmarks": args.show_landmarks,
                "timeline": {"source": tl.source, "times": tl.times.tolist(),
                             "easing": list(tl.easing),
                             "keyframes": [_nonzero(v) for v in tl.values]},
                "versions": versions()})
    d = summary["displacement_mm"]
    console.print(f"{nframe} frames in {timings['rollout_s']:.1f} s "
                  f"(real-time factor {summary['realtime_factor']:.3g}); peak skin displacement "
                  f"{d['max']:.2f} mm")
    print(f"results: {out}")
    return 0


def _nonzero(vec) -> dict:
    return {k: round(v, 6) for k, v in dict_from_vector(vec).items() if abs(v) > 1e-12}


def write_clip_tables(folder: Path, model, face, clip) -> None:
    """activations.csv, muscle_activation.csv, landmarks3d.csv of a clip."""
    with open(folder / "activations.csv", "w") as fh:
        fh.write("frame,time," + ",".join(CONTROL_NAMES) + "\n")
        for k, (t, v) in enumerate(zip(clip.times, clip.controls, strict=True)):
            fh.write(f"{k},{t:.6f}," + ",".join(f"{x:.6g}" for x in v) + "\n")
    with open(folder / "muscle_activation.csv", "w") as fh:
        fh.write("frame,time," + ",".join(model.muscles.names) + "\n")
        for k, (t, v) in enumerate(zip(clip.times, clip.activation, strict=True)):
            fh.write(f"{k},{t:.6f}," + ",".join(f"{x:.6g}" for x in v) + "\n")
    ib = face.ibug68
    with open(folder / "landmarks3d.csv", "w") as fh:
        fh.write("frame,landmark,x,y,z\n")
        for k, x in enumerate(clip.skin):
            p = x[ib]
            fh.writelines(f"{k},{i},{p[i, 0]:.9g},{p[i, 1]:.9g},{p[i, 2]:.9g}\n"
                          for i in range(68))


def write_clip_media(folder: Path, face, clip, fps: float, size: int, tick, title: str = "",
                     sheet_frames=None, sheet_labels=None, fourcc: str = "mp4v",
                     supersample: int = 2, landmarks: bool = False, video: bool = True,
                     sheet: bool = True, meshes=("obj", "glb"), head_pose=None) -> None:
    """video.mp4 (with ``video``: codec ``fourcc``, rendered at ``supersample`` times the size
    per axis; ``landmarks`` draws the iBUG-68 points; ``head_pose`` (rvec, tvec) views the head
    posed, e.g. :func:`facejax.render.scene.view_pose`), contact_sheet.png (with ``sheet``) and the
    final mesh in each of the formats ``meshes`` (face_final.obj/.glb/.ply) of a clip."""
    gi = CONTROL_NAMES.index("gaze_yaw")
    renderer = FaceRenderer(face, size, size, supersample=supersample)
    frames = []
    for k, skin in enumerate(clip.skin if video or sheet else ()):
        img = np.ascontiguousarray(renderer.render(skin, gaze=clip.controls[k, gi:gi + 2],
                                                   head_pose=head_pose))
        if landmarks:
            points = skin[face.ibug68]
            # Turned, the head hides some of its landmarks. (Seen frontally, the jawline's are
            # on the silhouette edge-on, where a depth test can call them hidden: all drawn.)
            seen = None if head_pose is None else renderer.visible(skin, points, head_pose)
            img = overlay_points(img, renderer.project(points, head_pose), (20, 160, 40),
                                 mask=seen)
        cv2.putText(img, f"t = {clip.times[k]:.2f} s", (10, size - 12),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (40, 40, 40), 1, cv2.LINE_AA)
        frames.append(img)
        tick()
    if video:
        write_video(folder / "video.mp4", frames, fps=fps, fourcc=fourcc)
    n = len(frames)
    if sheet:
        pick = (np.asarray(sheet_frames) if sheet_frames is not None
                else np.unique(np.linspace(0, n - 1, min(8, n)).round().astype(int)))
        labels = sheet_labels or [f"frame {i}  t = {clip.times[i]:.2f} s" for i in pick]
        write_png(folder / "contact_sheet.png",
                  contact_sheet([frames[i] for i in pick], ncols=4, labels=labels))
    final = clip.skin[-1]
    for ext in meshes:
        save_mesh(final, face.faces, folder / f"face_final.{ext}", uv=face.uv,
                  texture=face.texture)


def clip_summary(b, clip, fps: float, integrator: str, timings: dict) -> dict:
    d = np.linalg.norm(clip.skin - clip.skin[0], axis=2) * 1e3
    peak = np.abs(clip.controls).max(0)
    sim_s = float(clip.times[-1] - clip.times[0])
    return {
        "model": figures(b), "frames": int(len(clip.times)), "fps": fps,
        "integrator": integrator, "simulated_s": sim_s,
        "realtime_factor": sim_s / max(timings.get("rollout_s", 0.0), 1e-9),
        "displacement_mm": {"max": float(d.max()), "mean_final": float(d[-1].mean()),
                            "max_final": float(d[-1].max())},
        "peak_controls": {k: v for k, v in dict_from_vector(peak).items() if v > 0},
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
    }
