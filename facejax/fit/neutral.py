"""The person's neutral face, so that muscles explain expression and not identity.

A real person's face differs from the generic face in its proportions (eye spacing, mouth width,
jaw line). Fitted as it is, that difference would be explained by muscles held active through
the whole clip. So before the expressions are fitted:

1. **Neutral frames** (:func:`neutral_frames`): the frames whose expressive points (brows,
   eyes, nose, mouth) the generic neutral face, posed rigidly, explains best: the person's
   identity misfits every frame alike, an expression adds to it.
2. **Identity offsets** (:func:`neutral_offsets`): on those frames, with every control at zero,
   the head poses and one offset per feature point (m, face frame, shared by every frame) are
   fitted so that the neutral model plus the offsets lands on the tracked points. Offsets are
   regularised towards zero with a prior of :data:`OFFSET_PRIOR_M` (along the viewing rays,
   which one view cannot see, that prior is all there is).

The offsets then move with the face in every frame (:class:`facejax.fit.observe.Observer`'s
``offset``), and the fit's controls describe the person's expression relative to their neutral.
"""

from __future__ import annotations

import numpy as np

from facejax.fit.observe import NFIT, Observer, points_3d
from facejax.render.camera import posed_camera
from facejax.vision.headpose import solve_head_pose

NEUTRAL_SHARE = 0.1  # the share of a clip's frames taken as its neutral (at least 1, at most 10)
OFFSET_PRIOR_M = 0.004  # prior spread of a point's identity offset, m
PIXEL_SIGMA = 1.0  # the tracked points' noise in the offsets' cost, px
ITERATIONS = 4


EXPRESSIVE = np.arange(17, 68)  # iBUG brows, nose, eyes and mouth: what expressions move


def neutral_frames(obs: Observer, uv: np.ndarray, confidence: np.ndarray, ids: np.ndarray,
                   share: float = NEUTRAL_SHARE) -> np.ndarray:
    """Rows of the clip's neutral frames: those whose brow, eye, nose and mouth points (iBUG
    17-67 of ``ids``) the generic neutral face, posed rigidly, explains best. The person's
    identity adds the same misfit to every frame and an expression adds its own on top, so
    the least misfit marks the least expression, whichever expression the clip holds most.
    At least one frame, at most ten."""
    dtype = obs.basis.origin.dtype
    base = np.asarray(points_3d(obs, np.zeros(NFIT, dtype), np.zeros(obs.basis.rank, dtype)),
                      np.float64)
    rows = np.flatnonzero(np.isin(ids, EXPRESSIVE))
    i36, i45 = (np.flatnonzero(ids == k) for k in (36, 45))
    misfit = np.full(len(uv), np.inf)
    for k in range(len(uv)):
        res = solve_head_pose(uv[k], base, obs.camera, confidence[k])
        if not res.ok:
            continue
        cam = posed_camera(obs.camera, res.pose[:3], res.pose[3:])
        proj, _ = _projection_jacobian(cam, base[rows])
        seen = confidence[k][rows] > 0
        iod = np.linalg.norm(uv[k][i36] - uv[k][i45]) if len(i36) and len(i45) else 1.0
        if seen.sum() >= 10:
            misfit[k] = np.sqrt(np.mean(np.sum((proj[seen] - uv[k][rows][seen]) ** 2, -1)))
            misfit[k] /= max(float(iod), 1e-9)
    n = int(np.clip(round(share * len(uv)), 1, 10))
    return np.sort(np.argsort(misfit)[:n])


def _projection_jacobian(cam, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(uv (n, 2), d uv / d X (n, 2, 3)) of face-frame points ``X`` through camera ``cam``."""
    R, t = np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)
    fx, fy = float(cam.fx), float(cam.fy)
    pc = X @ R.T + t
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    uv = np.stack([fx * x / z + float(cam.cx), fy * y / z + float(cam.cy)], 1)
    dpc = np.zeros((len(X), 2, 3))
    dpc[:, 0, 0], dpc[:, 0, 2] = fx / z, -fx * x / z**2
    dpc[:, 1, 1], dpc[:, 1, 2] = fy / z, -fy * y / z**2
    return uv, dpc @ R


def neutral_offsets(obs: Observer, uv: np.ndarray, confidence: np.ndarray,
                    poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(offsets (n, 3) m, poses (K, 6), residual px)``: the identity offsets of the feature
    points and the head poses of the neutral frames ``uv`` (K, n, 2) px (confidence (K, n),
    starting poses ``poses`` (K, 6)), every control at zero (see the module docstring).
    ``residual``: the mean distance of the points from the offset neutral model, px."""
    dtype = obs.basis.origin.dtype
    base = np.asarray(points_3d(obs, np.zeros(NFIT, dtype), np.zeros(obs.basis.rank, dtype)),
                      np.float64)
    n = len(base)
    offsets = np.zeros((n, 3))
    poses = np.asarray(poses, np.float64).copy()
    prior = (PIXEL_SIGMA / OFFSET_PRIOR_M) ** 2 * np.eye(3)
    for _ in range(ITERATIONS):
        X = base + offsets
        for k in range(len(uv)):
            res = solve_head_pose(uv[k], X, obs.camera, confidence[k],
                                  guess=(poses[k, :3], poses[k, 3:]))
            if res.ok:
                poses[k] = res.pose
        lhs = np.broadcast_to(prior, (n, 3, 3)).copy()
        rhs = -(offsets[:, :, None] * prior[None]).sum(1)  # the prior's pull to zero
        for k in range(len(uv)):
            cam = posed_camera(obs.camera, poses[k, :3], poses[k, 3:])
            proj, J = _projection_jacobian(cam, X)
            w = confidence[k][:, None, None]
            r = uv[k] - proj
            ok = np.isfinite(r).all(1)
            Jw = np.where(ok[:, None, None], J * w, 0.0)
            lhs += np.einsum("nij,nik->njk", Jw, J)
            rhs += np.einsum("nij,ni->nj", Jw, np.where(ok[:, None], r, 0.0))
        offsets = offsets + np.linalg.solve(lhs, rhs[..., None])[..., 0]
    err = []
    for k in range(len(uv)):
        cam = posed_camera(obs.camera, poses[k, :3], poses[k, 3:])
        proj, _ = _projection_jacobian(cam, base + offsets)
        seen = confidence[k] > 0
        err.append(np.linalg.norm(proj[seen] - uv[k][seen], axis=1).mean())
    return offsets, poses, float(np.mean(err))
