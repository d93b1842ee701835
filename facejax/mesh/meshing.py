"""Triangulate a planar domain with holes so that its image on a 3D surface is well shaped.

A small DistMesh (Persson & Strang, SIAM Review 2004) working in the *surface's* metric: points
live in the 2D domain, bar lengths are measured in 3D, so the relaxed points are evenly spaced on
the surface. Boundary curves (outer outline, hole rims) are sampled beforehand and kept fixed;
a staggered layer of points just inside each curve gives clean rows of triangles along the rims.
Delaunay in the domain plus Lawson flips with the 3D angle criterion finish the job.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from matplotlib.path import Path as MplPath
from scipy.spatial import Delaunay, cKDTree

SurfaceFn = Callable[[np.ndarray], np.ndarray]  # (n, 2) domain -> (n, 3) positions
SizeFn = Callable[[np.ndarray], np.ndarray]  # (n, 2) domain -> (n,) target edge length, m


def resample_closed(curve: Callable[[np.ndarray], np.ndarray], surface: SurfaceFn, size: SizeFn,
                    n_dense: int = 4000, even: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Sample a closed parametric domain curve so that 3D spacing follows ``size``.

    Args:
      curve: t in [0, 1) -> (n, 2) domain points.
      even: force an even count (a mirror-symmetric curve then has a sample at t = 0.5 too).
    Returns:
      (k, 2) domain points, the first at t = 0, ordered along the curve, and their (k,) params.
    """
    t = np.linspace(0.0, 1.0, n_dense + 1)
    pts = curve(t)
    seg = np.linalg.norm(np.diff(surface(pts), axis=0), axis=1)
    h = size(0.5 * (pts[1:] + pts[:-1]))
    s = np.concatenate([[0.0], np.cumsum(seg / h)])
    k = max(int(round(s[-1])), 4)
    if even and k % 2:
        k += 1
    ts = np.interp(np.arange(k) * s[-1] / k, s, t)
    return curve(ts), ts


def resample_open(curve: Callable[[np.ndarray], np.ndarray], surface: SurfaceFn, n_seg: int,
                  n_dense: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """``n_seg + 1`` points equally spaced in 3D arc length along an open curve t in [0, 1].

    Returns:
      (n_seg + 1, 2) domain points and their (n_seg + 1,) curve parameters.
    """
    t = np.linspace(0.0, 1.0, n_dense + 1)
    seg = np.linalg.norm(np.diff(surface(curve(t)), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    ts = np.interp(np.linspace(0.0, s[-1], n_seg + 1), s, t)
    return curve(ts), ts


def _stretch(surface: SurfaceFn, pts: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """3D length per unit domain length along ``direction`` (unit, (n, 2)) at ``pts``."""
    eps = 1e-5
    return np.linalg.norm(surface(pts + eps * direction) - surface(pts), axis=1) / eps


def offset_layer(loop: np.ndarray, surface: SurfaceFn, size: SizeFn, inward_left: bool = True,
                 factor: float = 0.87) -> np.ndarray:
    """Staggered points one triangle height inside a closed polyline (segment midpoints, offset).

    Args:
      loop: (k, 2) closed polyline (domain), ordered.
      inward_left: the meshed side is to the left of the loop's direction.
    """
    a, b = loop, np.roll(loop, -1, axis=0)
    mid = 0.5 * (a + b)
    t = b - a
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1) * (1.0 if inward_left else -1.0)
    seg3 = np.linalg.norm(surface(b) - surface(a), axis=1)
    dist3 = factor * 0.5 * (seg3 + size(mid))
    return mid + n * (dist3 / _stretch(surface, mid, n))[:, None]


class Domain:
    """A planar region: an outer loop minus hole loops (all closed polylines in domain coords)."""

    def __init__(self, outer: np.ndarray, holes: list[np.ndarray]):
        self.outer = MplPath(np.asarray(outer))
        self.holes = [MplPath(np.asarray(h)) for h in holes]

    def inside(self, pts: np.ndarray) -> np.ndarray:
        ok = self.outer.contains_points(pts)
        for h in self.holes:
            ok &= ~h.contains_points(pts)
        return ok


def _orient_ccw(pts: np.ndarray, tri: np.ndarray) -> np.ndarray:
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = tri.copy()
    neg = area < 0
    tri[neg] = tri[neg][:, [0, 2, 1]]
    return tri


def _triangulate(pts: np.ndarray, domain: Domain) -> np.ndarray:
    tri = Delaunay(pts).simplices
    cen = pts[tri].mean(axis=1)
    return _orient_ccw(pts, tri[domain.inside(cen)])


def _bars(tri: np.ndarray) -> np.ndarray:
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def relax(fixed: np.ndarray, free: np.ndarray, domain: Domain, surface: SurfaceFn, size: SizeFn,
          n_iter: int = 120, dt: float = 0.2, fscale: float = 1.2) -> np.ndarray:
    """DistMesh relaxation of the free points (fixed points stay) in the surface metric.

    Args:
      fixed: (nf, 2) fixed domain points (boundary samples, offset layers, landmarks).
      free: (n, 2) initial free domain points.
    Returns:
      (nf + n', 2) points: the fixed ones first, then the surviving free ones.
    """
    nf = len(fixed)
    pts = np.concatenate([fixed, free])
    tri = None
    last = None
    for it in range(n_iter):
        if last is None or np.max(np.linalg.norm(pts - last, axis=1)) > 1e-4 or it % 10 == 0:
            keep = np.ones(len(pts), bool)
            keep[nf:] = domain.inside(pts[nf:])
            pts = pts[keep]
            tri = _triangulate(pts, domain)
            last = pts.copy()
        bars = _bars(tri)
        p3 = surface(pts)
        v3 = p3[bars[:, 1]] - p3[bars[:, 0]]
        L = np.linalg.norm(v3, axis=1)
        hb = size(0.5 * (pts[bars[:, 0]] + pts[bars[:, 1]]))
        L0 = hb * fscale * np.sqrt(np.sum(L**2) / np.sum(hb**2))
        F = np.maximum(L0 - L, 0.0)
        vd = pts[bars[:, 1]] - pts[bars[:, 0]]
        fv = (F / L)[:, None] * vd
        ftot = np.zeros_like(pts)
        np.add.at(ftot, bars[:, 1], fv)
        np.add.at(ftot, bars[:, 0], -fv)
        ftot[:nf] = 0.0
        pts = pts + dt * ftot
    keep = np.ones(len(pts), bool)
    keep[nf:] = domain.inside(pts[nf:])
    return pts[keep]


def _angles3(p3: np.ndarray, a, b, c) -> np.ndarray:
    """Angle at vertex c of triangle (a, b, c), radians."""
    u = p3[a] - p3[c]
    v = p3[b] - p3[c]
    cosang = np.sum(u * v, axis=-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return np.arccos(np.clip(cosang, -1.0, 1.0))


def _cross2(o, a, b) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def flip_to_delaunay(pts: np.ndarray, tri: np.ndarray, p3: np.ndarray, max_pass: int = 30):
    """Lawson edge flips until every interior edge is locally Delaunay in 3D angles.

    A flip is taken only if the quad is strictly convex in the domain, so the domain embedding
    (and with it orientation and manifoldness) is preserved.
    """
    tri = tri.copy()
    for _ in range(max_pass):
        edge_tri: dict[tuple[int, int], int] = {}
        for t, (a, b, c) in enumerate(tri.tolist()):
            edge_tri[(a, b)] = t
            edge_tri[(b, c)] = t
            edge_tri[(c, a)] = t
        touched = np.zeros(len(tri), bool)
        nflip = 0
        for (a, b), t1 in list(edge_tri.items()):
            if a > b or (b, a) not in edge_tri:
                continue
            t2 = edge_tri[(b, a)]
            if touched[t1] or touched[t2]:
                continue
            c = [v for v in tri[t1] if v != a and v != b][0]
            d = [v for v in tri[t2] if v != a and v != b][0]
            if _angles3(p3, a, b, c) + _angles3(p3, b, a, d) <= np.pi + 1e-9:
                continue
            # New triangles (c, a, d) and (d, b, c) must be positively oriented in the domain.
            if _cross2(pts[c], pts[a], pts[d]) <= 0 or _cross2(pts[d], pts[b], pts[c]) <= 0:
                continue
            tri[t1] = [c, a, d]
            tri[t2] = [d, b, c]
            touched[t1] = touched[t2] = True
            nflip += 1
        if nflip == 0:
            break
    return tri


def mesh_domain(fixed: np.ndarray, domain: Domain, surface: SurfaceFn, size: SizeFn,
                seed: int = 0, n_iter: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """Fill ``domain`` with points around the fixed ones and triangulate.

    Returns:
      pts (n, 2) domain points with the fixed points first and in their given order,
      tri (m, 3) triangles, counter-clockwise in the domain.
    """
    lo, hi = domain.outer.vertices.min(0), domain.outer.vertices.max(0)
    hmin = float(np.min(size(fixed)))
    # Initial free points: a jittered grid fine enough everywhere, thinned to the target density
    # (3D area per domain area over h^2), like DistMesh's rejection step.
    rng = np.random.default_rng(seed)
    g = 0.5 * hmin
    xs, ys = np.meshgrid(np.arange(lo[0], hi[0], g), np.arange(lo[1], hi[1], g))
    cand = np.stack([xs.ravel(), ys.ravel()], axis=1)
    cand = cand + rng.uniform(-0.3 * g, 0.3 * g, cand.shape)
    cand = cand[domain.inside(cand)]
    sx = _stretch(surface, cand, np.array([[1.0, 0.0]]))
    sy = _stretch(surface, cand, np.array([[0.0, 1.0]]))
    dens = sx * sy * (g / size(cand)) ** 2 * (2.0 / np.sqrt(3.0))
    cand = cand[rng.uniform(size=len(cand)) < dens]
    # Drop free points too close (in 3D) to fixed points.
    tree = cKDTree(surface(fixed))
    dist, _ = tree.query(surface(cand))
    cand = cand[dist > 0.6 * size(cand)]
    pts = relax(fixed, cand, domain, surface, size, n_iter=n_iter)
    # Final clean-up: free points that ended close to a fixed one are merged away.
    p3 = surface(pts)
    nf = len(fixed)
    dist, _ = cKDTree(p3[:nf]).query(p3[nf:])
    pts = np.concatenate([pts[:nf], pts[nf:][dist > 0.45 * size(pts[nf:])]])
    tri = _triangulate(pts, domain)
    tri = flip_to_delaunay(pts, tri, surface(pts))
    used = np.zeros(len(pts), bool)
    used[tri.ravel()] = True
    if not used[:nf].all():
        raise RuntimeError("mesh_domain: a fixed point was left out of the triangulation")
    remap = np.cumsum(used) - 1
    return pts[used], remap[tri]
