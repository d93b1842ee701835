"""The face model's shape space at the tracked points: a physical prior for the tracker.

A template match fails where the skin changes appearance most: mouth corners compressed by a
smile, inner lip rims as the mouth opens, the jaw contour on weak texture. The tracker then
predicts those points from the others. Nearest neighbours alone do it poorly where the motion
field is strongly non-uniform (the lips, the jaw), so the prediction starts from the face
model itself: the reduced basis of :mod:`facejax.face.reduced` (tissue displacement modes learned
from the muscle, jaw and lid responses of the full simulator) interpolated at the points and
rotated with the mandible about the jaw hinge (lid motion is left to the modes).

Each frame the tracker fits the head pose, the mode amplitudes ``q`` and the jaw angle to its
well-tracked points by Gauss–Newton:

    min  Σ_i w_i |π(pose, X_i(q, jaw)) − u_i|² / σ²  +  qᵀ K q / E₀  +  (jaw / θ₀)²

with ``K`` the reduced stiffness (the deformation energy is the prior: shapes the tissue makes
easily cost little), ``E₀`` the energy scale of an expression, and σ the tracking noise in
pixels, with Huber weights (a mis-tracked anchor pulls linearly). The fitted shape's projection
is the prediction for every point.

Host-side numpy (float64): the tracker's outer loop is numpy and OpenCV.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from facejax.vision import headpose as hp

# Prior scales: pixel noise of a tracked point, the elastic energy (J) of a strong expression
# (the default of TrackerSettings.shape_energy), a jaw opening (rad) the prior barely resists,
# and the residual (px) beyond which a point's weight falls off (Huber: a mis-tracked anchor
# pulls the shape linearly, not quadratically).
NOISE_PX = 0.5
EXPRESSION_ENERGY = 2e-3
JAW_SCALE = 0.3
HUBER_PX = 2.0
# The tracker's prior keeps the basis's leading modes only: with all 158 of the basis with the
# mouth's pair snapshots, the shape fitted to the tracked points followed their errors, and the
# 68 landmarks of the smile-to-surprise clip were tracked at 0.45 / 1.62 px (mean / p95; 0.37 /
# 1.18 with the 96-mode basis); 144 modes gave 0.43 / 1.53, 128 0.39 / 1.33 and 96 0.39 / 1.38.
# 96 lost the chin raiser with the jaw dropping (6133's activation RMSE over every muscle 0.064
# against 0.049 with 128; 2026-12-21, the 18 tracked clips of tests/test_fit_accuracy.py).
SHAPE_MODES = 128


@dataclasses.dataclass(frozen=True)
class ShapeModel:
    """The shape space at ``n`` points: ``mean`` (n, 3) m, the neutral face; ``modes``
    (n, 3, r) m per unit ``q``; ``stiffness_sqrt`` (r, r) with ``LᵀL = K`` (N/m) the reduced
    stiffness; ``mandible`` (n,) mandible weights; ``hinge`` (origin (3,), unit axis (3,)) m."""

    mean: np.ndarray
    modes: np.ndarray
    stiffness_sqrt: np.ndarray
    mandible: np.ndarray
    hinge: tuple[np.ndarray, np.ndarray]

    @property
    def rank(self) -> int:
        return self.modes.shape[-1]


def shape_model(surface_faces, model, basis, points, max_distance: float = 0.003,
                max_modes: int = SHAPE_MODES) -> ShapeModel:
    """:class:`ShapeModel` at face-frame ``points`` (n, 3) m of a :class:`facejax.face.model.
    FaceModel` with skin triangles ``surface_faces`` (f, 3) and its :class:`facejax.face.reduced.
    ReducedBasis`: the modes and mandible weights are interpolated (barycentric) at each
    point's nearest place on the model's neutral skin, so the points may lie on another
    Loop level of the same face. The mean is ``points`` itself. A point that is NaN or farther
    than ``max_distance`` (m) from the skin gets NaN and takes no part in the fit. Only the
    basis's leading ``max_modes`` modes are used, with the stiffness restricted to them."""
    import trimesh

    points = np.asarray(points, np.float64)
    nv = model.nvert
    skin = np.asarray(basis.origin, np.float64)[:nv]
    r = min(max_modes, basis.rank)
    modes = np.asarray(basis.basis, np.float64)[:nv, :, :r]
    mandible = np.asarray(model.mandible, np.float64)
    ok = np.isfinite(points).all(1)
    mean = np.full_like(points, np.nan)
    point_modes = np.zeros((len(points), 3, modes.shape[-1]))
    point_mandible = np.zeros(len(points))
    if np.any(ok):
        mesh = trimesh.Trimesh(skin, np.asarray(surface_faces), process=False)
        near, dist, tri = trimesh.proximity.closest_point(mesh, points[ok])
        corners = np.asarray(surface_faces)[tri]
        bary = trimesh.triangles.points_to_barycentric(skin[corners], near)
        idx = np.flatnonzero(ok)
        close = dist <= max_distance
        mean[idx[close]] = points[idx[close]]
        point_modes[idx] = np.einsum("nc,ncdr->ndr", bary, modes[corners])
        point_mandible[idx] = np.einsum("nc,nc->n", bary, mandible[corners])
    hinv = np.asarray(basis.stiffness_inv, np.float64)
    k = np.linalg.inv(0.5 * (hinv + hinv.T))[:r, :r]
    w, u = np.linalg.eigh(0.5 * (k + k.T))
    L = (u * np.sqrt(np.maximum(w, 0.0))).T
    hinge = np.asarray(model.hinge, np.float64)
    axis = hinge[0] - hinge[1]
    return ShapeModel(mean, point_modes, L, point_mandible,
                      (0.5 * (hinge[0] + hinge[1]), axis / np.linalg.norm(axis)))


def _rotate(p, origin, axis, angle):
    r = p - origin
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    along = (r @ axis)[:, None] * axis
    return origin + r * c + np.cross(axis, r) * s + along * (1.0 - c)


def deform(shape: ShapeModel, q: np.ndarray, jaw: float) -> np.ndarray:
    """(n, 3) m: the points at mode amplitudes ``q`` (r,) and jaw angle ``jaw`` (rad)."""
    y = shape.mean + shape.modes @ q
    return _rotate(y, *shape.hinge, jaw * shape.mandible)


def _jacobian_points(shape, q, jaw):
    """(n, 3, r + 1): ∂X/∂(q, jaw)."""
    origin, axis = shape.hinge
    ang = jaw * shape.mandible
    c, s = np.cos(ang)[:, None, None], np.sin(ang)[:, None, None]
    m = shape.modes  # rotate each mode direction (no origin)
    ax = axis[None, :, None]
    along = np.einsum("k,nkr->nr", axis, m)[:, None, :] * ax
    cross = np.cross(axis[None, :, None], m, axisa=1, axisb=1, axisc=1)
    dq = m * c + cross * s + along * (1.0 - c)
    y = shape.mean + shape.modes @ q
    r = y - origin
    dang = (-r * np.sin(ang)[:, None] + np.cross(axis, r) * np.cos(ang)[:, None]
            + (r @ axis)[:, None] * axis * np.sin(ang)[:, None])
    djaw = (dang * shape.mandible[:, None])[:, :, None]
    return np.concatenate([dq, djaw], axis=2)


@dataclasses.dataclass
class ShapeFit:
    """The state of the per-frame fit: PnP pose ``(rvec_p, tvec_p)``, ``q`` (r,), ``jaw``."""

    rvec_p: np.ndarray
    tvec_p: np.ndarray
    q: np.ndarray
    jaw: float = 0.0


def start_fit(shape: ShapeModel, camera, pose) -> ShapeFit:
    rp, tp = hp.head_to_pnp(camera, pose[:3], pose[3:])
    return ShapeFit(rp, tp, np.zeros(shape.rank), 0.0)


def project(shape: ShapeModel, camera, fit: ShapeFit) -> np.ndarray:
    """(n, 2) pixels of the fitted shape."""
    K = hp._camera_arrays(camera)[0]
    X = deform(shape, fit.q, fit.jaw)
    p, _ = cv2.projectPoints(X, fit.rvec_p, fit.tvec_p, K, None)
    return p.reshape(-1, 2)


def head_pose(camera, fit: ShapeFit) -> np.ndarray:
    r, t = hp.pnp_to_head(camera, fit.rvec_p, fit.tvec_p)
    return np.concatenate([r, t])


def fit_shape(shape: ShapeModel, camera, uv, weight, fit: ShapeFit, iterations: int = 3,
              noise_px: float = NOISE_PX, energy: float = EXPRESSION_ENERGY,
              jaw_scale: float = JAW_SCALE) -> ShapeFit:
    """Gauss–Newton steps of the shape fit from ``fit`` to pixels ``uv`` (n, 2) with weights
    ``weight`` (n,) in [0, 1] (0: unused), iteratively reweighted (Huber, :data:`HUBER_PX`);
    returns the new :class:`ShapeFit`, or ``fit`` itself when fewer than 6 points are usable
    or a step goes non-finite."""
    K = hp._camera_arrays(camera)[0]
    use = (weight > 0) & np.isfinite(uv).all(1) & np.isfinite(shape.mean).all(1)
    if use.sum() < 6:
        return fit
    w0 = np.sqrt(weight[use]) / noise_px
    sub = dataclasses.replace(shape, mean=shape.mean[use], modes=shape.modes[use],
                              mandible=shape.mandible[use])  # the points in the fit only
    r = shape.rank
    prior = np.zeros((r + 1, r + 1))
    Ls = shape.stiffness_sqrt / np.sqrt(energy)
    prior[:r, :r] = Ls.T @ Ls
    prior[r, r] = 1.0 / jaw_scale**2
    rp, tp, q, jaw = fit.rvec_p.copy(), fit.tvec_p.copy(), fit.q.copy(), float(fit.jaw)
    for _ in range(iterations):
        X = deform(sub, q, jaw)
        p, J = cv2.projectPoints(X, rp, tp, K, None)
        p = p.reshape(-1, 2)
        dist = np.linalg.norm(p - uv[use], axis=1)
        w = w0 * np.sqrt(np.minimum(1.0, HUBER_PX / np.maximum(dist, 1e-12)))
        J = J.reshape(-1, 2, J.shape[1])
        jpose = J[:, :, :6]  # ∂uv/∂(rvec, tvec)
        R, _ = cv2.Rodrigues(rp.reshape(3, 1))
        jX = np.einsum("nak,kj->naj", J[:, :, 3:6], R)  # ∂uv/∂X = ∂uv/∂t · R
        jz = np.einsum("naj,njm->nam", jX, _jacobian_points(sub, q, jaw))
        A = np.concatenate([jpose, jz], axis=2) * w[:, None, None]
        res = (p - uv[use]) * w[:, None]
        A = A.reshape(-1, A.shape[2])
        H = A.T @ A
        z = np.concatenate([q, [jaw]])
        H[6:, 6:] += prior
        g = A.T @ res.ravel()
        g[6:] += prior @ z
        H[np.diag_indices_from(H)] += 1e-9 * (1.0 + np.diag(H))
        d = -np.linalg.solve(H, g)
        rp, tp = rp + d[:3], tp + d[3:6]
        q, jaw = q + d[6:6 + r], jaw + d[-1]
    if not (np.all(np.isfinite(d)) and np.all(np.isfinite(q))):
        return fit
    return ShapeFit(rp, tp, q, jaw)
