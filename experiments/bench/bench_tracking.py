"""Benchmark feature tracking at 512×512: frames per second and accuracy against known truth.

    python experiments/bench/bench_tracking.py [--json PATH] [--frames N] [--repeats R]

A clip of the generic face (Loop level 1, 68 iBUG landmarks + 98 skin points) is rendered with
the known camera under a ±15° head yaw over 2 s at 30 frames/s and encoded to MPEG-4 as
``facejax synth`` does. Every tracker runs on the same decoded frames; truth is the projection
of the point vertices, and accuracy is over the points the renderer finds visible.

- ``facejax tracker`` (``track_fps``): the full pipeline of :func:`facejax.vision.track.
  track_frames` as ``facejax track`` runs it: pyramidal LK prediction with forward–backward
  check, the face model's shape space fitted to the tracked points (the prediction for points
  whose match fails; the level-0 model's cached reduced basis), batched affine LK against
  first-frame templates, confidence, re-initialisation and the per-frame head pose.
- ``facejax tracker, no shape prior``: the same with lost points predicted from the rigid
  face and their neighbours only (``--no-shape-prior``).
- ``facejax tracker + decode``: the same, reading the frames from the MP4 (end to end).
- ``baseline: Farneback dense flow`` (the ratio's denominator): ``cv2.calcOpticalFlowFarneback``
  on every frame pair at full resolution, the points moved by the flow sampled at them
  (frame-to-frame, no templates).
- ``baseline: LK, no pyramid``: single-level ``cv2.calcOpticalFlowPyrLK`` (maxLevel 0) with a
  forward–backward check, frame to frame.
- ``reference: pyramidal LK only``: the prediction step of ours alone (3 levels, FB check).

Cases run round-robin ``--repeats`` times; fps is frames / the median wall time of a whole clip
(the best run and the CPU-time rate are reported too: steadier on a shared machine).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from facejax.atomic import write_json
from facejax.face.build import build, reduced_basis
from facejax.mesh import generic_face
from facejax.render.camera import frontal_camera, posed_camera, project
from facejax.render.raster import Mesh, Renderer
from facejax.render.scene import eye_meshes
from facejax.vision import init as VI
from facejax.vision import points as P
from facejax.vision import track as T
from facejax.vision.headpose import rotation_error_deg
from facejax.vision.shape import shape_model
from facejax.vision.video import iter_video, read_video, write_video

SIZE = 512
FPS = 30.0
YAW_DEG = 15.0


def render_clip(nframe: int):
    face = generic_face(1)
    cam = frontal_camera(SIZE, SIZE)
    lv = P.default_landmark_vertices(face)
    eyes = eye_meshes(face)
    yaw = np.radians(YAW_DEG) * np.sin(2 * np.pi * np.arange(nframe) / nframe)
    frames, truth, vis = [], [], []
    for k in range(nframe):
        c = posed_camera(cam, np.array([0.0, yaw[k], 0.0]), np.zeros(3))
        r = Renderer(c, background=(30, 30, 30), supersample=2)
        frames.append(r.render([Mesh(face.vertices, face.faces, uv=face.uv,
                                     texture=face.texture), *eyes]))
        truth.append(np.asarray(project(c, face.vertices[lv]), dtype=float))
        vis.append(r.visible([Mesh(face.vertices, face.faces)], face.vertices[lv]))
    poses = np.zeros((nframe, 6))
    poses[:, 1] = yaw
    return face, cam, lv, np.stack(frames), np.stack(truth), np.stack(vis), poses


def farneback(frames, uv0):
    """Points moved frame to frame by dense Farneback flow (bilinear sample of the field)."""
    g = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    p = uv0.astype(np.float32).copy()
    out = [p.copy()]
    for k in range(1, len(g)):
        flow = cv2.calcOpticalFlowFarneback(g[k - 1], g[k], None, 0.5, 3, 15, 3, 5, 1.2, 0)
        d = cv2.remap(flow, p[:, 0].reshape(-1, 1), p[:, 1].reshape(-1, 1), cv2.INTER_LINEAR)
        p = p + d.reshape(-1, 2)
        out.append(p.copy())
    return np.stack(out)


def lk(frames, uv0, levels: int, window: int = 21):
    """Frame-to-frame LK with a forward–backward check; failed points keep their position."""
    g = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    p = uv0.astype(np.float32).reshape(-1, 1, 2).copy()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    out = [p.reshape(-1, 2).copy()]
    for k in range(1, len(g)):
        q, st, _ = cv2.calcOpticalFlowPyrLK(g[k - 1], g[k], p, None, winSize=(window, window),
                                            maxLevel=levels, criteria=crit)
        b, stb, _ = cv2.calcOpticalFlowPyrLK(g[k], g[k - 1], q, None, winSize=(window, window),
                                             maxLevel=levels, criteria=crit)
        ok = (st.ravel() == 1) & (stb.ravel() == 1) & (np.linalg.norm(b - p, axis=2).ravel() < 2)
        p = np.where(ok[:, None, None], q, p)
        out.append(p.reshape(-1, 2).copy())
    return np.stack(out)


def accuracy(uv, truth, vis) -> dict:
    e = np.linalg.norm(uv - truth, axis=2)[vis]
    return {"mean_px": float(e.mean()), "p95_px": float(np.percentile(e, 95)),
            "max_px": float(e.max())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the results here as JSON")
    ap.add_argument("--frames", type=int, default=60, help="clip length (default 60 = 2 s)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per case (default 3)")
    args = ap.parse_args(argv)
    if args.frames < 4 or args.repeats < 1:
        ap.error("--frames must be >= 4 and --repeats >= 1")

    t = time.perf_counter()
    face, cam, lv, rendered, truth, vis, poses = render_clip(args.frames)
    render_s = time.perf_counter() - t
    tmp = Path(tempfile.mkdtemp(prefix="bench_tracking_"))
    mp4 = tmp / "video.mp4"
    write_video(mp4, rendered, FPS)
    frames, _ = read_video(mp4)
    settings = T.TrackerSettings()
    points = VI.init_from_camera(frames[0], face, cam, lv, settings=settings)
    rigid = P.face_geometry(face, points.ids, points.vertices, cam)
    b = build(0)
    rb = reduced_basis(b)
    geo = dataclasses.replace(rigid, shape=shape_model(b.face.faces, b.model, rb, rigid.points))
    results: dict = {}

    def ours(src, geometry=geo):
        tr = T.track_frames(src, points, geometry, settings, FPS)
        if geometry is geo:
            results["ours"] = tr
        return tr.uv

    cases = {
        "facejax tracker": lambda: ours(frames),
        "facejax tracker + decode": lambda: ours(iter_video(mp4)),
        "facejax tracker, no shape prior": lambda: ours(frames, rigid),
        "baseline: Farneback dense flow": lambda: farneback(frames, truth[0]),
        "baseline: LK, no pyramid": lambda: lk(frames, truth[0], 0),
        "reference: pyramidal LK only": lambda: lk(frames, truth[0], 3),
    }
    wall = {k: [] for k in cases}
    cpu = {k: [] for k in cases}
    uvs = {}
    for _ in range(args.repeats):
        for k, fn in cases.items():
            t0, c0 = time.perf_counter(), time.process_time()
            uvs[k] = fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    n = len(frames)
    rows = {}
    for k in cases:
        w, c = np.asarray(wall[k]), np.asarray(cpu[k])
        rows[k] = {"fps": n / float(np.median(w)), "best_fps": n / float(w.min()),
                   "cpu_fps": n / max(float(np.median(c)), 1e-9),
                   **accuracy(uvs[k], truth, vis)}
    tr = results["ours"]
    conf = tr.confidence
    good = vis & (conf >= 0.5)
    e = np.linalg.norm(tr.uv - truth, axis=2)
    pose_err = rotation_error_deg(tr.head_pose[:, :3], poses[:, :3])
    main_name, base_name = "facejax tracker", "baseline: Farneback dense flow"
    ratio = rows[main_name]["fps"] / rows[base_name]["fps"]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{SIZE}x{SIZE}, {n} frames at {FPS:g} fps (±{YAW_DEG:g}° yaw, MPEG-4), "
          f"{tr.npoint} points, {os.cpu_count()} CPUs, load average {load:.2f}")
    print(f"{'case':34s} {'fps':>7s} {'best':>7s} {'cpu fps':>8s} {'mean px':>8s} "
          f"{'p95 px':>7s} {'max px':>7s}")
    for k, r in rows.items():
        print(f"{k:34s} {r['fps']:7.1f} {r['best_fps']:7.1f} {r['cpu_fps']:8.1f} "
              f"{r['mean_px']:8.3f} {r['p95_px']:7.3f} {r['max_px']:7.2f}")
    print(f"track_fps {rows[main_name]['fps']:.1f}   ratio to Farneback {ratio:.2f}x   "
          f"confident points (>= 0.5): mean {e[good].mean():.3f} px, p95 "
          f"{np.percentile(e[good], 95):.3f} px ({100 * good.sum() / vis.sum():.0f}% of "
          f"visible)   head pose max error {np.nanmax(pose_err):.2f} deg   "
          f"(render {render_s:.1f} s)")
    if args.json:
        write_json(args.json, {
            "track_fps": rows[main_name]["fps"],
            "track_best_fps": rows[main_name]["best_fps"],
            "track_cpu_fps": rows[main_name]["cpu_fps"],
            "track_decode_fps": rows["facejax tracker + decode"]["fps"],
            "track_no_shape_prior_fps": rows["facejax tracker, no shape prior"]["fps"],
            "baseline_fps": rows[base_name]["fps"],
            "baseline_ratio": ratio,
            "baseline": "cv2.calcOpticalFlowFarneback per frame pair, sampled at the points",
            "target_fps": 30.0,
            "cases": rows,
            "confident_mean_px": float(e[good].mean()),
            "confident_p95_px": float(np.percentile(e[good], 95)),
            "confident_fraction_of_visible": float(good.sum() / vis.sum()),
            "head_pose_max_error_deg": float(np.nanmax(pose_err)),
            "frames": n, "points": int(tr.npoint), "width": SIZE, "height": SIZE,
            "tracker": settings.to_json(),
            "load_average": load,
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "opencv": cv2.__version__,
        })
    for p in tmp.iterdir():
        p.unlink()
    tmp.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
