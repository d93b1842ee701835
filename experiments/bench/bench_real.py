"""Real footage: detection, tracking and the fit on real people's clips.

    python experiments/bench/bench_real.py [--json PATH] [--max-frames N] [--fit-frames N]

On each clip of ../shared/data/real/ (py-feat's test data, MIT licence; the Pexels clip by
Wolfgang Langer): the frames where the 68-point detector finds a face, the landmark jitter
(median frame-to-frame RMS displacement of the 68 points over the outer eye-corner distance)
of the detector run on every frame alone and of the fused tracker (:mod:`facejax.vision.follow`),
the tracker's frames per second, and the fit: seconds per frame, iterations, and the mean
distance of the fitted model's iBUG points from the tracked ones over the eye-corner distance.
Baseline in the same run: the previous initialisation, the generic face's mean shape in the
Haar face box followed by the template tracker, scored against the detector. A rendered clip
(the demo's smile) is fitted too, so real and rendered fits compare in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

import facejax as fj  # before jax: it sets the XLA flags facejax needs
from facejax.face.build import build, reduced_basis
from facejax.fit.clip import fit_clip
from facejax.fit.io import Features
from facejax.vision.follow import follow_video
from facejax.vision.init import init_from_box
from facejax.vision.landmarks68 import Detector68
from facejax.vision.points import default_landmark_vertices, face_geometry, nominal_camera
from facejax.vision.track import track_frames
from facejax.vision.video import read_video

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
CLIPS = ("single_face.mp4", "WolfgangLanger_Pexels.mp4", "face_noface.mov")


def _iod(uv):
    return np.linalg.norm(uv[..., 36, :] - uv[..., 45, :], axis=-1)


def _jitter(uv68, ok) -> float:
    """Median over consecutive face frames of the 68 points' RMS step / eye-corner distance."""
    steps = []
    for k in range(1, len(uv68)):
        if ok[k] and ok[k - 1]:
            d = np.sqrt(np.mean(np.sum((uv68[k] - uv68[k - 1]) ** 2, -1)))
            steps.append(d / _iod(uv68[k]))
    return float(np.median(steps)) if steps else float("nan")


def _features(tracks, face_spec, camera, video) -> Features:
    keep = np.flatnonzero((tracks.confidence > 0).any(1))
    return Features(uv=np.where(np.isfinite(tracks.uv), tracks.uv, 0.0)[keep],
                    confidence=tracks.confidence[keep], vertices=tracks.vertices,
                    ids=tracks.ids, head_pose=tracks.head_pose[keep], camera=camera,
                    width=tracks.width, height=tracks.height, fps=tracks.fps or 30.0,
                    face=face_spec, source=video, clip_folder=None, video=video, frames=keep,
                    init="detector")


def _fit_figures(fit) -> dict:
    fr = fit.frames
    return {"frames": fit.nframe, "seconds_per_frame": round(fr.seconds_per_frame, 3),
            "iterations_mean": round(float(np.mean(fr.iterations)), 2),
            "not_converged": int((~fr.converged).sum()),
            "mean_residual_px": round(float(np.mean(fr.residual_px)), 3)}


def bench_clip(name, det, face_spec, max_frames, fit_frames) -> dict:
    frames, fps = read_video(REAL / name)
    frames = frames[:max_frames]
    h, w = frames.shape[1:3]
    face = fj.generic_face(face_spec["level"])
    lv = default_landmark_vertices(face)
    cam = nominal_camera(w, h)
    t = time.perf_counter()
    alone = [det.detect_landmarks(f) for f in frames]
    det_s = (time.perf_counter() - t) / len(frames)
    found = np.array([a is not None for a in alone])
    alone = np.stack([a if a is not None else np.full((68, 2), np.nan) for a in alone])
    tracks = follow_video(frames, face, cam, lv, fps=fps, detector=det)
    ok = (tracks.confidence > 0).any(1)
    row = {"clip": name, "frames": len(frames), "face_found": int(found.sum()),
           "detector_ms_per_frame": round(1e3 * det_s, 2),
           "detector_jitter_iod": round(_jitter(alone, found), 4),
           "tracker_jitter_iod": round(_jitter(tracks.uv[:, :68], ok), 4),
           "tracker_fps": round(tracks.info["track_fps"], 1),
           "tracker_vs_detector_iod": round(float(np.nanmedian(
               np.linalg.norm(tracks.uv[:, :68] - alone, axis=-1)[ok & found]
               / _iod(alone)[ok & found, None])), 4)}
    # The previous initialisation in the same run: mean shape in the Haar box, template tracker.
    k0 = int(np.argmax(found))
    try:
        ps = init_from_box(frames[k0], face, cam, lv)
        t = time.perf_counter()
        old = track_frames(frames[k0:k0 + 60], ps, face_geometry(face, ps.ids, ps.vertices, cam,
                                                                 camera_known=False))
        old_fps = (len(old.uv)) / (time.perf_counter() - t)
        err = np.linalg.norm(old.uv[:, :68] - alone[k0:k0 + len(old.uv)], axis=-1)
        row["haar_init_error_iod_frame0"] = round(float(np.nanmean(err[0]) / _iod(alone[k0])), 4)
        row["haar_error_iod_mean"] = round(float(np.nanmean(err / _iod(
            alone[k0:k0 + len(old.uv)])[:, None])), 4)
        row["haar_tracker_fps"] = round(old_fps, 1)
    except fj.FacejaxError as e:
        row["haar"] = f"failed: {e}"
    if fit_frames:
        feats = _features(tracks, face_spec, cam, REAL / name)
        fit = fit_clip(feats, max_frames=fit_frames)
        f = _fit_figures(fit)
        obs_uv = feats.uv[: fit.nframe, :68]
        f["residual_iod"] = round(float(np.mean(fit.frames.residual_px) / np.mean(_iod(obs_uv))),
                                  4)
        f["neutral"] = fit.neutral
        row["fit"] = f
    return row


def bench_rendered(fit_frames) -> dict:
    """The demo's smile, rendered and fitted from its noise-free projected points."""
    b = build(0)
    tl = fj.timeline_from_dict({"fps": 10, "duration": 0.8, "easing": "smooth", "keyframe": [
        {"time": 0.0, "expression": "neutral"},
        {"time": 0.5, "expression": "happiness", "intensity": 0.8},
        {"time": 0.8, "expression": "happiness", "intensity": 0.8}]}, "bench")
    clip = fj.simulate_clip(b.model, tl, tl.fps, tl.duration)
    cam = fj.FaceRenderer(b.face, 384, 384).camera
    lv = default_landmark_vertices(b.face)
    poses = np.zeros((len(clip.times), 6))
    uv = fj.truth_2d(cam, clip.skin, lv, poses)
    obs = fj.make_observer(b.model, reduced_basis(b), cam, lv)
    fit = fj.fit_frames(obs, uv[:fit_frames], np.ones(uv.shape[:2])[:fit_frames],
                        poses[:fit_frames])
    return {"clip": "rendered smile (level 0)", "frames": len(fit.u),
            "seconds_per_frame": round(fit.seconds_per_frame, 3),
            "iterations_mean": round(float(np.mean(fit.iterations)), 2),
            "not_converged": int((~fit.converged).sum()),
            "mean_residual_px": round(float(np.mean(fit.residual_px)), 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results here as JSON")
    ap.add_argument("--max-frames", type=int, default=120)
    ap.add_argument("--fit-frames", type=int, default=30)
    args = ap.parse_args(argv)
    if not REAL.is_dir():
        print(f"{REAL}: not present", file=sys.stderr)
        return 2
    det = Detector68()
    rows = [bench_clip(c, det, {"level": 0}, args.max_frames, args.fit_frames) for c in CLIPS]
    rendered = bench_rendered(min(args.fit_frames, 9))
    cols = ("clip", "frames", "face_found", "detector_jitter_iod", "tracker_jitter_iod",
            "tracker_fps", "haar_init_error_iod_frame0", "haar_error_iod_mean",
            "haar_tracker_fps")
    print("  ".join(f"{c:>14s}" for c in cols))
    for r in rows:
        print("  ".join(f"{str(r.get(c, '-'))[:14]:>14s}" for c in cols))
    print("fit (s/frame, iterations, not converged, residual px, residual / IOD):")
    for r in rows:
        f = r.get("fit", {})
        print(f"  {r['clip']:28s} {f.get('seconds_per_frame')} {f.get('iterations_mean')} "
              f"{f.get('not_converged')} {f.get('mean_residual_px')} {f.get('residual_iod')}")
    print(f"  {rendered['clip']:28s} {rendered['seconds_per_frame']} "
          f"{rendered['iterations_mean']} {rendered['not_converged']} "
          f"{rendered['mean_residual_px']}")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"clips": rows, "rendered": rendered, "machine": platform.machine(),
             "cpus": os.cpu_count()}, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
