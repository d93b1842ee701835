"""First-frame templates of the tracked points and their refinement into a later frame.

:func:`make_templates` cuts a Gaussian-weighted patch around every point of the first frame;
:func:`refine_affine` matches all of them into a frame at once by Gauss–Newton affine
Lucas–Kanade with gain, bias and an illumination ramp, so no drift accumulates and local
stretch, foreshortening and shading changes are absorbed by the warp. With a known model the
windows are masked to the point's own surface (:func:`model_masks`), so lip and lid points do
not follow the other lip or lid and silhouette points do not follow the background; without
one :func:`half_masks` keeps the own side of the lid and lip margins.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from scipy.ndimage import binary_erosion
from scipy.sparse.csgraph import dijkstra

from facejax.mesh.graph import mesh_graph
from facejax.render.raster import Mesh, Renderer
from facejax.vision.images import F32, gradients, grid, remap

# iBUG points on the far side of an opening from their own surface: the half-window that
# keeps their own lid/lip when no model mask is available ("up" keeps rows above the point).
_HALF_UP = (37, 38, 43, 44, 61, 62, 63)
_HALF_DOWN = (40, 41, 46, 47, 65, 66, 67)


# ----------------------------------------------------------------------------- templates


@dataclasses.dataclass(frozen=True, eq=False)
class Templates:
    """First-frame patches of every point: ``T`` (n, P) intensities, ``W`` (n, P) weights
    (Gaussian × mask, each row summing to 1), ``texture`` (n,) min eigenvalue of the weighted
    structure tensor (gray levels²), ``center`` (n, 2) pixels."""

    T: np.ndarray
    W: np.ndarray
    texture: np.ndarray
    center: np.ndarray


def make_templates(img, center, window: int, sigma: float, masks=None,
                   samples: int | None = None) -> Templates:
    """Sample templates from the smoothed float image ``img`` at ``center`` (n, 2)."""
    dx, dy = grid(window, samples)
    c = np.asarray(center, dtype=np.float64)
    X = c[:, :1] + dx
    Y = c[:, 1:] + dy
    T = remap(img, X, Y).astype(np.float64)
    w = np.exp(-(dx**2 + dy**2) / (2 * sigma**2))[None, :].repeat(len(c), 0)
    if masks is not None:
        w = w * np.asarray(masks, dtype=np.float64).reshape(len(c), -1)
    inside = ((X >= 0) & (X <= img.shape[1] - 1) & (Y >= 0) & (Y <= img.shape[0] - 1))
    w = w * inside
    s = w.sum(1, keepdims=True)
    W = np.where(s > 0, w / np.maximum(s, 1e-300), 0.0)
    gx, gy = gradients(img)
    Gx = remap(gx, X, Y).astype(np.float64)
    Gy = remap(gy, X, Y).astype(np.float64)
    a, b, d = (W * Gx * Gx).sum(1), (W * Gx * Gy).sum(1), (W * Gy * Gy).sum(1)
    lam = 0.5 * (a + d) - np.sqrt(0.25 * (a - d) ** 2 + b * b)
    return Templates(T, W, lam, c)


def texture_factor(tmpl: Templates, noise_level: float, precision: float) -> np.ndarray:
    """(n,) in [0, 1]: ``1 / (1 + (σ_pos / precision)²)`` with the predicted localisation
    error ``σ_pos = noise_level / sqrt(N_eff λ_min)`` of each template (0 for an empty one)."""
    neff = 1.0 / np.maximum((tmpl.W**2).sum(1), 1e-300)
    info = neff * np.maximum(tmpl.texture, 0.0)
    f = info / (info + (noise_level / precision) ** 2)
    return np.where(tmpl.W.sum(1) > 0, f, 0.0)


def _ncc(T, I, W):
    mT = (W * T).sum(1, keepdims=True)
    mI = (W * I).sum(1, keepdims=True)
    a, b = T - mT, I - mI
    cov = (W * a * b).sum(1)
    var = (W * a * a).sum(1) * (W * b * b).sum(1)
    return np.where(var > 1e-12, cov / np.sqrt(np.maximum(var, 1e-300)), 0.0)


def refine_affine(
    img,
    grads,
    tmpl: Templates,
    center,
    A=None,
    iterations: int = 8,
    translation_iterations: int = 2,
    affine: bool = True,
    damping: float = 0.05,
    sigma: float = 3.75,
    window: int = 15,
    ramp: bool = True,
    tol: float = 1e-3,
    samples: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batched Gauss–Newton Lucas–Kanade of every template into ``img``.

    The warp of template offset ``d`` is ``x = c + (I + A) d``; the photometric model
    ``img(x) ≈ g T(d) + b + e·d``: gain, bias and (``ramp``) a linear illumination ramp ``e``,
    which absorbs the change of shading across the window when the face turns under a fixed
    light (otherwise a shading gradient reads as motion). Forward-additive Gauss–Newton on
    ``(A, c, g, b, e)`` with a damping that pulls ``A`` toward its starting value (Baker &
    Matthews 2004, "Lucas-Kanade 20 years on", §3.1; gain and bias as in their part 2).
    Points whose step falls below ``tol`` pixels stop iterating.

    Args:
      img: (H, W) float32 smoothed frame. grads: its ``(Ix, Iy)``.
      tmpl: the :class:`Templates`. center: (n, 2) starting centres, pixels.
      A: (n, 2, 2) starting affine parts (None: zeros).
    Returns:
      center: (n, 2) refined centres. A: (n, 2, 2). ncc: (n,) weighted NCC of the final match.
      ok: (n,) bool: finite, inside the image, a sane warp. cov: (n, 2, 2) covariance of the
        centre per unit image-noise variance (pixels² per gray level²): the translation block
        of the inverse Gauss–Newton Hessian, photometric and affine nuisances marginalised
        out. Along an edge (aperture problem) it is large in the edge's direction.
    """
    Ix, Iy = grads
    stack3 = cv2.merge([np.asarray(img, F32), np.asarray(Ix, F32), np.asarray(Iy, F32)])
    dx, dy = grid(window, samples)
    dxf, dyf = dx.astype(F32), dy.astype(F32)
    n = len(center)
    c = np.array(center, dtype=np.float64, copy=True)
    A = np.zeros((n, 2, 2)) if A is None else np.array(A, dtype=np.float64, copy=True)
    A0 = A.copy()
    nph = 4 if ramp else 2
    ph = np.zeros((n, nph))  # 1 - g, -b, (-ex, -ey): img - T + Pm ph is the residual
    T = tmpl.T.astype(F32)
    W = tmpl.W.astype(F32)
    r2 = (sigma**2) if sigma > 0 else 1.0
    P = T.shape[1]
    cols = [-T, -np.ones_like(T)]
    if ramp:
        cols += [-np.broadcast_to(dxf, T.shape), -np.broadcast_to(dyf, T.shape)]
    Pm = np.stack(cols, -1)  # (n, P, nph) photometric Jacobian, constant
    PmW = Pm * W[:, :, None]
    Hpp = np.matmul(PmW.transpose(0, 2, 1), Pm).astype(np.float64)
    active = np.ones(n, bool)
    H_last = np.zeros((n, 6 + nph, 6 + nph))
    H_last[:, :, :] = np.eye(6 + nph)

    def sample(idx):
        cc, AA = c[idx], A[idx]
        X = cc[:, :1] + (1 + AA[:, 0, :1]) * dx + AA[:, 0, 1:] * dy
        Y = cc[:, 1:] + AA[:, 1, :1] * dx + (1 + AA[:, 1, 1:]) * dy
        return cv2.remap(stack3, X.astype(F32), Y.astype(F32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).reshape(len(idx), P, 3)

    for it in range(iterations):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        m = len(idx)
        S = sample(idx)
        Iw, gx, gy = S[:, :, 0], S[:, :, 1], S[:, :, 2]
        r = Iw - T[idx] + np.matmul(Pm[idx], ph[idx].astype(F32)[:, :, None])[:, :, 0]
        full = affine and it >= translation_iterations
        if full:
            G = np.stack([gx * dxf, gx * dyf, gy * dxf, gy * dyf, gx, gy], -1)
        else:
            G = np.stack([gx, gy], -1)
        ng = G.shape[2]
        GW = G * W[idx, :, None]
        Hgg = np.matmul(GW.transpose(0, 2, 1), G).astype(np.float64)
        Hgp = np.matmul(GW.transpose(0, 2, 1), Pm[idx]).astype(np.float64)
        H = np.empty((m, ng + nph, ng + nph))
        H[:, :ng, :ng] = Hgg
        H[:, :ng, ng:] = Hgp
        H[:, ng:, :ng] = Hgp.transpose(0, 2, 1)
        H[:, ng:, ng:] = Hpp[idx]
        rc = r[:, :, None]
        grad = np.concatenate([np.matmul(GW.transpose(0, 2, 1), rc)[:, :, 0],
                               np.matmul(PmW[idx].transpose(0, 2, 1), rc)[:, :, 0]],
                              1).astype(np.float64)
        na = ng - 2
        htt = 0.5 * (H[:, na, na] + H[:, na + 1, na + 1]) + 1e-9  # translation curvature
        k = ng + nph
        di = np.arange(k)
        H[:, di, di] += 1e-6 * np.maximum(H[:, di, di], htt[:, None]) + 1e-12
        if full:
            lam = damping * htt * r2
            H[:, di[:4], di[:4]] += lam[:, None]
            grad[:, :4] += lam[:, None] * (A[idx] - A0[idx]).reshape(m, 4)
        delta = -np.linalg.solve(H, grad[:, :, None])[:, :, 0]
        delta = np.where(np.isfinite(delta), delta, 0.0)
        if full:
            A[idx] += delta[:, :4].reshape(m, 2, 2)
            H_last[idx] = H
        # Cap a single translation step at the window radius (a diverging point stays bounded).
        step = delta[:, na:na + 2]
        sn = np.linalg.norm(step, axis=1, keepdims=True)
        c[idx] += step * np.minimum(1.0, (window / 2) / np.maximum(sn, 1e-12))
        ph[idx] += delta[:, na + 2:]
        if full or not affine:
            if not affine:
                H_last[idx, 4:, 4:] = H
            active[idx[sn[:, 0] < tol]] = False
    S = sample(np.arange(n))
    ncc = _ncc(T.astype(np.float64), S[:, :, 0].astype(np.float64), W.astype(np.float64))
    sv = np.linalg.svd(np.eye(2) + A, compute_uv=False)
    h, w = img.shape
    g = 1.0 - ph[:, 0]
    ok = (np.all(np.isfinite(c), axis=1) & (sv[:, 1] > 0.5) & (sv[:, 0] < 2.0)
          & (c[:, 0] >= 0) & (c[:, 0] <= w - 1) & (c[:, 1] >= 0) & (c[:, 1] <= h - 1)
          & (g > 0.3) & (g < 3.0))
    # W sums to 1, so for per-pixel noise s the covariance is ≈ s² H⁻¹ / N_eff.
    neff = 1.0 / np.maximum((tmpl.W**2).sum(1), 1e-300)
    with np.errstate(all="ignore"):
        try:
            cov = np.linalg.inv(H_last)[:, 4:6, 4:6] / neff[:, None, None]
        except np.linalg.LinAlgError:
            cov = np.full((n, 2, 2), np.inf)
    cov = np.where(np.isfinite(cov).all(axis=(1, 2))[:, None, None], cov, 1e6 * np.eye(2))
    return c, A, ncc, ok, cov


# ----------------------------------------------------------------------------- model masks


def model_masks(face, camera, vertices, center, window: int, vertex_positions=None,
                samples: int | None = None) -> np.ndarray:
    """(n, samples, samples) masks of each point's own surface in the first frame.

    A template pixel is kept when it shows the face (not the background or the eyes), its
    surface point is reached from the point's vertex over the mesh by a path not much longer
    than the straight line (so not across the mouth slit or an eye opening), and it lies near
    the vertex's tangent plane (not on a nearer or farther fold, e.g. the nose over the cheek).

    Args:
      face: the :class:`~facejax.mesh.FaceMesh`. camera: the (posed) camera of frame 0.
      vertices: (n,) vertex per point (-1: no mask, all ones). center: (n, 2) template centres.
      vertex_positions: (nvert, 3) the surface at frame 0 (default ``face.vertices``).
    """
    V = face.vertices if vertex_positions is None else np.asarray(vertex_positions, float)
    vertices = np.asarray(vertices, dtype=np.int64)
    n = len(vertices)
    m_ax = window if samples is None else samples
    masks = np.ones((n, m_ax, m_ax))
    has = vertices >= 0
    if not np.any(has):
        return masks
    mesh_id, face_id, bary = Renderer(camera).render_ids(Mesh(V, face.faces))
    on = mesh_id == 0
    H, Wd = on.shape
    geo = dijkstra(mesh_graph(V, face.faces), indices=vertices[has], limit=0.06)
    normals = face.replace(vertices=V).vertex_normals()
    gx, gy = grid(window, samples)
    gx, gy = gx.reshape(m_ax, m_ax), gy.reshape(m_ax, m_ax)
    for row, i in enumerate(np.flatnonzero(has)):
        cols = np.rint(center[i][0] + gx).astype(int)
        rows = np.rint(center[i][1] + gy).astype(int)
        inside = (cols >= 0) & (cols < Wd) & (rows >= 0) & (rows < H)
        cc, rr = np.clip(cols, 0, Wd - 1), np.clip(rows, 0, H - 1)
        m = inside & on[rr, cc]
        f = face.faces[np.where(m, face_id[rr, cc], 0)]  # (w, w, 3)
        X = np.einsum("abk,abkc->abc", bary[rr, cc], V[f])
        vi = V[vertices[i]]
        e3 = np.linalg.norm(X - vi, axis=-1)
        g = np.min(geo[row][f] + np.linalg.norm(X[:, :, None, :] - V[f], axis=-1), axis=-1)
        plane = np.abs((X - vi) @ normals[vertices[i]])
        m &= np.isfinite(g) & (g <= 1.6 * e3 + 0.002) & (plane <= 0.35 * e3 + 0.0015)
        masks[i] = m
    return _erode(masks)


def _erode(masks: np.ndarray) -> np.ndarray:
    """Drop the samples on the edge of each partial mask (3×3 erosion inside the window): the
    pixels at an opening or silhouette change appearance as it opens or slides, so a template
    keeps only its own surface's interior. Full masks stay full."""
    m = np.asarray(masks) > 0.5
    er = binary_erosion(m, structure=np.ones((1, 3, 3), bool), border_value=1)
    keep_full = m.all(axis=(1, 2))
    er[keep_full] = True
    # Never erode a mask away entirely: fall back to the uneroded one.
    empty = ~er.any(axis=(1, 2))
    er[empty] = m[empty]
    return er.astype(float)


def half_masks(ids, window: int, samples: int | None = None) -> np.ndarray:
    """(n, samples, samples) masks without a model: the upper half window for iBUG points on
    the lower edge of an upper lid or lip, the lower half for the opposite ones, else all."""
    m_ax = window if samples is None else samples
    d = grid(window, samples)[1].reshape(m_ax, m_ax)
    masks = np.ones((len(ids), m_ax, m_ax))
    ids = np.asarray(ids)
    masks[np.isin(ids, _HALF_UP)] = (d <= 0.5).astype(float)
    masks[np.isin(ids, _HALF_DOWN)] = (d >= -0.5).astype(float)
    return _erode(masks)
