"""Where the tracked points sit on the face (host: numpy + OpenCV; never traced).

Every tracked point has an integer id: 0-67 the iBUG-68 landmarks, >= 68 extra skin points
(:func:`skin_points`: a vertex at each muscle insertion no landmark covers, then well-spread
vertices over forehead, cheeks, chin and around the mouth, picked deterministically from the
mesh), each tied to a mesh vertex (``vertices``). A :class:`PointSet` is the points placed on
the first frame, :class:`FaceGeometry` what the tracker knows of the 3D face at them, and
:func:`project` / :func:`view_cos` where they land and how they face the camera under a head
pose.

Pixel coordinates follow :mod:`facejax.render.camera`: pixel centres at integer ``(u, v)``.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from facejax.errors import FacejaxError
from facejax.mesh import generic_face
from facejax.mesh.graph import mesh_graph
from facejax.mesh.landmarks import boundary_loops
from facejax.muscles.anatomy import place_muscles
from facejax.render.camera import frontal_camera
from facejax.vision import headpose as hp

DEFAULT_SKIN_POINTS = 80
# Extra skin points keep this far from eye/mouth openings, the mesh border and the landmarks, m.
SKIN_RIM_CLEARANCE = 0.008
SKIN_BORDER_CLEARANCE = 0.010
SKIN_LANDMARK_CLEARANCE = 0.006
NEIGHBOUR_RADIUS = 0.06  # m over the mesh: farthest neighbour a lost point is predicted from
SKIN_MUSCLE_COVER = 0.004  # a muscle centre this close to a landmark or point is covered (m)
SKIN_MIN_FACING = 0.45  # outward normal's z-component in the face frame (front-facing skin)


# ----------------------------------------------------------------------------- point sets


@dataclasses.dataclass(frozen=True, eq=False)
class PointSet:
    """Points on the first frame.

    Attributes:
      ids: (n,) int point ids (0-67 iBUG-68, >= 68 extra skin points; or indices of ``names``).
      uv: (n, 2) pixels on frame 0.
      confidence: (n,) in [0, 1] (0: not visible / not placed).
      vertices: (n,) mesh vertex of each point, -1 where unknown.
      method: how the points were placed ("camera+model", "facemark", "landmark-file",
        "haar-mean-shape", "imported").
      masks: (n, window, window) template masks in [0, 1] (None: Gaussian window only).
      pose0: (6,) frame-0 head pose if known, else None.
      names: point names for non-iBUG schemes, else None.
      info: extra facts for ``features.json`` (box, refinement offsets, ...).
    """

    ids: np.ndarray
    uv: np.ndarray
    confidence: np.ndarray
    vertices: np.ndarray
    method: str
    masks: np.ndarray | None = None
    pose0: np.ndarray | None = None
    names: tuple[str, ...] | None = None
    info: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        n = len(np.asarray(self.ids))
        for name, shape in (("uv", (n, 2)), ("confidence", (n,)), ("vertices", (n,))):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise FacejaxError(f"PointSet {name} must have shape {shape}, got {a.shape}")

    @property
    def npoint(self) -> int:
        return len(self.ids)


@dataclasses.dataclass(frozen=True, eq=False)
class FaceGeometry:
    """What the tracker knows of the 3D face: ``camera``, ``points`` (n, 3) face-frame
    positions (m) and ``normals`` (n, 3) of the tracked points' vertices, ``rigid`` (n,)
    head-pose weights (:func:`facejax.vision.headpose.rigid_weights`) and ``surface_distance``
    (n, n) distances between the points over the mesh, m (inf when farther than
    :data:`NEIGHBOUR_RADIUS` or unknown): neighbours are taken on the same side of the mouth
    slit and eye openings. ``camera_known`` says whether the camera is the clip's own (else a
    nominal one). ``shape``: the face model's shape space at the points
    (:func:`facejax.vision.shape.shape_model`), or None to predict lost points from the rigid
    model and their neighbours only."""

    camera: object
    points: np.ndarray
    normals: np.ndarray
    rigid: np.ndarray
    camera_known: bool = True
    surface_distance: np.ndarray | None = None
    shape: object | None = None  # facejax.vision.shape.ShapeModel of the points


def face_geometry(face, ids, vertices, camera, camera_known: bool = True,
                  shape=None) -> FaceGeometry:
    """:class:`FaceGeometry` for points tied to ``vertices`` (-1: unknown → NaN) of ``face``;
    ``shape``: a :class:`facejax.vision.shape.ShapeModel` of the same points, or None."""
    vertices = np.asarray(vertices, dtype=np.int64)
    ok = vertices >= 0
    if np.any(vertices >= face.nvert):
        raise FacejaxError(f"point vertices reach {vertices.max()}, but the face has "
                           f"{face.nvert} vertices (0-{face.nvert - 1})")
    pts = np.full((len(vertices), 3), np.nan)
    nrm = np.full((len(vertices), 3), np.nan)
    pts[ok] = face.vertices[vertices[ok]]
    nrm[ok] = face.vertex_normals()[vertices[ok]]
    dist = np.full((len(vertices), len(vertices)), np.inf)
    if np.any(ok):
        d = dijkstra(mesh_graph(face.vertices, face.faces), indices=vertices[ok],
                     limit=NEIGHBOUR_RADIUS)
        idx = np.flatnonzero(ok)
        dist[np.ix_(idx, idx)] = d[:, vertices[ok]]
    return FaceGeometry(camera, pts, nrm, hp.rigid_weights(ids, vertices, face), camera_known,
                        dist, shape)


def nominal_camera(width: int, height: int, fov_deg: float = 30.0):
    """The camera assumed for a video without ``camera.json``: square pixels, the given
    horizontal field of view, centred principal point, frontal to the face at 0.6 m
    (:func:`facejax.render.camera.frontal_camera`). Head poses are then relative to it."""
    return frontal_camera(int(width), int(height), fov_deg=fov_deg)


# ----------------------------------------------------------------------------- projection


def project(camera, pose, X) -> np.ndarray:
    """(n, 2) pixels of face-frame points (n, 3) under a head pose (numpy, float64)."""
    K = hp._camera_arrays(camera)[0]
    rp, tp = hp.head_to_pnp(camera, pose[:3], pose[3:])
    ok = np.isfinite(X).all(1)
    out = np.full((len(X), 2), np.nan)
    if np.any(ok):
        p, _ = cv2.projectPoints(np.ascontiguousarray(X[ok]), rp, tp, K, None)
        out[ok] = p.reshape(-1, 2)
    return out


def view_cos(camera, pose, X, N) -> np.ndarray:
    """(n,) cos of the angle between each vertex normal and the direction to the camera."""
    rp, tp = hp.head_to_pnp(camera, pose[:3], pose[3:])
    R, _ = cv2.Rodrigues(rp.reshape(3, 1))
    Xc = X @ R.T + tp
    Nc = N @ R.T
    c = -np.einsum("ij,ij->i", Nc, Xc) / np.maximum(np.linalg.norm(Xc, axis=1), 1e-12)
    return np.where(np.isfinite(c), c, -1.0)


def ramp(x, lo, hi):
    """``x`` mapped linearly from ``[lo, hi]`` onto [0, 1], clipped (visibility from a view
    cosine, confidence from a match's NCC)."""
    return np.clip((np.asarray(x, float) - lo) / (hi - lo), 0.0, 1.0)


# ----------------------------------------------------------------------------- skin points


def _generic_base(face):
    """For the bundled generic face at Loop level L > 0, its level-0 mesh (subdivision keeps
    those vertices first, with the same indices), so that skin points agree across levels."""
    if face.level <= 0:
        return None
    try:
        base = generic_face(0)
    except Exception:  # noqa: BLE001 (the generic face is optional here)
        return None
    nb = base.nvert
    if nb < face.nvert and np.allclose(face.vertices[:nb], base.vertices, atol=1e-9):
        return base
    return None


def skin_points(face, n: int = DEFAULT_SKIN_POINTS, muscles: bool = True) -> np.ndarray:
    """(n + m,) vertex indices of front-facing skin points, deterministic per mesh.

    Candidates face the camera of a frontal view (normal z > :data:`SKIN_MIN_FACING`) and keep
    clear of eye and mouth openings (the mesh's rims), of the mesh border and of the named
    landmarks, and also of the face's outline in the image plane of a frontal view. First
    (``muscles``) the ``m`` muscles' own (:func:`_muscle_points`: one at each insertion that
    no landmark covers, so that each side of a bilateral muscle has its point; m = 18 on the
    generic face), then ``n`` chosen by farthest-point sampling (in 3D) started from the
    landmarks and those, so they fill the forehead, cheeks, chin and the skin around the
    mouth. On the generic face the choice is made among its level-0 vertices, so the same ids
    serve every Loop level.
    """
    face = _generic_base(face) or face
    v = face.vertices
    cand = np.arange(face.nvert)
    normals = face.vertex_normals()
    keep = normals[cand, 2] > SKIN_MIN_FACING
    rims = [np.asarray(r, dtype=np.int64) for r in face.rims.values() if len(r)]
    avoid = [(np.concatenate(rims), SKIN_RIM_CLEARANCE)] if rims else []
    loops = boundary_loops(face.faces)
    if loops:
        avoid.append((np.unique(np.concatenate(loops)), SKIN_BORDER_CLEARANCE))
    lm = np.array(sorted(set(face.landmarks.values())), dtype=np.int64)
    if len(lm):
        avoid.append((lm, SKIN_LANDMARK_CLEARANCE))
    for ids, clearance in avoid:
        if len(ids):
            d, _ = cKDTree(v[ids]).query(v[cand])
            keep &= d > clearance
    # The outer border again in the image plane of a frontal view: where the surface recedes
    # (under the chin, over the forehead) a point 16 mm from the border in 3D is 9 mm from it
    # in the image, and its template holds the face's silhouette against the background,
    # which stays where the bone is as the skin slides (the chin under AU17).
    if loops:
        d, _ = cKDTree(v[max(loops, key=len), :2]).query(v[cand, :2])
        keep &= d > SKIN_BORDER_CLEARANCE
    cand = cand[keep]
    if len(cand) < n:
        raise FacejaxError(f"the face has only {len(cand)} front-facing skin vertices clear of "
                           f"openings and landmarks; cannot pick {n} skin points")
    chosen = _muscle_points(face, cand, lm) if muscles else []
    # Farthest-point sampling, seeded with the landmarks and the muscles' points so skin
    # points fill the gaps between.
    seeds = np.concatenate([lm, chosen]).astype(np.int64)
    dist = cKDTree(v[seeds] if len(seeds) else v[cand[:1]]).query(v[cand])[0]
    for _ in range(n):
        j = int(np.argmax(dist))
        chosen.append(int(cand[j]))
        dist = np.minimum(dist, np.linalg.norm(v[cand] - v[cand[j]], axis=1))
    return np.array(chosen, dtype=np.int64)


def _muscle_points(face, cand: np.ndarray, taken: np.ndarray) -> list[int]:
    """Candidate vertices at the insertion centres of the muscles nothing in ``taken`` covers.

    Farthest-point sampling alone leaves a muscle whose insertion sits between landmarks
    (mentalis either side of the chin's midline, corrugator above the brow) with one point
    shared with its partner or none, so its activation is told apart only through its
    neighbours' motion. Each linear or sheet muscle whose centre lies farther than
    :data:`SKIN_MUSCLE_COVER` from every vertex in ``taken`` and every point chosen here gets
    the candidate nearest its centre, if that lies within the insertion radius.
    """
    v = face.vertices
    chosen: list[int] = []
    tree = cKDTree(v[cand])
    for g in place_muscles(face):
        if g.kind == "sphincter":
            continue
        near = np.concatenate([taken, chosen]).astype(np.int64)
        if len(near) and np.linalg.norm(v[near] - g.centre, axis=1).min() < SKIN_MUSCLE_COVER:
            continue
        d, j = tree.query(g.centre)
        if d < g.radius and int(cand[j]) not in chosen:
            chosen.append(int(cand[j]))
    return chosen


def default_landmark_vertices(face, nskin: int = DEFAULT_SKIN_POINTS) -> np.ndarray:
    """``landmark_vertices`` of the ``ibug68+skin`` scheme: the 68 iBUG vertices, then
    :func:`skin_points` (ids 68 ...). Write this list into ``clip.json``."""
    return np.concatenate([face.ibug68, skin_points(face, nskin)]).astype(np.int64)
