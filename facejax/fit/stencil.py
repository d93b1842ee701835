"""What a template tracker measures: the window-weighted average of the skin's motion.

A tracked point is not the motion of one vertex. The tracker matches a Gaussian-weighted window
(σ ≈ 5 px for the default 21-pixel template), so where the motion field varies across the
window — the brows under AU1/AU4, the nose skin sliding under AU9 — it reports the window's
weighted mean motion: 80–90 % of a brow vertex's motion and half of a nose vertex's, measured
on synthetic clips. Fitting those points as single vertices then under-estimates the muscles
that cause the strongest local motion.

:func:`window_stencil` writes each tracked point as a fixed linear combination of skin
vertices: the tracker's Gaussian window (in pixels, on the first frame) integrated over the
skin triangles around the point's vertex (barycentric samples), limited to the skin within
reach over the surface (a vertex whose path over the skin, in image pixels, is much longer
than its distance in the image lies across the mouth slit or an eye opening, which the
tracker's masks exclude too; a point at such a rim stays its vertex), plus a constant offset
that puts the combination on the vertex at neutral. The observation model
(:mod:`facejax.fit.observe`) then predicts what the tracker reports.

Host-side numpy: built once per fit from the neutral face and the first frame's pose.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import dijkstra

from facejax.mesh.graph import mesh_graph
from facejax.mesh.landmarks import boundary_edges

# Barycentric samples per triangle: a 7-point grid per edge (28 samples).
_GRID = np.linspace(0.0, 1.0, 7)
_BARY = np.array([(a, b, 1.0 - a - b) for a in _GRID for b in _GRID if a + b <= 1.0 + 1e-9])
REACH_SIGMAS = 6.0  # the window's extent, in σ
DETOUR = 1.5  # a vertex whose path over the skin is this much longer than its image distance
# (plus σ) lies across an opening: out of the window
MAX_SUPPORT = 48  # vertices kept per point (the smallest weights dropped)
# A point within this many σ of an open rim (the lips' and lids' margins, the face's outline)
# keeps vertex semantics: the tracker masks such templates to one side of the edge and leans
# on its model prediction there, so it does not report a window average. Measured on three
# tracked clips (seeds 4177, 7019 and the demo's smile): averaging those points too made the
# demo's smile worse (RMSE 0.066 → 0.076), keeping them as vertices left every clip at or
# below its single-vertex figure.
RIM_SIGMAS = 1.0


def window_stencil(skin, faces, vertices, pixels,
                   sigma_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Window-averaging stencils of tracked points.

    Args:
      skin: (nvert, 3) m, the neutral skin.
      faces: (f, 3) skin triangles.
      vertices: (n,) the vertex of each tracked point.
      pixels: (nvert, 2) the skin's projection on the first frame, px.
      sigma_px: the tracker's window weight σ, px (0: every point is its vertex).

    Returns:
      ``(index (n, k) int, weight (n, k), offset (n, 3) m)``: point ``i`` at skin positions
      ``x`` is ``Σ_k weight[i, k] x[index[i, k]] + offset[i]``; the weights sum to 1 and the
      offset puts the point on its vertex at ``skin``.
    """
    skin = np.asarray(skin, np.float64)
    faces = np.asarray(faces, np.int64)
    vertices = np.asarray(vertices, np.int64)
    pixels = np.asarray(pixels, np.float64)
    n, nv = len(vertices), len(skin)
    k = MAX_SUPPORT
    index = np.repeat(vertices[:, None], k, axis=1)
    weight = np.zeros((n, k))
    weight[:, 0] = 1.0
    if not sigma_px > 0:
        return index, weight, np.zeros((n, 3))
    # Paths over the surface measured in image pixels: the window's extent wherever the skin
    # is foreshortened; across an opening the path goes round it, much longer than the gap.
    reach = dijkstra(mesh_graph(np.where(np.isfinite(pixels), pixels, 1e9), faces),
                     indices=vertices, limit=REACH_SIGMAS * sigma_px)
    samples = np.einsum("sc,fck->fsk", _BARY, pixels[faces])  # (f, s, 2)
    rim = np.zeros(nv, bool)
    rim[boundary_edges(faces).ravel()] = True  # the mesh's open edges: lips, lids, the outline
    for i, v in enumerate(vertices):
        if np.any(rim & (reach[i] <= RIM_SIGMAS * sigma_px)):
            continue  # at an opening the tracker's template is masked: the vertex itself
        straight = np.linalg.norm(pixels - pixels[v], axis=1)
        near = np.isfinite(reach[i]) & (reach[i] <= DETOUR * straight + sigma_px)
        tri = np.flatnonzero(near[faces].all(1))
        if tri.size == 0 or not np.isfinite(pixels[v]).all():
            continue  # no whole triangle within reach: the vertex alone
        g = np.exp(-np.sum((samples[tri] - pixels[v]) ** 2, -1) / (2.0 * sigma_px**2))
        w = np.zeros(nv)
        np.add.at(w, faces[tri].ravel(), (g @ _BARY).ravel())
        top = np.argsort(-w)[:k]  # fewer than k on a small mesh: the rest keep weight 0
        if not w[top].sum() > 0:
            continue
        index[i, : len(top)], weight[i, : len(top)] = top, w[top] / w[top].sum()
    offset = skin[vertices] - np.einsum("nk,nkd->nd", weight, skin[index])
    return index, weight, offset
