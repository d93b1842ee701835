"""Head pose per frame from 2D landmarks and the face's 3D points (``cv2.solvePnP``; host).

Convention: the pose ``(r, t)`` is that of :func:`facejax.render.camera.head_pose_transform`:
``x_world = R(r) x_face + t`` (axis-angle ``r`` rad about the face-frame origin, ``t`` m), seen
by a camera with world→camera extrinsics ``(R_c, t_c)``. solvePnP returns the face→camera
transform ``(R_p, t_p)``; since ``R_p = R_c R(r)`` and ``t_p = R_c t + t_c``, the head pose is
``R(r) = R_cᵀ R_p`` and ``t = R_cᵀ (t_p − t_c)``.

Expression moves the mouth, jaw and brows, so by default the pose is solved from the points a
face keeps rigid (nose, eye corners, upper face contour and skin points on the upper face:
:func:`rigid_weights`), then re-solved without points whose reprojection error stands out
(more than ``OUTLIER_FACTOR`` × the median, and at least ``OUTLIER_MIN_PX``).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from facejax.errors import FacejaxError
from facejax.muscles.anatomy import place_muscles
from facejax.muscles.facial import insertion_weights

MIN_CONFIDENCE = 0.5  # points below are dropped
MIN_POINTS = 6  # solvePnP ITERATIVE needs >= 4; fewer than 6 is too fragile to report
OUTLIER_FACTOR = 3.0
OUTLIER_MIN_PX = 1.0
# iBUG-68 points that expression barely moves: upper face contour (0-2, 14-16), nose (27-35),
# eye corners (36, 39, 42, 45).
RIGID_IBUG = (0, 1, 2, 14, 15, 16, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 39, 42, 45)


@dataclasses.dataclass(frozen=True)
class PoseResult:
    """One frame's head pose: ``rvec`` (3,) rad, ``tvec`` (3,) m (head_pose_transform
    convention); ``rms_px`` the reprojection RMS over the points used; ``used`` (n,) bool;
    ``ok`` False when too few points were confident (then rvec/tvec are NaN)."""

    rvec: np.ndarray
    tvec: np.ndarray
    rms_px: float
    used: np.ndarray
    ok: bool

    @property
    def pose(self) -> np.ndarray:
        """(6,) ``rx, ry, rz, tx, ty, tz``."""
        return np.concatenate([self.rvec, self.tvec])


_CAMERA_CACHE: dict[int, tuple] = {}


def _camera_arrays(camera):
    """``(K, R, t)`` as float64 numpy, cached per camera object (jax → numpy is slow per call)."""
    hit = _CAMERA_CACHE.get(id(camera))
    if hit is not None and hit[0] is camera:
        return hit[1]
    arrays = (np.asarray(camera.K, dtype=np.float64), np.asarray(camera.R, dtype=np.float64),
              np.asarray(camera.t, dtype=np.float64))
    if len(_CAMERA_CACHE) > 64:
        _CAMERA_CACHE.clear()
    _CAMERA_CACHE[id(camera)] = (camera, arrays)
    return arrays


def head_to_pnp(camera, rvec, tvec) -> tuple[np.ndarray, np.ndarray]:
    """Head pose → solvePnP's face→camera ``(rvec_p, tvec_p)``."""
    _, Rc, tc = _camera_arrays(camera)
    Rh, _ = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))
    rp, _ = cv2.Rodrigues(Rc @ Rh)
    return rp.ravel(), Rc @ np.asarray(tvec, np.float64).ravel() + tc


def pnp_to_head(camera, rvec_p, tvec_p) -> tuple[np.ndarray, np.ndarray]:
    """solvePnP's face→camera ``(rvec_p, tvec_p)`` → head pose ``(rvec, tvec)``."""
    _, Rc, tc = _camera_arrays(camera)
    Rp, _ = cv2.Rodrigues(np.asarray(rvec_p, np.float64).reshape(3, 1))
    rh, _ = cv2.Rodrigues(Rc.T @ Rp)
    return rh.ravel(), Rc.T @ (np.asarray(tvec_p, np.float64).ravel() - tc)


def rigid_weights(ids, vertices=None, face=None) -> np.ndarray:
    """(n,) prior weights in {0, 1}: 1 for points that expression barely moves.

    iBUG ids in :data:`RIGID_IBUG`; extra skin points (ids >= 68) whose vertex lies on the upper
    face (above the nose base, below the brows, off the mandible) and outside every linear or
    sheet muscle's insertion (the skin points placed on procerus and nasalis move with AU4 and
    AU9) when ``face`` and ``vertices`` are given. Other points get 0 (they are still used when
    too few rigid ones are confident).
    """
    ids = np.asarray(ids, dtype=np.int64)
    w = np.isin(ids, RIGID_IBUG).astype(float)
    if face is not None and vertices is not None:
        lm, v = face.landmarks, face.vertices
        vert = np.asarray(vertices, dtype=np.int64)
        skin = (ids >= 68) & (vert >= 0)
        if np.any(skin) and all(k in lm for k in ("subnasale", "ibug19", "ibug24")):
            y = v[vert[skin], 1]
            lo = v[lm["subnasale"], 1]
            hi = min(v[lm["ibug19"], 1], v[lm["ibug24"], 1]) - 0.006
            jaw = face.mandible[vert[skin]] > 0.05
            moved = np.zeros(int(skin.sum()), bool)
            for g in place_muscles(face):
                if g.kind != "sphincter":
                    moved |= insertion_weights(face, g)[vert[skin]] > 0
            w[skin] = ((y > lo) & (y < hi) & ~jaw & ~moved).astype(float)
    return w


def solve_head_pose(
    uv,
    points3d,
    camera,
    confidence=None,
    weights=None,
    guess: tuple | None = None,
    min_confidence: float = MIN_CONFIDENCE,
    min_points: int = MIN_POINTS,
) -> PoseResult:
    """One frame's head pose from 2D points and their face-frame 3D positions.

    Args:
      uv: (n, 2) pixels. points3d: (n, 3) face-frame positions, m. camera: the
        :class:`~facejax.render.camera.Camera` (intrinsics and world extrinsics).
      confidence: (n,) in [0, 1] or None (all 1); points below ``min_confidence`` are dropped.
      weights: (n,) prior rigidity weights (:func:`rigid_weights`) or None (all rigid); when at
        least ``min_points`` confident points have weight > 0.5 only those are used.
      guess: previous frame's head pose ``(rvec, tvec)`` to warm-start from, or None.
    Returns:
      A :class:`PoseResult`; ``ok`` is False (NaN pose) with fewer than ``min_points`` usable
      points or a failed solve.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    X = np.asarray(points3d, dtype=np.float64).reshape(-1, 3)
    n = len(uv)
    if len(X) != n:
        raise FacejaxError(f"solve_head_pose: {n} image points but {len(X)} 3D points")
    conf = np.ones(n) if confidence is None else np.asarray(confidence, dtype=float)
    good = (conf >= min_confidence) & np.isfinite(uv).all(1) & np.isfinite(X).all(1)
    if weights is not None:
        rigid = good & (np.asarray(weights) > 0.5)
        if rigid.sum() >= min_points:
            good = rigid
    nan = PoseResult(np.full(3, np.nan), np.full(3, np.nan), float("nan"), good, False)
    if good.sum() < min_points:
        return dataclasses.replace(nan, used=np.zeros(n, bool))
    K, _, _ = _camera_arrays(camera)
    use_guess = guess is not None and np.all(np.isfinite(np.concatenate(guess)))
    if use_guess:
        r0, t0 = head_to_pnp(camera, *guess)
    else:  # a frontal start: the face frame seen as the camera sees the world frame
        r0, t0 = head_to_pnp(camera, np.zeros(3), np.zeros(3))
    r0, t0 = r0.reshape(3, 1).copy(), t0.reshape(3, 1).copy()

    def solve(mask, r, t):
        ok, r, t = cv2.solvePnP(X[mask], uv[mask], K, None, r.copy(), t.copy(),
                                useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        return ok, r, t

    ok, r, t = solve(good, r0, t0)
    if not ok or not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))):
        return nan
    proj, _ = cv2.projectPoints(X, r, t, K, None)
    err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
    med = float(np.median(err[good]))
    inl = good & (err <= max(OUTLIER_FACTOR * med, OUTLIER_MIN_PX))
    if inl.sum() >= min_points and inl.sum() < good.sum():
        ok2, r2, t2 = solve(inl, r, t)
        if ok2 and np.all(np.isfinite(r2)) and np.all(np.isfinite(t2)):
            r, t, good = r2, t2, inl
            proj, _ = cv2.projectPoints(X, r, t, K, None)
            err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
    if float(t.ravel()[2]) <= 0:  # the face behind the camera: a mirrored solution
        return nan
    rh, th = pnp_to_head(camera, r, t)
    return PoseResult(rh, th, float(np.sqrt(np.mean(err[good] ** 2))), good, True)


def track_head_pose(
    uv,
    points3d,
    camera,
    confidence=None,
    weights=None,
    min_confidence: float = MIN_CONFIDENCE,
    initial: tuple | None = None,
    progress=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Head pose for every frame, each solve warm-started from the last good one.

    Args:
      uv: (T, n, 2) pixels. points3d: (n, 3) m. confidence: (T, n) or None.
      weights, min_confidence: as :func:`solve_head_pose`. initial: frame-0 guess or None.
      progress: called once per frame, or None.
    Returns:
      poses: (T, 6) ``rx, ry, rz, tx, ty, tz`` (NaN rows where a frame could not be solved).
      rms: (T,) reprojection RMS, pixels (NaN where unsolved).
    """
    uv = np.asarray(uv, dtype=np.float64)
    T = uv.shape[0]
    conf = np.ones(uv.shape[:2]) if confidence is None else np.asarray(confidence, float)
    poses = np.full((T, 6), np.nan)
    rms = np.full(T, np.nan)
    guess = initial
    for k in range(T):
        res = solve_head_pose(uv[k], points3d, camera, conf[k], weights, guess, min_confidence)
        if res.ok:
            poses[k], rms[k] = res.pose, res.rms_px
            guess = (res.rvec, res.tvec)
        if progress is not None:
            progress()
    return poses, rms


def rotation_error_deg(r_est, r_true) -> np.ndarray:
    """Angle of ``R(r_est) R(r_true)ᵀ`` in degrees, for (..., 3) axis-angle vectors."""
    a = np.asarray(r_est, np.float64).reshape(-1, 3)
    b = np.asarray(r_true, np.float64).reshape(-1, 3)
    out = np.empty(len(a))
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            out[i] = np.nan
            continue
        Ra, _ = cv2.Rodrigues(x.reshape(3, 1))
        Rb, _ = cv2.Rodrigues(y.reshape(3, 1))
        c = (np.trace(Ra @ Rb.T) - 1.0) / 2.0
        out[i] = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return out.reshape(np.asarray(r_est).shape[:-1])
