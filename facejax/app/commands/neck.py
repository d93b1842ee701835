"""``facejax neck``: simulate, fit activations to head motion, export MJCF.

Configs are the shared schema of :mod:`facejax.config` (TOML, YAML or JSON, strictly validated:
unknown keys and wrong types are errors naming ``FILE:neck.key``); these commands read its
``[neck]`` table (other sections are allowed, so one file also serves ``facejax run``)::

    [experiment]
    command = "neck_simulate"  # what `facejax run` runs (neck_simulate or neck_fit)
    [neck]
    duration = 1.0          # s
    dt = 0.001              # s
    curves = "degroote"     # or "mujoco"
    stiffness_scale = 1.0   # scales every joint spring
    tone = 0.0              # co-contraction level for tension control / fitting
    target = [0.0, 0.0, 0.0]  # skull orientation (flex, lat, axial) in degrees: if given,
                              # simulate holds it with tension-control activations
    reflex = false          # add the stretch reflex around the target
    impulse = 0.0           # N s, flexion impulse at the skull at t = impulse_time
    impulse_time = 0.1      # s
    excitation = 0.0        # uniform constant excitation (ignored when target is given)
    fps = 30                # video frame rate
    dynamic = true          # fit: refine through the dynamics
    maxiter = 60            # fit: iterations of the dynamic refinement

:func:`simulate_into` and :func:`fit_into` write a results folder's files into a given folder
(``facejax run`` calls them for its ``neck_simulate`` and ``neck_fit`` kinds).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.app.args import out_path
from facejax.app.outputs import check_out, check_out_file, results_folder
from facejax.app.progress import progress
from facejax.atomic import write_json, write_text
from facejax.config import load_config as load_shared
from facejax.config.choices import MAX_NECK_STEPS
from facejax.errors import FacejaxError
from facejax.neck import control as C
from facejax.neck import dynamics as D
from facejax.neck import inverse as I
from facejax.neck.dynamics import neck_from_config
from facejax.neck.inverse import matrix_to_quat, write_table_csv
from facejax.neck.mjcf import muscle_points, to_mjcf


def load_config(path: str | None) -> dict:
    """The ``[neck]`` table of a config file as a dict (defaults for what is missing; ``target``
    a list or None), validated by the shared schema (:func:`facejax.config.load_config`)."""
    return load_shared(path).neck.as_dict()


def register(subparsers) -> None:
    p = subparsers.add_parser("neck", help="the biomechanical neck (C1–C7, skull, 72 muscles)")
    sub = p.add_subparsers(dest="neck_command", metavar="SUBCOMMAND")
    sub.required = True
    s = sub.add_parser("simulate", help="simulate the neck and write bodies, activations, video")
    s.add_argument("--config", help="TOML file with a [neck] table")
    s.add_argument("--duration", type=float, help="simulated time in seconds (overrides config)")
    s.add_argument("--out", type=out_path, required=True, help="results folder")
    s.add_argument("--no-video", action="store_true", help="skip the MP4")
    s.set_defaults(handler=cmd_simulate)
    f = sub.add_parser("fit", help="recover the 72 activations from a head-pose CSV")
    f.add_argument("poses", help="CSV with time and skull orientation columns")
    f.add_argument("--config", help="TOML file with a [neck] table")
    f.add_argument("--out", type=out_path, required=True, help="results folder")
    f.add_argument("--static-only", action="store_true", help="skip the dynamic refinement")
    f.add_argument("--fps", type=float,
                   help="pose frame rate when the CSV has frames but no time column "
                        "(default: the fps of the features.json beside it)")
    f.add_argument("--pose-reference", choices=("first", "absolute"), default="first",
                   help="tracked poses: relative to the first frame (default) or to the "
                        "tracker's world frame")
    f.set_defaults(handler=cmd_fit)
    e = sub.add_parser("export-mjcf", help="write the neck as MuJoCo XML")
    e.add_argument("--config", help="TOML file with a [neck] table")
    e.add_argument("--out", type=out_path, required=True, help="output .xml path")
    e.set_defaults(handler=cmd_export)


def cmd_export(args) -> int:
    out = Path(args.out)
    check_out_file(out, ".xml")
    cfg = load_config(args.config)
    with jax.enable_x64(True):   # write the parameters exactly, not rounded to float32
        text = to_mjcf(neck_from_config(cfg, dtype=jax.numpy.float64))
    write_text(out, text)
    print(f"wrote {out}")
    return 0


def _check_steps(cfg: dict) -> None:
    steps = int(round(cfg["duration"] / cfg["dt"]))
    if steps > MAX_NECK_STEPS:
        raise FacejaxError(f"neck: duration {cfg['duration']:g} s at dt {cfg['dt']:g} s is "
                           f"{steps} steps; at most {MAX_NECK_STEPS} are simulated")


def cmd_simulate(args) -> int:
    cfg = load_config(args.config)
    if args.duration is not None:
        if not args.duration > 0:
            raise FacejaxError(f"--duration must be > 0, got {args.duration}")
        cfg["duration"] = args.duration
    _check_steps(cfg)
    out = Path(args.out)
    check_out(out, "neck simulate")
    with progress() as prog, results_folder(out, "neck simulate") as tmp:
        task = prog.add_task("neck simulate", total=4)

        def stage(what: str) -> None:
            prog.advance(task)
            prog.update(task, description=f"neck simulate: {what}")

        simulate_into(tmp, cfg, video=not args.no_video, stage=stage)
        prog.advance(task)
    print(f"wrote {out}")
    return 0


def simulate_into(folder: Path, cfg: dict, video: bool = True, stage=None) -> dict:
    """Simulate the neck of ``cfg`` (a :func:`load_config` dict) and write ``bodies.csv``,
    ``activations.csv``, ``neck.mp4`` (with ``video``) and ``summary.json`` into ``folder``
    (which must exist); returns the summary. ``stage(what)`` is called as each stage starts."""
    _check_steps(cfg)
    stage = stage or (lambda what: None)
    folder = Path(folder)
    model = neck_from_config(cfg)
    steps = int(round(cfg["duration"] / cfg["dt"]))
    state0 = D.rest_state(model)
    tau_ext = jnp.zeros((steps, model.ndof), dtype=model.dt.dtype)
    sol = None
    if cfg["target"] is not None:
        r = C.euler_to_matrix(*[math.radians(v) for v in cfg["target"]])
        sol = C.tension_control(model, r, cfg["tone"])
        state0 = D.NeckState(q=sol.q, qd=jnp.zeros_like(sol.q), act=sol.act, t=state0.t)
        u = jnp.broadcast_to(sol.act, (steps, model.nmuscle))
    else:
        u = jnp.full((steps, model.nmuscle), cfg["excitation"], dtype=model.dt.dtype)
    if cfg["impulse"] != 0.0:
        k0 = int(round(cfg["impulse_time"] / cfg["dt"]))
        npulse = max(1, int(round(0.02 / cfg["dt"])))
        q_at = state0.q
        _, _, jv, _ = D.body_jacobians(model, q_at)
        force = jnp.array([cfg["impulse"] / (npulse * cfg["dt"]), 0.0, 0.0])
        tau_ext = tau_ext.at[k0:k0 + npulse].set(jv[-1] @ force.astype(model.dt.dtype))
    stage("integrating")
    if cfg["reflex"] and sol is not None:
        reflex = C.make_reflex(model, sol.q, sol.act)
        _, tr = eqx.filter_jit(C.rollout_reflex)(model, state0, reflex, tau_ext)
    else:
        _, tr = D.simulate(model, state0, u, tau_ext)
    q = np.concatenate([np.asarray(state0.q)[None], np.asarray(tr.q)])
    acts = np.concatenate([np.asarray(state0.act)[None], np.asarray(tr.act)])
    if not np.all(np.isfinite(q)):
        raise FacejaxError("simulation diverged (non-finite state): reduce neck.dt")
    stage("writing tables")
    times = np.concatenate([[0.0], np.asarray(tr.t)])
    pos, rot = _poses(model, q)
    quat = matrix_to_quat(rot)
    with open(folder / "bodies.csv", "w") as fh:
        fh.write("time,body,px,py,pz,qw,qx,qy,qz\n")
        for k in range(len(times)):
            for b, name in enumerate(model.body_names):
                p, qq = pos[k, b], quat[k, b]
                fh.write(f"{times[k]:.6f},{name},{p[0]:.9g},{p[1]:.9g},{p[2]:.9g},"
                         f"{qq[0]:.9g},{qq[1]:.9g},{qq[2]:.9g},{qq[3]:.9g}\n")
    write_table_csv(folder / "activations.csv", times, model.muscle_names, acts)
    written = None
    if video:
        stage("rendering video")
        written = _write_video(folder / "neck.mp4", model, q, acts, times, cfg["fps"])
    skull0 = pos[0, -1]
    r0 = rot[0, -1]
    angle = [math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r0.T @ r) - 1) / 2))))
             for r in rot[:, -1]]
    summary = {
        "command": "neck simulate",
        "config": cfg,
        "steps": steps,
        "dt": cfg["dt"],
        "duration": cfg["duration"],
        "bodies": list(model.body_names),
        "nmuscle": model.nmuscle,
        "skull_final_position_m": [float(v) for v in pos[-1, -1]],
        "skull_displacement_m": float(np.linalg.norm(pos[-1, -1] - skull0)),
        "skull_max_rotation_deg": float(max(angle)),
        "joint_angle_max_rad": float(np.abs(q).max()),
        "mean_activation": float(acts.mean()),
        "video": written,
    }
    if sol is not None:
        summary["target_pose_error_deg"] = float(np.degrees(float(sol.pose_error)))
        summary["target_residual_torque_max_Nm"] = float(np.abs(np.asarray(sol.residual)).max())
    write_json(folder / "summary.json", summary)
    return summary


def _poses(model, q):
    f = jax.jit(jax.vmap(lambda qq: D.body_poses(model, qq)))
    pos, rot = f(q)
    return np.asarray(pos, dtype=float), np.asarray(rot, dtype=float)


def _write_video(path: Path, model, q, act, times, fps: int) -> str:
    """Side view (sagittal) and front view of the skeleton with muscles as lines coloured by
    activation (blue → red), MP4 via OpenCV's mp4v codec."""
    dt = float(times[1] - times[0]) if len(times) > 1 else 1.0
    stride = max(1, int(round(1.0 / (fps * dt))))
    idx = np.arange(0, len(times), stride)
    pts_fn = jax.jit(jax.vmap(lambda qq: D.point_positions(model, qq)))
    pts = np.asarray(pts_fn(q[idx]))
    pos, _ = _poses(model, q[idx])
    paths = muscle_points(model)
    w, h = 640, 360
    scale = 1300.0
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise FacejaxError(f"cannot open a video writer for {path}")

    def proj(p, view):
        if view == 0:   # side view: x to the right, z up
            return int(w * 0.25 + scale * p[0]), int(h * 0.8 - scale * p[2])
        return int(w * 0.75 - scale * p[1]), int(h * 0.8 - scale * p[2])

    try:
        for k, i in enumerate(idx):
            img = np.full((h, w, 3), 255, np.uint8)
            cv2.putText(img, f"t = {times[i]:.3f} s", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                        (0, 0, 0), 1, cv2.LINE_AA)
            for view in (0, 1):
                chain = [np.zeros(3)] + list(pos[k])
                for a, b in zip(chain[:-1], chain[1:], strict=True):
                    cv2.line(img, proj(a, view), proj(b, view), (60, 60, 60), 4, cv2.LINE_AA)
                for p in chain:
                    cv2.circle(img, proj(p, view), 5, (40, 40, 40), -1, cv2.LINE_AA)
                sk = pos[k, -1]
                cv2.circle(img, proj(sk + np.array([0.015, 0, 0.05]), view), int(scale * 0.09),
                           (120, 120, 120), 2, cv2.LINE_AA)
                for m, path_idx in enumerate(paths):
                    a = float(np.clip(act[i, m], 0, 1))
                    color = (int(255 * (1 - a)), 40, int(255 * a))  # BGR: blue → red
                    for p0, p1 in zip(path_idx[:-1], path_idx[1:], strict=True):
                        cv2.line(img, proj(pts[k, p0], view), proj(pts[k, p1], view), color, 1,
                                 cv2.LINE_AA)
            writer.write(img)
    finally:
        writer.release()
    return path.name


def cmd_fit(args) -> int:
    cfg = load_config(args.config)
    out = Path(args.out)
    check_out(out, "neck fit")
    poses = I.load_head_pose(args.poses, fps=args.fps, reference=args.pose_reference)
    with progress() as prog:
        task = prog.add_task("neck fit: static optimisation", total=3)

        def stage(what: str) -> None:
            prog.advance(task)
            prog.update(task, description=f"neck fit: {what}")

        with results_folder(out, "neck fit") as tmp:
            summary = fit_into(tmp, cfg, poses, static_only=args.static_only, stage=stage,
                               source=args.poses)
            prog.advance(task)
    n_bad = len(summary["unreachable_frames"])
    print(f"wrote {out}: pose RMSE {summary['sim_pose_rmse_deg']:.3f} deg, "
          f"{n_bad} unreachable frame(s)")
    return 0


def fit_into(folder: Path, cfg: dict, poses, static_only: bool = False, stage=None,
             source=None) -> dict:
    """Fit the 72 activations to ``poses`` (a :func:`facejax.neck.inverse.load_head_pose`
    result, or a CSV path read with its defaults) with the neck of ``cfg`` and write the fit's
    tables and ``summary.json`` into ``folder`` (which must exist); returns the summary.
    ``source`` names the poses file in the summary."""
    stage = stage or (lambda what: None)
    if isinstance(poses, str | Path):
        source = poses if source is None else source
        poses = I.load_head_pose(poses)
    times, rot = poses.times, poses.rotations
    model = neck_from_config(cfg)
    I.frame_steps(model, times)
    static = I.static_inverse(model, times, rot, cfg["tone"])
    dynamic = not static_only and cfg["dynamic"]
    if not dynamic:
        res = I.InverseResult(static=static, excitation=static.act, act=static.act,
                              force=static.force, sim_pose_error=static.pose_error,
                              q=static.q)
    else:
        stage("dynamic refinement")
        res = I.dynamic_inverse(model, times, rot, static, cfg["maxiter"])
    summary = I.write_outputs(Path(folder), model, times, res)
    summary = {"command": "neck fit", "poses": None if source is None else str(source),
               "poses_format": poses.source,
               "missing_pose_frames": list(poses.missing), "config": cfg,
               "dynamic": dynamic, **summary}
    write_json(Path(folder) / "summary.json", summary)
    return summary
