"""The bundled generic face: built procedurally, anthropometric, with a mouth slit and eye openings.

``generic_face(level)`` meshes the domain of :mod:`facejax.mesh.shape` once (level 0, ~1.1k
vertices, every landmark a fixed vertex), then refines by splitting each triangle into four with
the Loop-subdivision vertex order (originals first, vertex ``n + k`` on edge ``k``) and
re-evaluates the procedural surface at the new vertices' domain points, so detail stays sharp and
landmark indices carry over unchanged. New rim and outline vertices are put back on their
analytic curves. Every level is annotated by :func:`facejax.mesh.skull.annotate_face`, the same
code that annotates imported faces.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from facejax.config.choices import DEFAULT_LEVEL
from facejax.mesh import layout as L
from facejax.mesh.facemesh import FaceMesh
from facejax.mesh.meshing import Domain, mesh_domain, offset_layer
from facejax.mesh.skull import annotate_face
from facejax.mesh.subdivide import refine_rims, subdivide_topology
from facejax.mesh.texture import frontal_uv, skin_texture

MESH_SEED = 7


@dataclasses.dataclass(frozen=True)
class DomainMesh:
    """A triangulated domain: the generic face before it is put into 3D.

    Attributes:
      pts: (n, 2) domain points.
      faces: (m, 3) triangles (counter-clockwise in the domain = outward in 3D).
      curve: (n,) boundary-curve id per vertex (-1 inside), see :mod:`facejax.mesh.layout`.
      param: (n,) curve parameter of boundary vertices (nan inside).
      landmarks: name -> vertex index.
      rims: rim name -> vertex indices (increasing x).
    """

    pts: np.ndarray
    faces: np.ndarray
    curve: np.ndarray
    param: np.ndarray
    landmarks: dict
    rims: dict


def _fixed_points(lay: L.Layout) -> np.ndarray:
    """Layout points plus a staggered row just outside each hole rim (clean rim triangles)."""
    extra = []
    pts = lay.points
    size = L.size_field
    for cid in (1, 2, 3):
        loop = pts[lay.loops[cid]]
        area = 0.5 * np.sum(loop[:, 0] * np.roll(loop[:, 1], -1) - np.roll(loop[:, 0], -1)
                            * loop[:, 1])
        # The mesh lies outside a hole: to the right of a counter-clockwise loop.
        extra.append(offset_layer(loop, L.surface2, size, inward_left=area < 0))
    extra = np.concatenate(extra)
    # Landmarks win over the offset rows: drop offset points too close (3D) to any fixed point.
    p3 = L.surface2(pts)
    e3 = L.surface2(extra)
    d = np.linalg.norm(e3[:, None, :] - p3[None, :, :], axis=-1).min(axis=1)
    extra = extra[d > 0.6 * size(extra)]
    # ... and offset points too close to each other (rows of two holes never meet, but corners).
    e3 = L.surface2(extra)
    h = size(extra)
    keep: list[int] = []
    for i in range(len(extra)):
        if not keep or np.min(np.linalg.norm(e3[keep] - e3[i], axis=1)) > 0.5 * h[i]:
            keep.append(i)
    return np.concatenate([pts, extra[keep]])


@functools.lru_cache(maxsize=1)
def domain_mesh0() -> DomainMesh:
    """The level-0 domain triangulation (deterministic; a couple of seconds, cached)."""
    lay = L.layout()
    fixed = _fixed_points(lay)
    domain = Domain(lay.points[lay.loops[0]], [lay.points[lay.loops[c]] for c in (1, 2, 3)])
    pts, tri = mesh_domain(fixed, domain, L.surface2, L.size_field, seed=MESH_SEED)
    n = len(pts)
    nl = len(lay.points)
    curve = np.full(n, -1, dtype=np.int64)
    param = np.full(n, np.nan)
    curve[:nl], param[:nl] = lay.curve, lay.param
    return DomainMesh(pts, tri, curve, param, dict(lay.landmarks), dict(lay.rims))


def _arclength_midpoints(pa: np.ndarray, pb: np.ndarray, nsamp: int = 8) -> np.ndarray:
    """Domain points on segments pa-pb halfway along the segments' 3D images.

    Where the surface map is strongly non-linear (under the chin, the nose's underside) the
    domain midpoint is not the 3D midpoint and the child triangles would be skewed.
    """
    t = np.linspace(0.0, 1.0, nsamp + 1)
    seg = pa[:, None, :] + t[None, :, None] * (pb - pa)[:, None, :]
    p3 = L.surface2(seg.reshape(-1, 2)).reshape(len(pa), nsamp + 1, 3)
    cum = np.concatenate(
        [np.zeros((len(pa), 1)), np.cumsum(np.linalg.norm(np.diff(p3, axis=1), axis=2), axis=1)],
        axis=1,
    )
    half = 0.5 * cum[:, -1:]
    k = np.clip(np.sum(cum < half, axis=1) - 1, 0, nsamp - 1)
    rows = np.arange(len(pa))
    c0, c1 = cum[rows, k], cum[rows, k + 1]
    tm = t[k] + (half[:, 0] - c0) / np.maximum(c1 - c0, 1e-300) * (t[1] - t[0])
    return pa + tm[:, None] * (pb - pa)


def _refine(dm: DomainMesh) -> DomainMesh:
    """Split each triangle in four (Loop vertex order); boundary midpoints go back on curve."""
    n = len(dm.pts)
    faces, edges, count = subdivide_topology(dm.faces, n)
    a, b = edges[:, 0], edges[:, 1]
    mid = _arclength_midpoints(dm.pts[a], dm.pts[b])
    curve = np.full(len(edges), -1, dtype=np.int64)
    param = np.full(len(edges), np.nan)
    on = (count == 1) & (dm.curve[a] >= 0) & (dm.curve[a] == dm.curve[b])
    fns = L.curves()
    for cid in np.unique(dm.curve[a][on]):
        sel = on & (dm.curve[a] == cid)
        ta, tb = dm.param[a][sel], dm.param[b][sel]
        # Mid-parameter the short way round the periodic curve.
        dt = np.mod(tb - ta + 0.5, 1.0) - 0.5
        tm = np.mod(ta + 0.5 * dt, 1.0)
        mid[sel] = fns[cid](tm)
        curve[sel], param[sel] = cid, tm
    pts = np.concatenate([dm.pts, mid])
    return DomainMesh(
        pts=pts,
        faces=faces,
        curve=np.concatenate([dm.curve, curve]),
        param=np.concatenate([dm.param, param]),
        landmarks=dict(dm.landmarks),
        rims=refine_rims(dm.rims, edges, n),
    )


@functools.lru_cache(maxsize=4)
def domain_mesh(level: int) -> DomainMesh:
    """The domain triangulation at a subdivision level (cached)."""
    if level < 0:
        raise ValueError(f"level must be >= 0, got {level}")
    return domain_mesh0() if level == 0 else _refine(domain_mesh(level - 1))


@functools.lru_cache(maxsize=4)
def generic_face(level: int = DEFAULT_LEVEL) -> FaceMesh:
    """The bundled generic face at a Loop-subdivision level.

    Level 0 has ~1.1k vertices, level 1 ~4.4k, level 2 ~17.4k; landmark indices are the same at
    every level. The result is cached: treat its arrays as read-only.

    Args:
      level: subdivision level, >= 0.
    Returns:
      a fully annotated :class:`FaceMesh` in the face frame (metres).
    """
    dm = domain_mesh(int(level))
    verts = L.surface2(dm.pts)
    face = annotate_face(
        verts,
        dm.faces,
        dm.landmarks,
        uv=frontal_uv(verts),
        texture=skin_texture(),
        name=f"generic-L{level}",
        rims=dm.rims,
        level=int(level),
        fill_landmarks=False,
    )
    # The result is cached and shared: make its arrays read-only so no caller corrupts it.
    for arr in (face.vertices, face.faces, face.uv, face.thickness, face.mandible, face.hinge,
                face.langer, face.texture, *face.rims.values()):
        arr.setflags(write=False)
    return face
