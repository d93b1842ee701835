"""``facejax info`` and ``facejax demo``: the face model's figures; gravity and the expressions.

``facejax demo`` drops the face's soft tissue under gravity with the skull held fixed
(implicit Euler at the frame step ``1/fps``, rolled out in chunks of frames so that progress can
be shown), solves the static equilibrium for comparison, then, from that neutral face, rolls
out the onset of each of the six basic expressions (muscle-driven, implicit Euler at
``1/expression_fps``), and writes a results folder:

  config.json          everything needed to reproduce the run (face, tissue, integrator, versions)
  summary.json         model figures, sag statistics (mm), landmark sag, wall times
  landmarks3d.csv      frame,time,landmark,x,y,z: the iBUG-68 points at every frame (m, face frame)
  sag.png              equilibrium skin sag over the face (front and profile, colour bar in mm)
  sag_curve.png        max / mean skin sag against time, equilibrium values dashed
  video.mp4            the six basic expressions in turn (their onsets, then held)
  contact_sheet.png    neutral and the six expressions, one cell each
  gravity.mp4          the textured skin beside the skin coloured by its sag
  gravity_sheet.png    frames of the gravity video
  face_final.obj/.glb  the final skin with its texture (the OBJ with .mtl and .png beside it)
  preview_*.png        shaded previews of the final skin (facejax.mesh.preview)
  inverse/             a smile with hidden activations: clip/, tracking/, fit/ (not with --no-fit)
  real/                a real person's video tracked and fitted (--video FILE, else the sample
                       clip of ../shared/data/real/ when it is there): facejax fit's files

The folder is written as :mod:`facejax.app.outputs` describes: complete or not at all, and an
existing ``--out`` replaced only when it is an earlier demo's results (or with ``--force``).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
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
    number_arg,
    out_path,
    positive_number,
)
from facejax.app.commands.fit import fit_into, inverse_demo
from facejax.app.commands.track import check_video
from facejax.app.outputs import (
    check_out,
    compiled,
    results_folder,
    scale,
    versions,
    write_png,
)
from facejax.app.progress import progress
from facejax.atomic import write_json
from facejax.config.choices import MAX_FRAMES
from facejax.errors import FacejaxError
from facejax.face.build import build, figures
from facejax.face.expressions import BASIC_EXPRESSIONS, expression_timeline
from facejax.face.integrate import (
    ImplicitEuler,
    check_time_step,
    constant_controls,
    equilibrium,
    simulate,
)
from facejax.face.model import Controls, FaceState, skin_positions
from facejax.face.simulation import chunk_length, divergence_error, rollout_timeline
from facejax.mesh import save_mesh
from facejax.mesh.preview import write_previews
from facejax.plotting import pyplot
from facejax.render.camera import frontal_camera
from facejax.render.raster import Mesh, Renderer, contact_sheet
from facejax.render.scene import FaceRenderer, eye_meshes
from facejax.vision.video import write_video

DEFAULT_OUT = "results/demo"
# A real person's clip the demo fits when the project's shared data is beside the checkout.
SAMPLE_VIDEO = Path(__file__).resolve().parents[4] / "shared" / "data" / "real" / "single_face.mp4"
# Named landmarks whose sag the demo reports (those the face has).
SAG_LANDMARKS = (
    "pronasale", "subnasale", "labrale_superius", "stomion", "labrale_inferius", "cheilion_l",
    "cheilion_r", "pogonion", "gnathion", "menton", "malar_l", "malar_r", "gonion_l", "gonion_r",
    "nasion", "glabella",
)
CMAP = "viridis"


# ----------------------------------------------------------------------------- info


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def figures_table(fig: dict, title: str):
    t = Table(title=title, show_header=True, header_style="bold")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    th = fig["tissue_thickness_mm"]
    rows = [
        ("face", fig["face"]),
        ("Loop level", fig["level"]),
        ("surface vertices / triangles", f"{fig['surface_vertices']:,} / {fig['triangles']:,}"),
        ("landmarks", f"{fig['landmarks']} (iBUG-68: {_fmt(fig['ibug68'])})"),
        ("nodes (free + bone)", f"{fig['nodes']:,} ({fig['free_nodes']:,} + "
                                f"{fig['bone_nodes']:,})"),
        ("free coordinates", f"{fig['free_coordinates']:,}"),
        ("springs", f"{fig['springs']:,}"),
        ("elements (prisms)", f"{fig['elements']:,}"),
        ("tissue layers", f"{fig['layers']}: {', '.join(fig['layer_names'])}"),
        ("layer moduli", ", ".join(f"{v / 1e3:g} kPa" for v in fig["layer_modulus_pa"])),
        ("tissue thickness min / median / max",
         f"{th['min']:.1f} / {th['median']:.1f} / {th['max']:.1f} mm"),
        ("thinned vertices", f"{fig['thinned_vertices']:,}"),
        ("stiffness error: springs / with transverse shear",
         f"{fig['spring_fit_error']:.3f} / {fig['stiffness_error']:.3f}"),
        ("mean edge length", f"{fig['mean_edge_mm']:.2f} mm"),
        ("face height (nasion-gnathion)",
         "-" if fig["face_height_m"] is None else f"{fig['face_height_m'] * 1e3:.1f} mm"),
        ("soft-tissue mass", f"{fig['total_mass_kg'] * 1e3:.1f} g"),
        ("stable explicit time step", f"{fig['stable_dt_s'] * 1e6:.2f} µs"),
        ("dtype", fig["dtype"]),
    ]
    for k, v in rows:
        t.add_row(k, str(v))
    return t


# ----------------------------------------------------------------------------- registration


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "info", help="build a face model and print its figures",
        description="Build the face, its tissue lattice and model, and print their figures "
                    "(vertices, nodes, springs, prisms, mass, stable time step).")
    add_face_arguments(p)
    p.add_argument("--json", action="store_true", help="print only a JSON object")
    p.set_defaults(handler=cmd_info)

    d = subparsers.add_parser(
        "demo", help="gravity sag and the six basic expressions, written to a results folder",
        description="Drop the face's soft tissue under gravity with the skull fixed (implicit "
                    "Euler at the frame step 1/fps), solve the static equilibrium, then simulate "
                    "the onset of each of the six basic expressions from it, and write "
                    "config.json, summary.json, landmarks3d.csv, sag plots, the expressions' "
                    "video and contact sheet, the gravity video, the final mesh (OBJ, GLB) and "
                    "previews. The folder is built "
                    "beside --out and renamed onto it on success; an existing --out is replaced "
                    "only if it is empty or an earlier facejax results folder (else pass "
                    "--force).")
    d.add_argument("--out", type=out_path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"results folder (default {DEFAULT_OUT})")
    add_face_arguments(d)
    d.add_argument("--duration", type=number_arg("--duration"), default=1.0, metavar="S",
                   help="simulated time, s (default 1.0)")
    d.add_argument("--fps", type=number_arg("--fps"), default=30.0, metavar="F",
                   help="frames per second of the rollout and the video; the time step is 1/F "
                        "(default 30)")
    d.add_argument("--expression-duration", type=positive_number("--expression-duration"),
                   default=0.5, metavar="S",
                   help="seconds simulated for each basic expression's onset (default 0.5)")
    d.add_argument("--expression-fps", type=positive_number("--expression-fps"), default=15.0,
                   metavar="F", help="frame rate of the expression rollouts (default 15)")
    d.add_argument("--size", type=int, default=480, metavar="PX",
                   help="height and width of each video panel, pixels (default 480)")
    d.add_argument("--no-fit", action="store_true",
                   help="skip the inverse demo (synthesize a smile with hidden truth, track "
                        "it, recover its activations by gradient fitting: inverse/)")
    d.add_argument("--video", metavar="FILE",
                   help="also track and fit this video of a real person (real/; default: "
                        f"{SAMPLE_VIDEO.name} of ../shared/data/real/ when it is there)")
    d.add_argument("--force", action="store_true",
                   help="replace --out even if it is not a facejax results folder")
    d.set_defaults(handler=cmd_demo)


# ----------------------------------------------------------------------------- info


def _err_console():
    return Console(stderr=True)


def cmd_info(args) -> int:
    spec = face_spec(args)
    with _err_console().status("building the face model", spinner="dots"):
        b = build(spec)
    fig = figures(b)
    if args.json:
        print(json.dumps(fig, indent=2))
        return 0
    Console().print(figures_table(fig, f"facejax face model: {fig['face']}"))
    return 0


# ----------------------------------------------------------------------------- demo


def cmd_demo(args) -> int:
    spec = face_spec(args)
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise FacejaxError(f"--duration must be a positive number of seconds, got {args.duration}")
    if not (math.isfinite(args.fps) and 0 < args.fps <= 1000):
        raise FacejaxError(f"--fps must be in (0, 1000], got {args.fps}")
    check_image_px("--size", args.size)
    nframe = int(round(args.duration * args.fps))
    if nframe < 1:
        raise FacejaxError(
            f"--duration {args.duration} s at --fps {args.fps} gives no frame; make it at least "
            f"{1 / args.fps:.3g} s")
    if nframe > MAX_FRAMES:
        raise FacejaxError(f"--duration {args.duration:g} s at --fps {args.fps:g} is {nframe} "
                           f"frames; at most {MAX_FRAMES} are simulated")
    video = Path(args.video) if args.video else (SAMPLE_VIDEO if SAMPLE_VIDEO.is_file()
                                                    else None)
    if video is not None:
        check_video(video)
    out = Path(args.out)
    check_out(out, "demo", args.force)
    dt = 1.0 / args.fps
    t_start = time.perf_counter()
    console = Console()
    timings: dict[str, float | None] = {}

    with progress(console) as prog:
        task = prog.add_task("building face, lattice and model", total=None)
        b = build(spec)
        timings["build_s"] = sum(b.times.values())
        timings.update({f"build_{k}": v for k, v in b.times.items()})
        model = b.model
        fig = figures(b)
        prog.update(task, total=1, completed=1)

        integ = ImplicitEuler(dt)
        check_time_step(model, integ)
        controls = Controls.zeros(model)

        chunk = chunk_length(nframe)
        ctrl = constant_controls(controls, chunk)
        state = FaceState.rest(model)
        task = prog.add_task("compiling the rollout", total=None)
        # Every chunk has the same length, so the rollout compiles once (None: it could not be
        # compiled ahead of time and the first chunk's time includes its compilation).
        step_fn, timings["compile_s"] = compiled(simulate, model, state, ctrl, integ)
        prog.update(task, total=1, completed=1)

        skin0 = np.asarray(skin_positions(model, model.rest), np.float64)
        frames = [skin0]
        times = [0.0]
        task = prog.add_task(f"rollout, {nframe} frames of {dt * 1e3:.1f} ms", total=nframe)
        t = time.perf_counter()
        try:
            for _ in range(nframe // chunk):
                state, traj = step_fn(model, state, ctrl, integ)
                frames.extend(np.asarray(skin_positions(model, x), np.float64)
                              for x in np.asarray(traj.x))
                times.extend(float(v) for v in np.asarray(traj.t))
                prog.advance(task, chunk)
        except (RuntimeError, ValueError) as err:
            raise divergence_error(err) from None
        timings["rollout_s"] = time.perf_counter() - t

        task = prog.add_task("static equilibrium", total=None)
        eq_fn, timings["equilibrium_compile_s"] = compiled(equilibrium, model, controls)
        t = time.perf_counter()
        try:
            eq = eq_fn(model, controls)
            eq_skin = np.asarray(skin_positions(model, eq.x), np.float64)
        except (RuntimeError, ValueError) as err:
            raise divergence_error(err) from None
        timings["equilibrium_s"] = time.perf_counter() - t
        prog.update(task, total=1, completed=1)
        clips = _expression_tour(model, eq, args, prog)
        frames = np.stack(frames)
        times = np.asarray(times)
        if not (np.all(np.isfinite(frames)) and np.all(np.isfinite(eq_skin))):
            raise FacejaxError("simulation diverged (non-finite positions); try a higher --fps")

        summary = _summary(b, fig, frames, times, eq_skin, timings, args, nframe)
        config = _config(spec, b, integ, args, nframe, chunk)
        with results_folder(out, "demo", args.force) as tmp:
            task = prog.add_task("rendering video", total=len(frames))
            t = time.perf_counter()
            _write_media(tmp, b.face, frames, times, eq_skin, args,
                         lambda: prog.advance(task))
            task = prog.add_task("rendering the expressions", total=None)
            _write_expression_media(tmp, b.face, clips, args)
            prog.update(task, total=1, completed=1)
            timings["render_s"] = time.perf_counter() - t
            task = prog.add_task("writing results", total=None)
            t = time.perf_counter()
            _write_landmarks_csv(tmp / "landmarks3d.csv", b.face, frames, times)
            timings["write_s"] = time.perf_counter() - t
            prog.update(task, total=1, completed=1)
            if not args.no_fit:
                t = time.perf_counter()
                (tmp / "inverse").mkdir()
                inv = inverse_demo(tmp / "inverse", prog)
                timings["inverse_s"] = time.perf_counter() - t
                summary["inverse"] = {k: inv[k] for k in (
                    "frames", "solver", "mean_residual_px", "seconds_per_frame",
                    "frames_not_converged", "errors_vs_truth")}
            if video is not None:
                t = time.perf_counter()
                (tmp / "real").mkdir()
                real = fit_into(tmp / "real", video, prog)
                timings["real_s"] = time.perf_counter() - t
                summary["real"] = {"video": str(video), **{k: real[k] for k in (
                    "frames", "frames_skipped", "mean_residual_px", "seconds_per_frame",
                    "frames_not_converged", "neutral")}}
            timings["total_s"] = time.perf_counter() - t_start
            summary["timings_s"] = {k: (None if v is None else round(v, 4))
                                    for k, v in timings.items()}
            summary["files"] = sorted(p.name for p in tmp.iterdir()) + ["config.json",
                                                                        "summary.json"]
            summary["files"] = sorted(set(summary["files"]))
            write_json(tmp / "summary.json", summary)
            write_json(tmp / "config.json", config)  # last: marks the folder as a facejax result
            prog.update(task, total=1, completed=1)
    console.print(_summary_table(summary))
    real = summary.get("real")
    if real:
        console.print(f"real video {Path(real['video']).name}: {real['frames']} frames fitted, "
                      f"mean residual {real['mean_residual_px']:.2f} px, "
                      f"{real['seconds_per_frame']:.2f} s per frame (real/overlay.mp4)")
    inv = summary.get("inverse")
    if inv:
        err = inv["errors_vs_truth"]
        console.print(
            f"inverse demo ({inv['frames']} frames, {inv['solver']}): activation RMSE vs the "
            f"hidden truth {err.get('rmse_activation', float('nan')):.4f} "
            f"({err.get('rmse_activation_identifiable', float('nan')):.4f} where the features "
            f"identify it), jaw RMSE "
            f"{err.get('jaw_rmse_rad', float('nan')):.4f} rad, mean residual "
            f"{inv['mean_residual_px']:.2f} px, {inv['seconds_per_frame']:.1f} s per frame "
            "(inverse/fit/resynthesis.mp4)")
    print(f"results: {out}")  # plain print: a long path is never truncated or wrapped
    return 0


# ----------------------------------------------------------------------------- demo outputs


def _stats(d_mm):
    return {"max": float(np.max(d_mm)), "mean": float(np.mean(d_mm)),
            "median": float(np.median(d_mm))}


def _summary(b, fig, frames, times, eq_skin, timings, args, nframe) -> dict:
    rest = frames[0]
    disp = np.linalg.norm(frames - rest, axis=2) * 1e3  # (nframe + 1, nvert) mm
    d_end, d_eq = disp[-1], np.linalg.norm(eq_skin - rest, axis=1) * 1e3
    diff = np.linalg.norm(frames[-1] - eq_skin, axis=1) * 1e3
    lm = b.face.landmarks
    named = {}
    for name in SAG_LANDMARKS:
        if name in lm:
            i = lm[name]
            named[name] = {
                "rollout_mm": float(d_end[i]),
                "equilibrium_mm": float(d_eq[i]),
                "equilibrium_vector_mm": [float(v) for v in (eq_skin[i] - rest[i]) * 1e3],
            }
    dy_eq = (eq_skin[:, 1] - rest[:, 1]) * 1e3
    rollout = timings["rollout_s"]
    return {
        "command": "facejax demo",
        "model": fig,
        "duration_s": float(args.duration),
        "simulated_time_s": float(times[-1]),
        "frames": int(nframe),
        "fps": float(args.fps),
        "dt_s": 1.0 / args.fps,
        "integrator": "implicit",
        "sag_mm": {
            "rollout_end": _stats(d_end),
            "equilibrium": _stats(d_eq),
            "rollout_vs_equilibrium": {
                "max": float(diff.max()), "mean": float(diff.mean()),
                "relative_max": float(diff.max() / max(d_eq.max(), 1e-12)),
            },
            "equilibrium_mean_vertical": float(dy_eq.mean()),
            "max_over_time": float(disp.max()),
            "max_vertex_equilibrium": int(np.argmax(d_eq)),
        },
        "sag_curve_mm": {"time_s": [float(v) for v in times],
                         "max": [float(v) for v in disp.max(1)],
                         "mean": [float(v) for v in disp.mean(1)]},
        "landmark_sag": named,
        "real_time_factor": float(times[-1] / rollout) if rollout > 0 else None,
        "real_time_factor_note": "simulated seconds per wall-clock second of the rollout "
                                 "(compile excluded); > 1 is faster than real time",
        "wall_s_per_frame": float(rollout / nframe),
    }


def _config(spec, b, integ, args, nframe, chunk) -> dict:
    return {
        "command": "facejax demo",
        "face": spec,
        "tissue": dataclasses.asdict(b.params),
        "integrator": {"name": "implicit",
                       **{f.name: getattr(integ, f.name) for f in dataclasses.fields(integ)}},
        "substeps": 1,
        "dt_s": 1.0 / args.fps,
        "duration_s": float(args.duration),
        "fps": float(args.fps),
        "frames": int(nframe),
        "chunk_frames": int(chunk),
        "controls": "zeros (no external load, jaw closed): gravity only, skull fixed",
        "equilibrium": "facejax.face.integrate.equilibrium with its default solver, from rest",
        "dtype": str(np.asarray(b.model.rest).dtype),
        "video_panel_px": int(args.size),
        "versions": versions(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _write_landmarks_csv(path: Path, face, frames, times) -> None:
    """``frame,time,landmark,x,y,z``: the iBUG-68 points (ids 0-67) at every frame, m."""
    ib = face.ibug68 if all(f"ibug{i:02d}" in face.landmarks for i in range(68)) else None
    with open(path, "w") as fh:
        fh.write("frame,time,landmark,x,y,z\n")
        if ib is None:
            return
        for k, (t, x) in enumerate(zip(times, frames, strict=True)):
            p = x[ib]
            fh.writelines(f"{k},{t:.6f},{i},{p[i, 0]:.9g},{p[i, 1]:.9g},{p[i, 2]:.9g}\n"
                          for i in range(68))


def _nice_max(v: float) -> float:
    """A round upper end for a colour scale (1, 1.5, 2, 2.5, 3, 4, 5, 6, 8 × 10^k) ≥ v."""
    if not v > 0:
        return 1.0
    e = math.floor(math.log10(v))
    for m in (1, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10):
        if m * 10**e >= v * (1 - 1e-9):
            return m * 10**e
    return 10 ** (e + 1)


def _expression_tour(model, neutral, args, prog) -> dict:
    """Each basic expression's onset from the neutral face: ``{name: Clip}``."""
    n = int(round(args.expression_duration * args.expression_fps))
    task = prog.add_task(f"six basic expressions, {n} frames each",
                         total=n * len(BASIC_EXPRESSIONS))
    clips = {}
    for name in BASIC_EXPRESSIONS:
        tl = expression_timeline(name, 1.0, args.expression_duration,
                                 onset=0.5 * args.expression_duration)
        try:
            clips[name] = rollout_timeline(model, tl, args.expression_fps,
                                           args.expression_duration, start=neutral,
                                           on_chunk=lambda k: prog.advance(task, k))
        except (RuntimeError, ValueError) as err:
            raise divergence_error(err) from None
    return clips


def _write_expression_media(tmp: Path, face, clips: dict, args) -> None:
    """video.mp4 (each expression's onset in turn, captioned) and contact_sheet.png (neutral and
    the six expressions at their end)."""
    renderer = FaceRenderer(face, args.size, args.size)
    video, cells, labels = [], [], []
    first = next(iter(clips.values()))
    cells.append(renderer.render(first.skin[0]))
    labels.append("neutral")
    for name, clip in clips.items():
        for k, skin in enumerate(clip.skin):
            img = np.ascontiguousarray(renderer.render(skin))
            cv2.putText(img, f"{name}  t = {clip.times[k]:.2f} s", (10, 24),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.6, (30, 30, 30), 1, cv2.LINE_AA)
            video.append(img)
        video.extend([video[-1]] * int(round(0.5 * args.expression_fps)))  # hold the pose
        cells.append(renderer.render(clip.skin[-1]))
        labels.append(name)
    write_video(tmp / "video.mp4", video, fps=args.expression_fps)
    write_png(tmp / "contact_sheet.png", contact_sheet(cells, ncols=4, labels=labels))


def _write_media(tmp: Path, face, frames, times, eq_skin, args, tick) -> None:
    rest = frames[0]
    disp = np.linalg.norm(frames - rest, axis=2) * 1e3
    d_eq = np.linalg.norm(eq_skin - rest, axis=1) * 1e3
    vmax = _nice_max(max(float(disp.max()), float(d_eq.max())))
    _plot_sag(tmp / "sag.png", face, rest, d_eq, vmax)
    _plot_curve(tmp / "sag_curve.png", times, disp, d_eq)

    draw = _FramePainter(face, args.size, vmax)
    video = []
    for k in range(len(frames)):
        video.append(draw(frames[k], disp[k], times[k]))
        tick()
    write_video(tmp / "gravity.mp4", video, fps=args.fps)
    # Contact sheet at 3/4 size without the title bar: the first four frames (the tissue settles
    # within a few frames) and four more evenly spaced to the end.
    n = len(video)
    pick = np.unique(np.concatenate([np.arange(min(4, n)),
                                     np.linspace(min(4, n - 1), n - 1, 4).round()]).astype(int))
    cells = [scale(video[i][draw.HEADER:], 0.75) for i in pick]
    labels = [f"frame {i}   t = {times[i]:.3f} s   max sag {disp[i].max():.3f} mm" for i in pick]
    write_png(tmp / "gravity_sheet.png", contact_sheet(cells, ncols=2, labels=labels))

    final = frames[-1]
    save_mesh(final, face.faces, tmp / "face_final.obj", uv=face.uv, texture=face.texture)
    save_mesh(final, face.faces, tmp / "face_final.glb", uv=face.uv, texture=face.texture)
    write_previews(face.replace(vertices=final, name="preview"), tmp, landmarks=False)


def _front_order(v, f, axis: int, sign: float):
    """Triangles facing a viewer on ``sign`` × ``axis``, far to near (painter's order)."""
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    depth = sign * tri[:, :, axis].mean(1)
    keep = sign * n[:, axis] > 0
    order = np.argsort(depth)
    return f[order[keep[order]]]


# Landmarks marked on sag.png: name -> (label offset in points, horizontal alignment) per view.
_SAG_MARKS = {
    "front": {"pronasale": ((9, -3), "left"), "stomion": ((0, 9), "center"),
              "cheilion_r": ((-9, -3), "right"), "cheilion_l": ((9, -3), "left"),
              "pogonion": ((0, -14), "center")},
    "right profile": {"pronasale": ((-9, 6), "right"), "stomion": ((-9, -3), "right"),
                      "pogonion": ((-9, -6), "right")},
}


def _plot_sag(path: Path, face, rest, d_eq, vmax: float) -> None:
    plt = pyplot()
    import matplotlib.tri as mtri  # with pyplot: heavy, figures only

    fig, axs = plt.subplots(1, 2, figsize=(11, 6.2), layout="constrained",
                            gridspec_kw={"width_ratios": [1.0, 0.9]})
    # (title, horizontal coordinate, depth axis, viewer side, x label)
    views = (("front", 0, 2, +1.0, "x (m), subject's left →"),
             ("right profile", 2, 0, -1.0, "z (m), forward →"))
    im = None
    for ax, (name, hx, axis, sign, xlabel) in zip(axs, views, strict=True):
        f = _front_order(rest, face.faces, axis, sign)
        tri = mtri.Triangulation(rest[:, hx], rest[:, 1], f)
        im = ax.tripcolor(tri, d_eq, shading="gouraud", cmap=CMAP, vmin=0.0, vmax=vmax)
        for lname, (offset, ha) in _SAG_MARKS[name].items():
            if lname not in face.landmarks:
                continue
            i = face.landmarks[lname]
            ax.plot(rest[i, hx], rest[i, 1], "o", ms=4.5, mfc="white", mec="k", mew=0.8)
            ax.annotate(f"{lname} {d_eq[i]:.3f} mm", (rest[i, hx], rest[i, 1]), xytext=offset,
                        textcoords="offset points", ha=ha, va="center", fontsize=8,
                        color="white", bbox={"boxstyle": "round,pad=0.2", "fc": (0, 0, 0, 0.6),
                                             "ec": "none"})
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("y (m), up")
        ax.set_facecolor((0.94, 0.94, 0.94))
    cb = fig.colorbar(im, ax=axs, shrink=0.8)
    cb.set_label("skin displacement |Δx| at static equilibrium (mm)")
    fig.suptitle(f"Skin sag under gravity, skull fixed ({face.name}): max {d_eq.max():.3f} mm, "
                 f"mean {d_eq.mean():.3f} mm", fontsize=12)
    fig.savefig(path, dpi=130, facecolor="white")
    plt.close(fig)


def _plot_curve(path: Path, times, disp, d_eq) -> None:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(7, 4.2))
    ms = 3 if len(times) <= 40 else 0
    ax.plot(times, disp.max(1), "-o", ms=ms, color="tab:red", label="max over the skin")
    ax.plot(times, disp.mean(1), "-o", ms=ms, color="tab:blue", label="mean over the skin")
    # Dashed and on top: the rollout settles onto these lines.
    ax.axhline(d_eq.max(), color="darkred", ls="--", lw=1.4, zorder=3,
               label=f"static equilibrium, max ({d_eq.max():.3f} mm)")
    ax.axhline(d_eq.mean(), color="navy", ls="--", lw=1.4, zorder=3,
               label=f"static equilibrium, mean ({d_eq.mean():.3f} mm)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("skin displacement from rest (mm)")
    dt = float(times[1] - times[0]) if len(times) > 1 else 0.0
    ax.set_title(f"Tissue settling under gravity (implicit Euler, dt = {dt * 1e3:.1f} ms, "
                 "skull fixed)", fontsize=11)
    ax.set_xlim(0, max(float(times[-1]), 1e-9))
    ax.set_ylim(0, 1.12 * max(float(disp.max()), float(d_eq.max()), 1e-9))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8.5)
    fig.tight_layout()
    fig.savefig(path, dpi=130, facecolor="white")
    plt.close(fig)


class _FramePainter:
    """One video frame: a title bar over the textured skin and the skin coloured by |Δx|."""

    HEADER = 40

    def __init__(self, face, size: int, vmax: float):
        import matplotlib  # the colour map only; heavy, figures only


        self.face, self.size, self.vmax = face, size, vmax
        lo, hi = face.vertices.min(0), face.vertices.max(0)
        target = (0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2]))
        extent = 1.15 * max(hi[0] - lo[0], hi[1] - lo[1])
        fov = 25.0
        dist = 0.5 * extent / math.tan(math.radians(fov / 2)) + 0.5 * (hi[2] - lo[2])
        cam = frontal_camera(size, size, distance=dist, fov_deg=fov, target=target)
        self.renderer = Renderer(cam, background=(245, 245, 245), supersample=2)
        self.cmap = matplotlib.colormaps[CMAP]

        self.eyes = eye_meshes(face)
        self.np = np

    def __call__(self, skin, d_mm, t):
        np, face, s, hh = self.np, self.face, self.size, self.HEADER
        tex = Mesh(skin, face.faces, uv=face.uv, texture=face.texture)
        col = self.cmap(np.clip(d_mm / self.vmax, 0, 1))[:, :3]
        heat = Mesh(skin, face.faces, colors=col, specular=0.0)
        left = self.renderer.render([tex, *self.eyes])
        right = self._colour_bar(np.ascontiguousarray(self.renderer.render([heat, *self.eyes])))
        img = np.full((s + hh, 2 * s, 3), 255, np.uint8)
        img[hh:, :s], img[hh:, s:] = left, right
        font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)
        cv2.putText(img, "tissue under gravity, skull fixed", (10, 26), font, 0.6, black, 1,
                    cv2.LINE_AA)
        text = f"t = {t:.3f} s    max sag {d_mm.max():.3f} mm"
        (tw, _), _ = cv2.getTextSize(text, font, 0.6, 1)
        cv2.putText(img, text, (2 * s - tw - 10, 26), font, 0.6, black, 1, cv2.LINE_AA)
        for x, caption in ((0, "textured skin"), (s, "displacement from rest |dx|")):
            cv2.putText(img, caption, (x + 10, s + hh - 12), font, 0.5, (70, 70, 70), 1,
                        cv2.LINE_AA)
        cv2.line(img, (s, hh), (s, s + hh), (200, 200, 200), 1)
        cv2.line(img, (0, hh - 1), (2 * s, hh - 1), (200, 200, 200), 1)
        return img

    def _colour_bar(self, img):
        np, s = self.np, self.size
        x0, w, y0, y1 = s - 34, 14, int(0.18 * s), int(0.82 * s)
        ramp = np.linspace(1, 0, y1 - y0)
        bar = (255 * self.cmap(ramp)[:, :3]).astype(np.uint8)
        img[y0:y1, x0:x0 + w] = bar[:, None]
        cv2.rectangle(img, (x0 - 1, y0 - 1), (x0 + w, y1), (60, 60, 60), 1)
        font = cv2.FONT_HERSHEY_SIMPLEX
        for frac in (0.25, 0.75):
            y = int(y1 - frac * (y1 - y0))
            cv2.line(img, (x0 - 3, y), (x0 - 1, y), (60, 60, 60), 1)
        for frac in (0.0, 0.5, 1.0):
            y = int(y1 - frac * (y1 - y0))
            label = f"{frac * self.vmax:.3g}"
            cv2.line(img, (x0 - 5, y), (x0 - 1, y), (60, 60, 60), 1)
            (tw, _), _ = cv2.getTextSize(label, font, 0.4, 1)
            cv2.putText(img, label, (x0 - 8 - tw, y + 4), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, "mm", (x0 - 4, y0 - 10), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        return img


def _summary_table(s: dict):
    sag = s["sag_mm"]
    t = Table(title=f"facejax demo: {s['model']['face']}, {s['frames']} frames, "
                    f"{s['duration_s']:.3g} s", show_header=False)
    t.add_column(style="bold")
    t.add_column(justify="right")
    t.add_row("skin sag at t_end, max / mean",
              f"{sag['rollout_end']['max']:.4f} / {sag['rollout_end']['mean']:.4f} mm")
    t.add_row("skin sag at equilibrium, max / mean",
              f"{sag['equilibrium']['max']:.4f} / {sag['equilibrium']['mean']:.4f} mm")
    d = sag["rollout_vs_equilibrium"]
    t.add_row("rollout vs equilibrium, max / mean",
              f"{d['max']:.4f} / {d['mean']:.4f} mm ({100 * d['relative_max']:.1f} %)")
    for name in ("pronasale", "stomion", "pogonion"):
        if name in s["landmark_sag"]:
            v = s["landmark_sag"][name]
            t.add_row(f"  {name}: rollout / equilibrium",
                      f"{v['rollout_mm']:.4f} / {v['equilibrium_mm']:.4f} mm")
    tm = s["timings_s"]

    def sec(k):
        return "-" if tm.get(k) is None else f"{tm[k]:.1f} s"

    t.add_row("build / compile / rollout", f"{sec('build_s')} / {sec('compile_s')} / "
                                           f"{sec('rollout_s')}")
    t.add_row("equilibrium (compile + solve)",
              f"{sec('equilibrium_compile_s')} + {sec('equilibrium_s')}")
    t.add_row("render / write / total", f"{sec('render_s')} / {sec('write_s')} / {sec('total_s')}")
    rtf = s["real_time_factor"]
    t.add_row("real-time factor", "-" if rtf is None else f"{rtf:.3g}× "
              f"({s['wall_s_per_frame']:.2f} s per frame)")
    return t
