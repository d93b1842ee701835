"""Tracking a real person's video: the 68-point detector fused with optical flow, every frame.

The detector (:mod:`facejax.vision.landmarks68`) does not drift but jitters by about a pixel;
pyramidal Lucas–Kanade flow is smooth but drifts. Each frame, every iBUG point moves by its flow
and then a fraction ``blend`` of the way to the detector's point (a complementary filter: the
detector's noise is averaged over about ``2 / blend`` frames while its position holds the point
in place). The skin points beyond the 68 move by their flow and are pulled gently (``skin_blend``)
toward the face model seen at the head pose solved from the iBUG points, plus the offset each
had from it when it was placed, which removes drift but keeps expression motion.

Confidence per point and frame: the normalised cross-correlation of the point's patch with its
slowly updated template (a hand over the mouth drops it), times the agreement of the flow with
the detector (for the iBUG points) and the point's visibility under the head pose. A frame in
which the detector finds no face is a frame without face: nothing is tracked there (its points
are NaN with confidence 0), and the face is placed afresh when it comes back.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable

import cv2
import numpy as np

from facejax.errors import FacejaxError
from facejax.vision import headpose as hp
from facejax.vision.init import init_from_landmarks
from facejax.vision.landmarks68 import Detector68, FaceFollower, to_gray8
from facejax.vision.points import face_geometry, project, ramp, view_cos
from facejax.vision.track import TrackerSettings, Tracks
from facejax.vision.tracks_io import NIBUG


@dataclasses.dataclass(frozen=True)
class FollowSettings:
    """The fused tracker's options (recorded in ``features.json``).

    blend: the share of the detector's point in each iBUG point's update (0: flow only, 1: the
      detector only). skin_blend: the pull of the skin points toward the model's prediction.
    flow_window, pyramid_levels, fb_threshold_px: the Lucas–Kanade window (px), its pyramid
      levels, and the forward–backward error above which a point's flow fails (px).
    patch: the side of the correlation patch (odd px); template_rate: the share of each frame's
      patch in the template of a confident point. ncc_low, ncc_high: correlation mapped to
      confidence 0 and 1. disagree_px: the flow–detector distance (px, per 100 px of face width)
      at which an iBUG point's confidence halves.
    """

    blend: float = 0.3
    skin_blend: float = 0.1
    flow_window: int = 21
    pyramid_levels: int = 3
    fb_threshold_px: float = 1.5
    patch: int = 11
    template_rate: float = 0.1
    ncc_low: float = 0.3
    ncc_high: float = 0.8
    disagree_px: float = 4.0

    def __post_init__(self):
        if not (0.0 < self.blend <= 1.0 and 0.0 <= self.skin_blend <= 1.0):
            raise FacejaxError(f"follow: blend must be in (0, 1] and skin_blend in [0, 1], got "
                               f"{self.blend} and {self.skin_blend}")
        if self.patch < 3 or self.patch % 2 == 0:
            raise FacejaxError(f"follow: patch must be odd and >= 3 px, got {self.patch}")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def _patches(gray: np.ndarray, uv: np.ndarray, side: int) -> np.ndarray:
    """(n, side, side) float32 patches of ``gray`` centred on ``uv`` (bilinear)."""
    r = (side - 1) / 2
    grid = np.arange(side, dtype=np.float32) - r
    x = (uv[:, 0, None, None] + grid[None, None, :]).astype(np.float32)
    y = (uv[:, 1, None, None] + grid[None, :, None]).astype(np.float32)
    x, y = np.broadcast_to(x, (len(uv), side, side)), np.broadcast_to(y, (len(uv), side, side))
    out = cv2.remap(gray, np.ascontiguousarray(x.reshape(-1, side)),
                    np.ascontiguousarray(y.reshape(-1, side)), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(uv), side, side)


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a.reshape(len(a), -1) - a.reshape(len(a), -1).mean(1, keepdims=True)
    b = b.reshape(len(b), -1) - b.reshape(len(b), -1).mean(1, keepdims=True)
    den = np.sqrt((a * a).sum(1) * (b * b).sum(1))
    return np.where(den > 1e-6, (a * b).sum(1) / np.maximum(den, 1e-6), 0.0)


class _Face:
    """The state of one followed face: its points, templates, pose."""

    @classmethod
    def place(cls, frame, gray, lm68, face, camera, vertices, settings, tracker_settings):
        """The face placed on the detector's landmarks, or None when its skin points cannot
        be (no head pose from the 68 points)."""
        face_state = cls(frame, gray, lm68, face, camera, vertices, settings, tracker_settings)
        return face_state if len(face_state.ids) == len(vertices) else None

    def __init__(self, frame, gray, lm68, face, camera, vertices, settings: FollowSettings,
                 tracker_settings: TrackerSettings):
        ps = init_from_landmarks(frame, lm68, face, camera, vertices, tracker_settings,
                                 source="detector", method="detector")
        self.ps = ps
        self.s = settings
        self.ids = np.asarray(ps.ids)
        self.ibug = np.flatnonzero(self.ids < NIBUG)
        self.skin = np.flatnonzero(self.ids >= NIBUG)
        self.geo = face_geometry(face, ps.ids, ps.vertices, camera, camera_known=False)
        self.uv = np.asarray(ps.uv, np.float64).copy()
        self.conf = np.asarray(ps.confidence, np.float64).copy()
        self.pose = None if ps.pose0 is None else np.asarray(ps.pose0, np.float64)
        self.pose_rms = float(ps.info.get("pose0_rms_px", np.nan))
        self.gray = gray
        f = gray.astype(np.float32)
        self.template = _patches(f, self.uv, settings.patch)
        model = self._model()
        self.offset = np.zeros_like(self.uv) if model is None else self.uv - model

    def _model(self) -> np.ndarray | None:
        if self.pose is None:
            return None
        return project(self.geo.camera, self.pose, self.geo.points)

    def step(self, gray: np.ndarray, lm68: np.ndarray, face_px: float) -> None:
        s = self.s
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
        p0 = np.ascontiguousarray(self.uv, np.float32).reshape(-1, 1, 2)
        lk = {"winSize": (s.flow_window, s.flow_window), "maxLevel": s.pyramid_levels,
              "criteria": crit}
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self.gray, gray, p0, None, **lk)
        pb, stb, _ = cv2.calcOpticalFlowPyrLK(gray, self.gray, p1, None, **lk)
        flow = p1.reshape(-1, 2).astype(np.float64)
        fb = np.linalg.norm(pb.reshape(-1, 2) - self.uv, axis=1)
        good = st.ravel().astype(bool) & stb.ravel().astype(bool) & (fb < s.fb_threshold_px)
        uv = np.where(good[:, None], flow, self.uv)
        det = np.asarray(lm68, np.float64)
        i = self.ibug
        ids = self.ids[i]
        fused = np.where(good[i, None], flow[i] + s.blend * (det[ids] - flow[i]), det[ids])
        uv[i] = fused
        conf = np.ones(len(uv))
        scale = s.disagree_px * max(face_px, 1.0) / 100.0
        disagree = np.linalg.norm(flow[i] - det[ids], axis=1)
        conf[i] = np.where(good[i], 1.0 / (1.0 + (disagree / scale) ** 2), 0.8)
        res = hp.solve_head_pose(uv[i], self.geo.points[i], self.geo.camera, conf[i],
                                 self.geo.rigid[i],
                                 None if self.pose is None else (self.pose[:3], self.pose[3:]))
        if res.ok:
            self.pose, self.pose_rms = res.pose, res.rms_px
        model = self._model()
        if model is not None and len(self.skin):
            k = self.skin
            pred = model[k] + self.offset[k]
            uv[k] = np.where(good[k, None], uv[k] + s.skin_blend * (pred - uv[k]), pred)
            conf[k] = np.where(good[k], 1.0, 0.5) * 0.9
        f = gray.astype(np.float32)
        patch = _patches(f, uv, s.patch)
        ncc = _ncc(patch, self.template)
        conf *= ramp(ncc, s.ncc_low, s.ncc_high)
        if self.pose is not None:
            cosv = view_cos(self.geo.camera, self.pose, self.geo.points, self.geo.normals)
            conf *= np.where(np.isfinite(cosv), ramp(cosv, -0.05, 0.3), 1.0)
        h, w = gray.shape
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        conf = np.where(inside, conf, 0.0)
        update = (conf > 0.5)[:, None, None]
        self.template = np.where(update, (1 - s.template_rate) * self.template
                                 + s.template_rate * patch, self.template)
        self.uv, self.conf, self.gray = uv, conf, gray


def follow_video(frames: Iterable[np.ndarray], face, camera, vertices,
                 settings: FollowSettings | None = None,
                 tracker_settings: TrackerSettings | None = None, fps: float = 0.0,
                 where: str = "video", progress: Callable[[int], None] | None = None,
                 detector: Detector68 | None = None) -> Tracks:
    """Track a real face through ``frames`` (see the module docstring).

    Args:
      face: the face model whose ``vertices`` (n,) the points are (the 68 iBUG first).
      camera: the camera of the frames (a nominal one when unknown: head poses are relative).
      progress: called with the frame index after each frame.
    Returns:
      :class:`~facejax.vision.track.Tracks` with NaN points (confidence 0) and NaN poses in
      the frames without a face, listed in ``info["frames_without_face"]``.
    Raises:
      FacejaxError: no frames, a frame of another size, or no face in any frame.
    """
    s = settings or FollowSettings()
    ts = tracker_settings or TrackerSettings()
    follower = FaceFollower(detector or Detector68())
    vertices = np.asarray(vertices, np.int64)
    n = len(vertices)
    uvs, confs, poses, rms, missing = [], [], [], [], []
    state: _Face | None = None
    placed, size, t0 = 0, None, time.perf_counter()
    for k, frame in enumerate(frames):
        gray8 = to_gray8(frame)
        if size is None:
            size = gray8.shape
        elif gray8.shape != size:
            raise FacejaxError(f"{where}: frame {k} is {gray8.shape[1]}x{gray8.shape[0]}, the "
                               f"first was {size[1]}x{size[0]}")
        lm68 = follower(gray8)
        if lm68 is not None and state is None:
            state = _Face.place(frame, gray8, lm68, face, camera, vertices, s, ts)
            placed += state is not None
        elif lm68 is not None:
            state.step(gray8, lm68, float(np.ptp(lm68[:, 0])))
        if lm68 is None or state is None:
            state = None
            missing.append(k)
            uvs.append(np.full((n, 2), np.nan))
            confs.append(np.zeros(n))
            poses.append(np.full(6, np.nan))
            rms.append(np.nan)
        else:
            uvs.append(state.uv.copy())
            confs.append(state.conf.copy())
            poses.append(np.full(6, np.nan) if state.pose is None else state.pose.copy())
            rms.append(state.pose_rms)
        if progress is not None:
            progress(k)
    if size is None:
        raise FacejaxError(f"{where}: no frames to track")
    if len(missing) == len(uvs):
        raise FacejaxError(f"{where}: no face found in any of its {len(uvs)} frames")
    wall = time.perf_counter() - t0
    info = {"detector": "dlib HOG + 68-point shape predictor (face-recognition-models)",
            "follow": s.to_json(), "frames_without_face": missing, "face_placed": placed,
            "track_s": wall, "track_fps": len(uvs) / wall if wall > 0 else None}
    return Tracks(ids=np.arange(n, dtype=np.int64), vertices=vertices, uv=np.stack(uvs),
                  confidence=np.stack(confs), head_pose=np.stack(poses), pose_rms=np.array(rms),
                  width=int(size[1]), height=int(size[0]), fps=float(fps), method="detector",
                  settings=ts.to_json(), info=info)
