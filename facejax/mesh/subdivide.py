"""Loop subdivision (Loop 1987) of an open face mesh, carrying landmarks, rims and attributes.

One level splits every triangle into four. Vertex order is a contract: the ``nvert`` original
vertices keep their indices (so landmark indices carry over unchanged) and the new edge vertices
follow, vertex ``nvert + k`` on edge ``k`` of :func:`edge_table`. The open boundary and the hole
rims (mouth slit, eye openings) use the boundary rules (cubic B-spline along the boundary,
Hoppe et al. 1994), so the holes stay holes with sharp rims.
"""

from __future__ import annotations

import numpy as np

from facejax.mesh.facemesh import FaceMesh


def edge_table(faces: np.ndarray):
    """Unique undirected edges and, per face, the index of each of its three edges.

    Returns:
      edges: (ne, 2) int64 vertex pairs (sorted within a pair),
      face_edges: (nface, 3) int64; column k is the edge (v_k, v_{k+1 mod 3}),
      count: (ne,) how many faces use each edge (1 on a boundary).
    """
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edges, inv, count = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True,
                                  return_counts=True)
    face_edges = inv.ravel().reshape(3, -1).T
    return edges, face_edges, count


def subdivide_topology(faces: np.ndarray, nvert: int):
    """Split each triangle into four; new vertex ``nvert + k`` sits on edge ``k``.

    Returns:
      new_faces: (4 nface, 3) int64, same orientation as ``faces``,
      edges: (ne, 2) int64, count: (ne,) faces per edge.
    """
    f = np.asarray(faces, dtype=np.int64)
    edges, fe, count = edge_table(f)
    m01, m12, m20 = (nvert + fe[:, k] for k in range(3))
    v0, v1, v2 = f[:, 0], f[:, 1], f[:, 2]
    new = np.concatenate(
        [
            np.stack([v0, m01, m20], axis=1),
            np.stack([v1, m12, m01], axis=1),
            np.stack([v2, m20, m12], axis=1),
            np.stack([m01, m12, m20], axis=1),
        ]
    )
    return new, edges, count


def _opposite_sum(faces: np.ndarray, face_edges: np.ndarray, vertices: np.ndarray, ne: int):
    """Per edge, the sum of the positions of the vertices opposite it in its faces."""
    out = np.zeros((ne,) + vertices.shape[1:])
    for k in range(3):
        np.add.at(out, face_edges[:, k], vertices[faces[:, (k + 2) % 3]])
    return out


def loop_positions(vertices: np.ndarray, faces: np.ndarray):
    """Loop-rule positions of the even (original) and odd (edge) vertices.

    Args:
      vertices: (n, d) positions (or any attribute to smooth like positions).
    Returns:
      (n + ne, d) array: refined originals then edge points.
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v)
    edges, fe, count = edge_table(f)
    ne = len(edges)
    a, b = v[edges[:, 0]], v[edges[:, 1]]
    bnd = count == 1
    odd = 0.5 * (a + b)
    interior = ~bnd
    opp = _opposite_sum(f, fe, v, ne)
    odd[interior] = 0.375 * (a[interior] + b[interior]) + 0.125 * opp[interior]

    # Even vertices: interior rule over the one-ring, boundary rule along the boundary.
    nbr_sum = np.zeros_like(v)
    valence = np.zeros(n)
    np.add.at(nbr_sum, edges[:, 0], b)
    np.add.at(nbr_sum, edges[:, 1], a)
    np.add.at(valence, edges[:, 0], 1)
    np.add.at(valence, edges[:, 1], 1)
    bsum = np.zeros_like(v)
    bcount = np.zeros(n)
    be = edges[bnd]
    np.add.at(bsum, be[:, 0], v[be[:, 1]])
    np.add.at(bsum, be[:, 1], v[be[:, 0]])
    np.add.at(bcount, be[:, 0], 1)
    np.add.at(bcount, be[:, 1], 1)
    k = np.maximum(valence, 1)
    beta = (0.625 - (0.375 + 0.25 * np.cos(2 * np.pi / k)) ** 2) / k
    shape = (-1,) + (1,) * (v.ndim - 1)
    even = (1 - k * beta).reshape(shape) * v + beta.reshape(shape) * nbr_sum
    on_b = bcount == 2
    even[on_b] = 0.75 * v[on_b] + 0.125 * bsum[on_b]
    # Corners stay put: where boundaries touch (bcount > 2), isolated vertices, and sharp
    # boundary corners (the eye canthi, the mouth-slit corners) where the two boundary edges
    # meet at less than CORNER_DEG.
    keep = (bcount > 2) | (valence == 0) | (on_b & _sharp_corner(v, be, n))
    even[keep] = v[keep]
    return np.concatenate([even, odd])


CORNER_DEG = 120.0  # boundary vertices with a sharper turn than this keep their position


def _sharp_corner(v: np.ndarray, be: np.ndarray, n: int) -> np.ndarray:
    """(n,) True at boundary vertices whose two boundary edges meet at < CORNER_DEG."""
    if v.ndim != 2 or v.shape[1] < 2:
        return np.zeros(n, bool)
    first = np.full(n, -1)
    second = np.full(n, -1)
    for a, b in ((be[:, 0], be[:, 1]), (be[:, 1], be[:, 0])):
        for i, j in zip(a.tolist(), b.tolist(), strict=True):
            if first[i] < 0:
                first[i] = j
            else:
                second[i] = j
    ok = (first >= 0) & (second >= 0)
    out = np.zeros(n, bool)
    idx = np.flatnonzero(ok)
    d1 = v[first[idx]] - v[idx]
    d2 = v[second[idx]] - v[idx]
    cos = np.sum(d1 * d2, axis=1) / np.maximum(
        np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1), 1e-300
    )
    out[idx] = cos > np.cos(np.deg2rad(CORNER_DEG))
    return out


def midpoint_values(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Originals unchanged, then edge midpoints: (n + ne, ...) linear interpolation."""
    values = np.asarray(values)
    return np.concatenate([values, 0.5 * (values[edges[:, 0]] + values[edges[:, 1]])])


def refine_rims(rims: dict[str, np.ndarray], edges: np.ndarray, nvert: int) -> dict:
    """Insert each rim edge's new vertex between its two rim vertices."""
    lookup = {(int(a), int(b)): nvert + k for k, (a, b) in enumerate(edges.tolist())}
    out = {}
    for key, rim in rims.items():
        rim = np.asarray(rim, dtype=np.int64)
        if len(rim) < 2:
            out[key] = rim.copy()
            continue
        seq = [int(rim[0])]
        for a, b in zip(rim[:-1].tolist(), rim[1:].tolist(), strict=True):
            m = lookup.get((min(a, b), max(a, b)))
            if m is not None:
                seq.append(m)
            seq.append(b)
        out[key] = np.array(seq, dtype=np.int64)
    return out


def _tangent_unit(langer: np.ndarray, normals: np.ndarray) -> np.ndarray:
    t = langer - np.sum(langer * normals, axis=1, keepdims=True) * normals
    nrm = np.linalg.norm(t, axis=1, keepdims=True)
    # A direction parallel to the normal has no tangent part: fall back to any tangent.
    fallback = np.cross(normals, np.array([0.0, 1.0, 0.0]))
    bad = nrm[:, 0] < 1e-9
    t[bad] = fallback[bad]
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)


def loop_subdivide(face: FaceMesh) -> FaceMesh:
    """One level of Loop subdivision of a :class:`FaceMesh`.

    Positions follow the Loop rules (with boundary rules on the outline and the hole rims);
    ``uv``, ``thickness`` and ``mandible`` are interpolated linearly (originals keep their
    values), ``langer`` too and is then re-projected into the new tangent planes and normalised.
    Landmarks keep their indices, rims get the new vertices inserted, the texture and hinge are
    shared.

    Returns:
      a new FaceMesh with ``level = face.level + 1`` and ``4 * face.nface`` triangles.
    """
    n = face.nvert
    new_faces, edges, _ = subdivide_topology(face.faces, n)
    verts = loop_positions(face.vertices, face.faces)
    out = face.replace(
        vertices=verts,
        faces=new_faces,
        uv=midpoint_values(face.uv, edges),
        thickness=midpoint_values(face.thickness, edges),
        mandible=midpoint_values(face.mandible, edges),
        langer=midpoint_values(face.langer, edges),
        rims=refine_rims(face.rims, edges, n),
        landmarks=dict(face.landmarks),
        level=face.level + 1,
    )
    return out.replace(langer=_tangent_unit(out.langer, out.vertex_normals()))
