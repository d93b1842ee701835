"""Feature tracking through a face video (host: numpy + OpenCV; never traced).

Points. Every tracked point has an integer id: 0-67 the iBUG-68 landmarks, >= 68 extra skin
points (:func:`skin_points`: a vertex at each muscle insertion no landmark covers, then
well-spread vertices over forehead, cheeks, chin and around the mouth, picked
deterministically from the mesh), each tied to a mesh vertex (``vertices``).

Initialisation (frame 0), one of:
  (a) :func:`init_from_camera` — known camera and face model (synthetic clips): the landmark
      vertices are projected with the frame-0 head pose (identity unless given) and the pose
      is refined by matching a render of the model to the frame (:func:`refine_pose_by_render`)
      when the projection does not already agree.
  (b) :func:`init_from_facemark` — an OpenCV Facemark LBF model (``lbfmodel.yaml``, iBUG-68)
      fitted inside the Haar box of :mod:`facejax.vision.detect`.
  (c) :func:`init_from_landmarks` — the 68 iBUG points of the first frame from a file.
  (d) :func:`init_from_box` — no landmark source: the model's mean shape placed in the Haar box
      (a rough start; landmark semantics are then approximate).
In (b)-(d) the extra skin points are placed by projecting their vertices with the head pose
solved from the 68 points (:mod:`facejax.vision.headpose`).

Tracking (:class:`Tracker`, :func:`track_frames`). Each frame:
  1. frame-to-frame pyramidal Lucas–Kanade (``cv2.calcOpticalFlowPyrLK``) with a
     forward–backward check predicts every point;
  2. points whose prediction failed are re-initialised from the model and their neighbours:
     the model projection under the current head pose plus the non-rigid offset their
     neighbours show (or, without a model, the neighbours' median motion);
  3. every point is refined against its *first-frame template* by a batched Gauss–Newton
     affine Lucas–Kanade with gain and bias (:func:`refine_affine`): no drift accumulates,
     and local stretch, foreshortening and shading changes are absorbed by the warp;
     template windows are Gaussian-weighted and, with a known model, masked to the point's
     own surface (:func:`model_masks`), so lip and lid points do not follow the other lip or
     lid, and silhouette points do not follow the background;
  4. confidence in [0, 1] = match quality (weighted normalised cross-correlation) ×
     forward–backward agreement × visibility under the solved head pose (back-facing
     vertices get 0). A point whose refinement fails keeps its prediction with low
     confidence; partial loss is carried as low confidence, never dropped. When fewer than
     ``min_tracked`` points stay above ``lost_confidence`` a FacejaxError says so.

Pixel coordinates follow :mod:`facejax.render.camera`: pixel centres at integer ``(u, v)``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import cv2
import numpy as np

from facejax.errors import FacejaxError
from facejax.vision import headpose as hp
from facejax.vision.tracks_io import NIBUG, SCHEME

F32 = np.float32
DEFAULT_SKIN_POINTS = 80
# Extra skin points keep this far from eye/mouth openings, the mesh border and the landmarks, m.
SKIN_RIM_CLEARANCE = 0.008
SKIN_BORDER_CLEARANCE = 0.010
SKIN_LANDMARK_CLEARANCE = 0.006
PARTIAL_MASK = 0.9  # template mask coverage below which a point is an edge point
NEIGHBOUR_RADIUS = 0.06  # m over the mesh: farthest neighbour a lost point is predicted from
SKIN_MUSCLE_COVER = 0.004  # a muscle centre this close to a landmark or point is covered (m)
SKIN_MIN_FACING = 0.45  # outward normal's z-component in the face frame (front-facing skin)
# iBUG points on the far side of an opening from their own surface: the half-window that
# keeps their own lid/lip when no model mask is available ("up" keeps rows above the point).
_HALF_UP = (37, 38, 43, 44, 61, 62, 63)
_HALF_DOWN = (40, 41, 46, 47, 65, 66, 67)


# ----------------------------------------------------------------------------- settings


@dataclasses.dataclass(frozen=True)
class TrackerSettings:
    """Tracker parameters (all recorded in ``features.json``).

    Attributes:
      window: refinement template size, pixels (odd).
      samples: template samples per axis spread over the window (None: every pixel); fewer
        samples than pixels keep large windows cheap (frames are pre-smoothed).
      sigma: Gaussian weight of the template window, pixels (None: window / 4).
      smooth: Gaussian pre-smoothing of every frame for refinement, pixels (0: none).
      shading: the refinement matches each frame less its Gaussian blur of this width, pixels
        (0: none): the slow shading of a curved surface (the chin toward its outline) stays
        with the geometry as the skin slides over it, and with it in the templates the weakly
        textured skin points followed the shading instead of the skin.
      flow_window, pyramid_levels: frame-to-frame pyramidal LK window (pixels) and levels.
      lk_iterations, lk_epsilon: the pyramidal LK's stopping rule per level (iterations, and
        the update size in pixels).
      fb_max: forward–backward error above which a frame-to-frame prediction fails, pixels.
      fb_scale: forward–backward error that halves the confidence factor, pixels.
      iterations, translation_iterations: Gauss–Newton iterations of the refinement, the first
        ``translation_iterations`` with translation + gain/bias only.
      affine: refine an affine warp (else translation only).
      affine_damping: pull of the affine part toward its previous value (relative).
      ramp: model a linear illumination ramp across each window (shading changes).
      max_shift: largest accepted refinement move away from the prediction, pixels.
      ncc_low, ncc_high: match NCC mapped to confidence 0 and 1.
      lost_confidence: a point below this counts as lost (and is re-initialised).
      reinit: re-acquire lost points (template match at their prediction); without it a lost
        point keeps confidence 0 (its prediction is still carried) for the rest of the clip.
      min_tracked: fewer points above ``lost_confidence`` than this is "every track lost".
      neighbours: neighbours used to predict a lost point.
      noise_level: image noise assumed for the texture factor and the fusion, gray levels.
      prediction_sigma: uncertainty of a point's prediction from the model and its
        neighbours, pixels; each template match is fused with it by information, so a match
        along an edge (aperture problem) does not slide (0: no fusion).
      shape_prediction_sigma: the same when the geometry carries the face model's shape
        space (:mod:`facejax.vision.shape`): that prediction is the better one.
      shape_energy: energy scale of the shape prior, J (:func:`facejax.vision.shape.
        fit_shape`): larger lets the fitted shape follow the tracked points more freely.
      precision: localisation precision (pixels) at which the texture factor is 1/2: a
        template's predicted precision is ``noise_level / sqrt(N_eff λ_min)`` (λ_min the min
        eigenvalue of its weighted structure tensor, N_eff its effective pixel count), and
        weakly textured templates get their confidence scaled down accordingly.
      visibility_low, visibility_high: cos(view, normal) mapped to visibility 0 and 1.
    """

    window: int = 21
    samples: int | None = 13
    sigma: float | None = None
    smooth: float = 0.8
    shading: float = 4.0
    flow_window: int = 21
    pyramid_levels: int = 3
    lk_iterations: int = 30
    lk_epsilon: float = 0.01
    fb_max: float = 2.0
    fb_scale: float = 0.5
    iterations: int = 6
    translation_iterations: int = 2
    affine: bool = True
    affine_damping: float = 0.3
    ramp: bool = True
    max_shift: float = 3.0
    ncc_low: float = 0.5
    ncc_high: float = 0.85
    lost_confidence: float = 0.2
    reinit: bool = True
    min_tracked: int = 4
    neighbours: int = 6
    noise_level: float = 2.0
    prediction_sigma: float = 1.5
    shape_prediction_sigma: float = 0.7
    shape_energy: float = 2e-3
    edge_agreement: float = 1.0
    precision: float = 0.2
    visibility_low: float = -0.05
    visibility_high: float = 0.3

    def __post_init__(self):
        for name, value, hi in (("window", self.window, None),
                                ("samples", self.samples, self.window),
                                ("flow_window", self.flow_window, None)):
            if value is not None and (value < 5 or value % 2 == 0 or hi is not None and value > hi):
                limit = " and <= window" if hi is not None else ""
                raise FacejaxError(f"tracker {name} must be odd and >= 5{limit}, got {value}")
        if not self.shading >= 0:
            raise FacejaxError(f"tracker shading must be >= 0 px (0: off), got {self.shading}")
        if self.lk_iterations < 1 or not self.lk_epsilon > 0:
            raise FacejaxError(f"need lk_iterations >= 1 and lk_epsilon > 0, got "
                               f"{self.lk_iterations} and {self.lk_epsilon}")
        if not 0 <= self.pyramid_levels <= 6:
            raise FacejaxError(f"pyramid_levels must be 0-6, got {self.pyramid_levels}")
        if not 0 < self.ncc_low < self.ncc_high <= 1:
            raise FacejaxError("need 0 < ncc_low < ncc_high <= 1")
        if self.iterations < 1 or not 0 <= self.translation_iterations <= self.iterations:
            raise FacejaxError("need iterations >= 1 and 0 <= translation_iterations <= "
                               "iterations")

    @property
    def weight_sigma(self) -> float:
        return self.window / 4.0 if self.sigma is None else float(self.sigma)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["sigma"] = self.weight_sigma
        return d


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
        from scipy.sparse.csgraph import dijkstra

        d = dijkstra(_mesh_graph(face), indices=vertices[ok], limit=NEIGHBOUR_RADIUS)
        idx = np.flatnonzero(ok)
        dist[np.ix_(idx, idx)] = d[:, vertices[ok]]
    return FaceGeometry(camera, pts, nrm, hp.rigid_weights(ids, vertices, face), camera_known,
                        dist, shape)


def nominal_camera(width: int, height: int, fov_deg: float = 30.0):
    """The camera assumed for a video without ``camera.json``: square pixels, the given
    horizontal field of view, centred principal point, frontal to the face at 0.6 m
    (:func:`facejax.render.camera.frontal_camera`). Head poses are then relative to it."""
    from facejax.render.camera import frontal_camera

    return frontal_camera(int(width), int(height), fov_deg=fov_deg)


# ----------------------------------------------------------------------------- skin points


def _generic_base(face):
    """For the bundled generic face at Loop level L > 0, its level-0 mesh (subdivision keeps
    those vertices first, with the same indices), so that skin points agree across levels."""
    if face.level <= 0:
        return None
    from facejax.mesh import generic_face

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
    from scipy.spatial import cKDTree

    from facejax.mesh.landmarks import boundary_loops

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
    from scipy.spatial import cKDTree

    from facejax.muscles.anatomy import place_muscles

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


# ----------------------------------------------------------------------------- images


def to_gray(frame) -> np.ndarray:
    """(H, W) uint8 gray of an RGB (H, W, 3) or gray uint8 frame."""
    f = np.asarray(frame)
    if f.ndim == 3 and f.shape[2] == 3:
        return cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)
    if f.ndim == 2:
        return f
    raise FacejaxError(f"frames must be (H, W, 3) RGB or (H, W) gray, got {f.shape}")


def _smooth(gray: np.ndarray, sigma: float, shading: float = 0.0) -> np.ndarray:
    """``gray`` smoothed by a Gaussian of ``sigma`` px, less its blur at ``shading`` px
    (0: none), which removes the slow shading so that templates match the skin's texture."""
    g = gray.astype(F32)
    out = cv2.GaussianBlur(g, (0, 0), sigma) if sigma > 0 else g
    return out - cv2.GaussianBlur(g, (0, 0), shading) if shading > 0 else out


def _gradients(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Scharr / 32 is the derivative per pixel.
    return (cv2.Scharr(img, cv2.CV_32F, 1, 0) / F32(32.0),
            cv2.Scharr(img, cv2.CV_32F, 0, 1) / F32(32.0))


@functools.cache
def _grid(window: int, samples: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Flattened template offsets: ``samples`` per axis spread evenly over ``window`` pixels
    (every pixel when ``samples`` is None or equal to ``window``)."""
    r = window // 2
    d = np.linspace(-r, r, window if samples is None else samples)
    dx, dy = np.meshgrid(d, d)
    return dx.ravel(), dy.ravel()


def _remap(img, x, y):
    return cv2.remap(img, x.astype(F32), y.astype(F32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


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
    dx, dy = _grid(window, samples)
    c = np.asarray(center, dtype=np.float64)
    X = c[:, :1] + dx
    Y = c[:, 1:] + dy
    T = _remap(img, X, Y).astype(np.float64)
    w = np.exp(-(dx**2 + dy**2) / (2 * sigma**2))[None, :].repeat(len(c), 0)
    if masks is not None:
        w = w * np.asarray(masks, dtype=np.float64).reshape(len(c), -1)
    inside = ((X >= 0) & (X <= img.shape[1] - 1) & (Y >= 0) & (Y <= img.shape[0] - 1))
    w = w * inside
    s = w.sum(1, keepdims=True)
    W = np.where(s > 0, w / np.maximum(s, 1e-300), 0.0)
    gx, gy = _gradients(img)
    Gx = _remap(gx, X, Y).astype(np.float64)
    Gy = _remap(gy, X, Y).astype(np.float64)
    a, b, d = (W * Gx * Gx).sum(1), (W * Gx * Gy).sum(1), (W * Gy * Gy).sum(1)
    lam = 0.5 * (a + d) - np.sqrt(0.25 * (a - d) ** 2 + b * b)
    return Templates(T, W, lam, c)


def _fuse(c, cov, pred, sigma: float):
    """Information-weighted mean of measurements ``c`` (n, 2) with covariance ``cov``
    (n, 2, 2) px² and predictions ``pred`` (n, 2) of isotropic std ``sigma`` px."""
    if not sigma > 0:
        return c
    ok = np.isfinite(pred).all(1)
    lam_m = np.linalg.inv(cov + 1e-9 * np.eye(2))
    lam_p = np.eye(2) / sigma**2
    post = np.linalg.inv(lam_m + lam_p)
    rhs = np.einsum("nij,nj->ni", lam_m, c) + np.where(ok[:, None], pred, c) / sigma**2
    out = np.einsum("nij,nj->ni", post, rhs)
    return np.where(np.isfinite(out).all(1)[:, None], out, c)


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
    dx, dy = _grid(window, samples)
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


def _mesh_graph(face):
    return mesh_graph(face.vertices, face.faces)


def mesh_graph(vertices, faces):
    """(nvert, nvert) sparse graph of a triangle mesh's edges weighted by their length (m):
    distances over the surface (scipy's ``dijkstra``)."""
    import scipy.sparse as sp

    f = np.asarray(faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    return sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                         shape=(n, n)).tocsr()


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
    from scipy.sparse.csgraph import dijkstra

    from facejax.render.raster import Mesh, Renderer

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
    geo = dijkstra(_mesh_graph(face.replace(vertices=V)), indices=vertices[has], limit=0.06)
    normals = face.replace(vertices=V).vertex_normals()
    gx, gy = _grid(window, samples)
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
    from scipy.ndimage import binary_erosion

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
    d = _grid(window, samples)[1].reshape(m_ax, m_ax)
    masks = np.ones((len(ids), m_ax, m_ax))
    ids = np.asarray(ids)
    masks[np.isin(ids, _HALF_UP)] = (d <= 0.5).astype(float)
    masks[np.isin(ids, _HALF_DOWN)] = (d >= -0.5).astype(float)
    return _erode(masks)


# ----------------------------------------------------------------------------- init (a)


def _pose_camera(camera, pose):
    from facejax.render.camera import posed_camera

    pose = np.zeros(6) if pose is None else np.asarray(pose, dtype=float)
    return posed_camera(camera, pose[:3], pose[3:])


def _project(camera, pose, X) -> np.ndarray:
    """(n, 2) pixels of face-frame points (n, 3) under a head pose (numpy, float64)."""
    K = hp._camera_arrays(camera)[0]
    rp, tp = hp.head_to_pnp(camera, pose[:3], pose[3:])
    ok = np.isfinite(X).all(1)
    out = np.full((len(X), 2), np.nan)
    if np.any(ok):
        p, _ = cv2.projectPoints(np.ascontiguousarray(X[ok]), rp, tp, K, None)
        out[ok] = p.reshape(-1, 2)
    return out


def _view_cos(camera, pose, X, N) -> np.ndarray:
    """(n,) cos of the angle between each vertex normal and the direction to the camera."""
    rp, tp = hp.head_to_pnp(camera, pose[:3], pose[3:])
    R, _ = cv2.Rodrigues(rp.reshape(3, 1))
    Xc = X @ R.T + tp
    Nc = N @ R.T
    c = -np.einsum("ij,ij->i", Nc, Xc) / np.maximum(np.linalg.norm(Xc, axis=1), 1e-12)
    return np.where(np.isfinite(c), c, -1.0)


def render_gray(face, camera, pose=None, vertex_positions=None, supersample: int = 2):
    """(H, W) uint8 gray render of the textured face (with eyes) under a head pose."""
    from facejax.face.eyes import eye_meshes
    from facejax.render.raster import Mesh, Renderer

    V = face.vertices if vertex_positions is None else vertex_positions
    cam = _pose_camera(camera, pose)
    img = Renderer(cam, background=(0, 0, 0), supersample=supersample).render(
        [Mesh(V, face.faces, uv=face.uv, texture=face.texture), *eye_meshes(face)])
    return to_gray(img)


def refine_pose_by_render(frame0, face, camera, pose0, points, settings: TrackerSettings,
                          rounds: int = 4, tol_px: float = 0.5):
    """Refine the frame-0 head pose by matching a render of the model to the frame.

    The model is rendered at the current pose; its points are matched into the frame by
    pyramidal Lucas–Kanade with a forward–backward check (so a pose that is off by many
    pixels is found too), the pose is re-solved from the matches, and this repeats until the
    median move is below ``tol_px`` (smaller moves are what video compression and lighting
    differences alone produce, so a pose that already agrees is kept as given).
    Returns ``(pose (6,), median move px per round)``.
    """
    g0 = to_gray(frame0)
    pose = np.asarray(pose0, dtype=float).copy()
    win = (settings.flow_window, settings.flow_window)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 0.01)
    moves = []
    for _ in range(rounds):
        uv = _project(camera, pose, points)
        ok = np.isfinite(uv).all(1)
        if ok.sum() < hp.MIN_POINTS:
            break
        ren = render_gray(face, camera, pose)
        p = np.ascontiguousarray(uv[ok], dtype=F32).reshape(-1, 1, 2)
        q, st, _ = cv2.calcOpticalFlowPyrLK(ren, g0, p, None, winSize=win, maxLevel=4,
                                            criteria=crit)
        b, stb, _ = cv2.calcOpticalFlowPyrLK(g0, ren, q, None, winSize=win, maxLevel=4,
                                             criteria=crit)
        q, b = q.reshape(-1, 2), b.reshape(-1, 2)
        good = st.ravel().astype(bool) & stb.ravel().astype(bool)
        good &= np.linalg.norm(b - p.reshape(-1, 2), axis=1) < 1.0
        move = np.linalg.norm(q - uv[ok], axis=1)
        med = float(np.median(move[good])) if good.sum() >= hp.MIN_POINTS else float("nan")
        moves.append(med)
        if not np.isfinite(med) or med < tol_px:
            break
        idx = np.flatnonzero(ok)
        conf = np.zeros(len(uv))
        conf[idx[good]] = 1.0
        uvm = uv.copy()
        uvm[idx] = q
        res = hp.solve_head_pose(uvm, points, camera, conf, guess=(pose[:3], pose[3:]))
        if not res.ok:
            break
        pose = res.pose
    return pose, moves


def init_from_camera(
    frame0,
    face,
    camera,
    landmark_vertices,
    pose0=None,
    settings: TrackerSettings | None = None,
    refine: bool = True,
    masks: bool = True,
) -> PointSet:
    """Initialisation (a): project the landmark vertices with a known camera.

    Args:
      frame0: (H, W, 3) uint8 first frame. face: the FaceMesh the clip was rendered from.
      camera: the clip's Camera (``camera.json``). landmark_vertices: (n,) vertex per point id
        (``clip.json``). pose0: (6,) frame-0 head pose or None (identity).
      refine: check the projection against a render of the model and refine the pose when
        they disagree by more than 0.1 px (median).
      masks: build :func:`model_masks` for the templates.
    """
    settings = settings or TrackerSettings()
    lv = np.asarray(landmark_vertices, dtype=np.int64)
    if lv.ndim != 1 or len(lv) < NIBUG:
        raise FacejaxError(f"landmark_vertices must list >= {NIBUG} vertices, got {lv.shape}")
    if lv.min() < 0 or lv.max() >= face.nvert:
        raise FacejaxError(f"landmark_vertices reach vertex {lv.max()}, but the face has "
                           f"{face.nvert} vertices: the clip was made with another face "
                           "(give the same --level or --mesh)")
    h, w = np.asarray(frame0).shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise FacejaxError(f"the camera is for {camera.width}x{camera.height} images but the "
                           f"video is {w}x{h}")
    pose = np.zeros(6) if pose0 is None else np.asarray(pose0, dtype=float)
    X = face.vertices[lv]
    info = {"pose0_given": pose0 is not None}
    if refine:
        pose, moves = refine_pose_by_render(frame0, face, camera, pose, X, settings)
        info["render_refinement_median_px"] = moves
    uv = _project(camera, pose, X)
    from facejax.render.raster import Mesh as RMesh
    from facejax.render.raster import Renderer

    cam = _pose_camera(camera, pose)
    vis = Renderer(cam).visible([RMesh(face.vertices, face.faces)], X)
    cosv = _view_cos(camera, pose, X, face.vertex_normals()[lv])
    conf = vis * _ramp(cosv, settings.visibility_low, settings.visibility_high)
    mk = model_masks(face, cam, lv, uv, settings.window, samples=settings.samples) if masks \
        else None
    ids = np.arange(len(lv))
    info["pose0"] = [float(x) for x in pose]
    return PointSet(ids, uv, conf.astype(float), lv, "camera+model", mk, pose, None, info)


def _ramp(x, lo, hi):
    return np.clip((np.asarray(x, float) - lo) / (hi - lo), 0.0, 1.0)


# ----------------------------------------------------------------------------- init (b)-(d)


def _with_skin(frame0, uv68, conf68, face, camera, landmark_vertices, method, info,
               settings) -> PointSet:
    """68 iBUG points + the skin points projected with the pose solved from the 68."""
    lv = np.asarray(landmark_vertices, dtype=np.int64)
    X = face.vertices[lv]
    res = hp.solve_head_pose(uv68, X[:NIBUG], camera, conf68)
    uv = np.full((len(lv), 2), np.nan)
    conf = np.zeros(len(lv))
    uv[:NIBUG], conf[:NIBUG] = uv68, conf68
    pose = None
    if res.ok and len(lv) > NIBUG:
        pose = res.pose
        uv[NIBUG:] = _project(camera, pose, X[NIBUG:])
        cosv = _view_cos(camera, pose, X[NIBUG:], face.vertex_normals()[lv[NIBUG:]])
        h, w = np.asarray(frame0).shape[:2]
        inside = ((uv[NIBUG:, 0] >= 0) & (uv[NIBUG:, 0] <= w - 1) & (uv[NIBUG:, 1] >= 0)
                  & (uv[NIBUG:, 1] <= h - 1))
        # Placed by a generic model, not measured: capped below full confidence.
        conf[NIBUG:] = 0.7 * inside * _ramp(cosv, settings.visibility_low,
                                            settings.visibility_high)
        info["pose0_rms_px"] = res.rms_px
    elif len(lv) > NIBUG:
        keep = np.arange(NIBUG)
        lv, uv, conf = lv[keep], uv[keep], conf[keep]
        info["skin_points"] = "dropped: no head pose from the 68 landmarks"
    uv = np.where(np.isfinite(uv), uv, 0.0)
    ids = np.arange(len(lv))
    return PointSet(ids, uv, conf, lv, method, half_masks(ids, settings.window, settings.samples),
                    pose, None, info)


def init_from_landmarks(frame0, uv68, face, camera, landmark_vertices,
                        settings: TrackerSettings | None = None, source: str = "landmarks",
                        method: str = "landmark-file") -> PointSet:
    """Initialisation (c): the 68 iBUG points of frame 0 given (e.g. from a file)."""
    settings = settings or TrackerSettings()
    uv68 = np.asarray(uv68, dtype=float)
    if uv68.shape != (NIBUG, 2) or not np.all(np.isfinite(uv68)):
        raise FacejaxError(f"{source}: expected {NIBUG} finite iBUG-68 points (u, v), got "
                           f"shape {uv68.shape}")
    h, w = np.asarray(frame0).shape[:2]
    out = ~((uv68[:, 0] >= -0.5) & (uv68[:, 0] <= w - 0.5) & (uv68[:, 1] >= -0.5)
            & (uv68[:, 1] <= h - 0.5))
    if out.all():
        raise FacejaxError(f"{source}: every landmark lies outside the {w}x{h} frame "
                           "(wrong units or image size?)")
    conf = np.where(out, 0.0, 1.0)
    return _with_skin(frame0, uv68, conf, face, camera, landmark_vertices, method,
                      {"source": str(source), "outside_frame": int(out.sum())}, settings)


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level stdout (OpenCV's Facemark prints while loading)."""
    try:
        fd = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)


def check_lbf_model(path) -> Path:
    """Validate an OpenCV Facemark LBF model file before OpenCV reads it (a file OpenCV
    misreads can crash it): readable, OpenCV YAML, 68 landmarks, the regressor keys."""
    p = Path(path)
    if not p.exists():
        raise FacejaxError(f"{p}: no such landmark model file (an OpenCV FacemarkLBF "
                           "lbfmodel.yaml is expected)")
    if p.is_dir() or not os.access(p, os.R_OK):
        raise FacejaxError(f"{p}: landmark model is not a readable file")
    try:
        with open(p, "rb") as fh:
            head = fh.read(4096).decode("utf-8", "replace")
    except OSError as e:
        raise FacejaxError(f"{p}: cannot read landmark model ({e.strerror})") from None
    if not head.startswith("%YAML"):
        raise FacejaxError(f"{p}: not an OpenCV FacemarkLBF model (expected an OpenCV YAML "
                           "file starting with %YAML)")
    keys = {}
    for line in head.splitlines():
        if ":" in line and not line.startswith((" ", "%", "-")):
            k, _, v = line.partition(":")
            keys[k.strip()] = v.strip()
    for k in ("stages_n", "tree_n", "tree_depth", "n_landmarks", "regressor_meanshape"):
        if k not in keys:
            raise FacejaxError(f"{p}: not an OpenCV FacemarkLBF model (no {k!r} at the top)")
    if keys["n_landmarks"] != str(NIBUG):
        raise FacejaxError(f"{p}: the model has {keys['n_landmarks']} landmarks; expected an "
                           f"iBUG-68 model ({NIBUG})")
    return p


def fit_facemark(frame0, model_path, box) -> np.ndarray:
    """(68, 2) landmarks from an OpenCV FacemarkLBF model fitted in ``box`` (a FaceBox)."""
    p = check_lbf_model(model_path)
    fm = cv2.face.createFacemarkLBF()
    try:
        with _quiet_stdout():
            fm.loadModel(str(p))
    except cv2.error as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else "OpenCV error"
        raise FacejaxError(f"{p}: OpenCV could not load the landmark model ({msg})") from None
    gray = to_gray(frame0)
    try:
        ok, lms = fm.fit(gray, np.array([box.as_rect()], dtype=np.int32))
    except cv2.error as e:
        raise FacejaxError(f"{p}: the landmark model failed to fit ({str(e).strip()[-120:]})"
                           ) from None
    if not ok or not lms:
        raise FacejaxError(f"{p}: the landmark model found no landmarks in the face box")
    uv = np.asarray(lms[0], dtype=float).reshape(-1, 2)
    if uv.shape != (NIBUG, 2) or not np.all(np.isfinite(uv)):
        raise FacejaxError(f"{p}: the landmark model returned {uv.shape[0]} points; expected "
                           f"{NIBUG}")
    return uv


def init_from_facemark(frame0, model_path, face, camera, landmark_vertices, box=None,
                       settings: TrackerSettings | None = None, source: str = "video"
                       ) -> PointSet:
    """Initialisation (b): an OpenCV FacemarkLBF model fitted in the Haar face box."""
    from facejax.vision.detect import require_face

    check_lbf_model(model_path)
    box = box or require_face(frame0, source)
    uv68 = fit_facemark(frame0, model_path, box)
    ps = init_from_landmarks(frame0, uv68, face, camera, landmark_vertices, settings,
                             source=str(model_path), method="facemark")
    ps.info["box"] = box.to_json()
    return ps


def mean_shape_in_box(face, box) -> np.ndarray:
    """(68, 2) the model's frontal iBUG-68 shape fitted to a Haar face box.

    The Haar box of a frontal face spans roughly the eye-brow line to the lower lip and the
    cheeks; the shape's landmarks are scaled so that the outer eye corners and the chin fit
    the proportions measured on renders of the generic face.
    """
    from facejax.render.camera import frontal_camera, project

    cam = frontal_camera(512, 512)
    uv = np.asarray(project(cam, face.vertices[face.ibug68]), dtype=float)
    # Calibration on the generic face's render: box = (133, 110, 245, 245) at 512² (default
    # cascade); express the shape in box units then map into the given box.
    ref = np.array([133.0, 110.0, 245.0, 245.0])
    rel = (uv - ref[:2]) / ref[2:]
    return np.array([box.x, box.y]) + rel * np.array([box.width, box.height])


def init_from_box(frame0, face, camera, landmark_vertices, box=None,
                  settings: TrackerSettings | None = None, source: str = "video") -> PointSet:
    """Initialisation (d): the mean shape in the Haar box (approximate landmark semantics)."""
    from facejax.vision.detect import require_face

    box = box or require_face(frame0, source)
    uv68 = mean_shape_in_box(face, box)
    ps = init_from_landmarks(frame0, uv68, face, camera, landmark_vertices, settings,
                             source=source, method="haar-mean-shape")
    ps.info["box"] = box.to_json()
    ps.info["note"] = ("landmarks placed by the model's mean shape in the Haar box: their "
                       "positions on a real face are approximate")
    return ps


# ----------------------------------------------------------------------------- tracking


@dataclasses.dataclass(frozen=True, eq=False)
class Tracks:
    """Tracked points over a clip.

    Attributes:
      ids: (n,) point ids. vertices: (n,) vertex per point (-1 unknown).
      uv: (T, n, 2) pixels. confidence: (T, n) in [0, 1].
      head_pose: (T, 6) ``rx, ry, rz, tx, ty, tz`` (NaN rows where unsolved) or None.
      pose_rms: (T,) head-pose reprojection RMS, pixels, or None.
      width, height: image size. fps: frames per second (0 if unknown).
      method: the initialisation. scheme: the point-id scheme. names: point names or None.
      settings: the tracker settings (JSON dict). info: initialisation facts, timings.
    """

    ids: np.ndarray
    vertices: np.ndarray
    uv: np.ndarray
    confidence: np.ndarray
    head_pose: np.ndarray | None
    pose_rms: np.ndarray | None
    width: int
    height: int
    fps: float
    method: str
    scheme: str = SCHEME
    names: tuple[str, ...] | None = None
    settings: dict = dataclasses.field(default_factory=dict)
    info: dict = dataclasses.field(default_factory=dict)

    @property
    def nframe(self) -> int:
        return int(self.uv.shape[0])

    @property
    def npoint(self) -> int:
        return int(self.uv.shape[1])


class Tracker:
    """Frame-by-frame tracker (the non-jittable outer loop of :func:`track_frames`).

    ``Tracker(frame0, points, geometry, settings)`` cuts the templates; each
    :meth:`step` takes the next frame and returns ``(uv (n, 2), confidence (n,))``.
    """

    def __init__(self, frame0, points: PointSet, geometry: FaceGeometry | None = None,
                 settings: TrackerSettings | None = None, where: str = "video"):
        self.s = s = settings or TrackerSettings()
        self.geo = geometry
        self.where = where
        self.points = points
        g8 = to_gray(frame0)
        self.h, self.w = g8.shape
        self.k = 0
        n = points.npoint
        uv = np.asarray(points.uv, dtype=np.float64).copy()
        uv = np.where(np.isfinite(uv), uv, 0.0)
        img = _smooth(g8, s.smooth, s.shading)
        masks = points.masks
        self.tmpl = make_templates(img, uv, s.window, s.weight_sigma, masks, s.samples)
        self.texture_factor = texture_factor(self.tmpl, s.noise_level, s.precision)
        self.has_template = np.asarray(points.confidence) > 0
        # Points whose template is masked (lid and lip margins, silhouettes): the unmasked
        # frame-to-frame flow there follows whatever lies beyond the edge (the other lip, the
        # background seen through the mouth), so they start from the prediction instead.
        cover = np.ones(n) if masks is None else np.asarray(masks).reshape(n, -1).mean(1)
        self.partial = cover < PARTIAL_MASK
        self.uv = uv
        self.A = np.zeros((n, 2, 2))
        self.conf = np.asarray(points.confidence, dtype=float) * self.texture_factor
        self.pyr = self._pyramid(g8)
        self.pose = None if points.pose0 is None else np.asarray(points.pose0, float)
        self.pose_rms = float("nan")
        if self.geo is not None:
            self._solve_pose(self.uv, self.conf)
        self.stats = {"refined": 0, "predicted": 0, "lost": 0, "reinitialised": 0}
        self.lost = np.zeros(n, bool)  # lost once (kept at confidence 0 without reinit)
        self._shaped = geometry is not None and geometry.shape is not None
        self.shape_fit = None
        self.model_uv = None  # the model's projection at the last prediction

    # -- pieces

    def _pyramid(self, g8):
        # OpenCV's Python binding does not take prebuilt pyramids (5.x): each LK call builds
        # its own from the images.
        return np.ascontiguousarray(g8)

    def _flow(self, pyr_a, pyr_b, pts, guess=None):
        s = self.s
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, s.lk_iterations, s.lk_epsilon)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW if guess is not None else 0
        p = np.ascontiguousarray(pts, dtype=F32).reshape(-1, 1, 2)
        nxt = None if guess is None else np.ascontiguousarray(guess, dtype=F32).reshape(-1, 1, 2)
        q, st, _ = cv2.calcOpticalFlowPyrLK(pyr_a, pyr_b, p, nxt,
                                            winSize=(s.flow_window, s.flow_window),
                                            maxLevel=s.pyramid_levels, criteria=crit,
                                            flags=flags)
        return q.reshape(-1, 2).astype(np.float64), st.reshape(-1).astype(bool)

    def _inside(self, uv):
        return ((uv[:, 0] >= 0) & (uv[:, 0] <= self.w - 1) & (uv[:, 1] >= 0)
                & (uv[:, 1] <= self.h - 1) & np.isfinite(uv).all(1))

    def _solve_pose(self, uv, conf):
        g = self.geo
        guess = None if self.pose is None else (self.pose[:3], self.pose[3:])
        res = hp.solve_head_pose(uv, g.points, g.camera, conf, g.rigid, guess)
        if res.ok:
            self.pose, self.pose_rms = res.pose, res.rms_px
        return res.ok

    def _predict(self, q, good, prev_uv, prev_conf):
        """(n, 2) predictions of every point from the model and its neighbours.

        With a model: its projection under the current head pose plus the median non-rigid
        offset (tracked − projected) of the point's nearest well-tracked neighbours (nearest
        over the mesh, so on its own side of the mouth slit and eye openings; nearest in the
        first frame without a mesh). Without: the point's previous position plus its
        neighbours' median frame-to-frame motion. Points without usable neighbours keep ``q``.
        """
        from scipy.spatial import cKDTree

        s = self.s
        ref = self.tmpl.center
        anchors = good & (prev_conf >= s.lost_confidence)
        if anchors.sum() < 3:
            anchors = good
        if anchors.sum() == 0:
            return q.copy()
        k = int(min(s.neighbours, anchors.sum()))
        g = self.geo
        if g is not None and g.surface_distance is not None:
            # Nearest anchors over the mesh (not across the mouth slit or an eye opening);
            # image-nearest ones where a point has fewer than k within the radius.
            D = np.where(anchors[None, :], g.surface_distance, np.inf)
            np.fill_diagonal(D, np.inf)
            aidx = np.argsort(D, axis=1)[:, :k]
            far = ~np.isfinite(np.take_along_axis(D, aidx, 1))
        else:
            aidx = np.zeros((len(ref), k), dtype=np.int64)
            far = np.ones((len(ref), k), bool)
        if far.any():
            aidx_all = np.flatnonzero(anchors)
            kk = min(k + 1, len(aidx_all))
            _, nb = cKDTree(ref[anchors]).query(ref, k=kk)
            nb = aidx_all[np.asarray(nb).reshape(len(ref), kk)]
            own = nb == np.arange(len(ref))[:, None]
            order = np.argsort(own, axis=1, kind="stable")  # self last
            nb = np.take_along_axis(nb, order, 1)[:, :k]
            if nb.shape[1] < k:
                nb = np.pad(nb, ((0, 0), (0, k - nb.shape[1])), mode="edge")
            rows = far.all(1)
            aidx[rows] = nb[rows]
            part = far & ~rows[:, None]  # some neighbours beyond the radius: repeat the nearest
            aidx = np.where(part, aidx[:, :1], aidx)
        motion = np.median(q[aidx] - prev_uv[aidx], axis=1)
        pred = prev_uv + motion
        if g is not None and self.pose is not None:
            model = self._model_points(q, anchors, prev_conf)
            off = np.median(q[aidx] - model[aidx], axis=1)
            mp = model + off
            use = np.isfinite(mp).all(1)
            pred[use] = mp[use]
        return np.where(np.isfinite(pred), pred, q)

    def _model_points(self, q, anchors, prev_conf):
        """(n, 2): the face model's projection, deformed to fit the anchors when the
        geometry carries a shape model (:mod:`facejax.vision.shape`), else rigid."""
        g = self.geo
        if g.shape is None:
            return _project(g.camera, self.pose, g.points)
        from facejax.vision import shape as sh

        if self.shape_fit is None:
            self.shape_fit = sh.start_fit(g.shape, g.camera, self.pose)
        self.shape_fit = sh.fit_shape(g.shape, g.camera, q, np.where(anchors, prev_conf, 0.0),
                                      self.shape_fit, energy=self.s.shape_energy)
        self.model_uv = sh.project(g.shape, g.camera, self.shape_fit)
        return self.model_uv

    # -- one frame

    def step(self, frame) -> tuple[np.ndarray, np.ndarray]:
        s = self.s
        g8 = to_gray(frame)
        if g8.shape != (self.h, self.w):
            raise FacejaxError(f"{self.where}: frame {self.k + 1} is {g8.shape[1]}x{g8.shape[0]}, "
                               f"the first was {self.w}x{self.h}")
        self.k += 1
        pyr = self._pyramid(g8)
        prev_uv, prev_conf = self.uv, self.conf
        q, st = self._flow(self.pyr, pyr, prev_uv)
        qb, stb = self._flow(pyr, self.pyr, q)
        fb = np.linalg.norm(qb - prev_uv, axis=1)
        good = st & stb & (fb < s.fb_max) & self._inside(q)
        # Head pose from the flow (for predictions), then predictions for the failed points.
        if self.geo is not None:
            self._solve_pose(q, np.where(good & ~self.partial, prev_conf, 0.0))
        pred = self._predict(q, good & ~self.partial, prev_uv, prev_conf)
        flow_ok = good.copy()
        # Edge points keep their flow only where it agrees with the prediction.
        agree = np.linalg.norm(q - pred, axis=1) <= s.edge_agreement
        good = good & (~self.partial | agree)
        q = np.where(good[:, None], q, pred)
        q = np.where(np.isfinite(q), q, prev_uv)
        # Refinement against the first-frame templates.
        img = _smooth(g8, s.smooth, s.shading)
        grads = _gradients(img)
        A0 = self.A.copy()
        c, A, ncc, ok, cov = refine_affine(img, grads, self.tmpl, q, A0, s.iterations,
                                         s.translation_iterations, s.affine, s.affine_damping,
                                         s.weight_sigma, s.window, s.ramp,
                                         samples=s.samples)
        shift = np.linalg.norm(c - q, axis=1)
        limit = np.where(good, s.max_shift, 2.0 * s.max_shift)
        accept = ok & (ncc >= s.ncc_low) & (shift <= limit) & self.has_template
        # Accepted matches are fused with the prediction by their information: along an edge
        # (lid or lip margin, aperture problem) the match says little and the prediction from
        # the model and the neighbours holds the point; elsewhere the match dominates.
        c = _fuse(c, cov * s.noise_level**2, pred,
                  s.shape_prediction_sigma if self._shaped else s.prediction_sigma)
        # Rejected points: the model/neighbour prediction (a failed template match also casts
        # doubt on the frame-to-frame flow there).
        uv = np.where(accept[:, None], c, pred if self.geo is not None else q)
        self.A = np.where(accept[:, None, None], A, A0)
        c_match = _ramp(ncc, s.ncc_low, s.ncc_high)
        c_fb = np.where(self.partial & flow_ok, 1.0, 1.0 / (1.0 + (fb / s.fb_scale) ** 2))
        good = good | (self.partial & flow_ok)
        conf = np.where(accept, c_match * np.where(good, 0.5 + 0.5 * c_fb, 0.6),
                        np.where(good, 0.25 * c_fb, 0.0))
        conf *= self.texture_factor
        if self._shaped:
            # A match the tracker does not trust (below the lost line: weak texture, the
            # jaw contour, a lip rim) is less accurate than the fitted model's projection.
            uv = np.where((accept & (conf < s.lost_confidence))[:, None], pred, uv)
        conf = np.where(self._inside(uv), conf, 0.0)
        # Visibility under the head pose solved from the final points.
        if self.geo is not None and self._solve_pose(uv, conf):
            g = self.geo
            cosv = _view_cos(g.camera, self.pose, g.points, g.normals)
            vis = np.where(np.isfinite(g.points).all(1),
                           _ramp(cosv, s.visibility_low, s.visibility_high), 1.0)
            hidden = vis <= 0
            if np.any(hidden):  # back-facing: carry the model's position, confidence 0
                model = _project(g.camera, self.pose, g.points) if self.model_uv is None \
                    else self.model_uv
                keep = hidden & np.isfinite(model).all(1)
                uv[keep] = model[keep]
            conf = conf * vis
        if not s.reinit:
            conf = np.where(self.lost, 0.0, conf)
            accept &= ~self.lost
            self.lost |= (conf < s.lost_confidence) & self.has_template
        self.stats["refined"] += int(accept.sum())
        self.stats["predicted"] += int((~accept & good).sum())
        self.stats["lost"] += int((conf < s.lost_confidence).sum())
        self.stats["reinitialised"] += int((accept & (prev_conf < s.lost_confidence)).sum())
        self.uv, self.conf, self.pyr = uv, conf, pyr
        ntrack = int((conf >= s.lost_confidence).sum())
        if ntrack < s.min_tracked:
            raise FacejaxError(
                f"{self.where}: every track lost at frame {self.k}: {ntrack} of {len(conf)} "
                f"points above confidence {s.lost_confidence} (need {s.min_tracked}); the face "
                "left the view, the video cuts, or the frames are not of a face")
        return uv.copy(), conf.copy()

    @property
    def head_pose(self) -> np.ndarray:
        return np.full(6, np.nan) if self.pose is None else self.pose.copy()


def track_frames(
    frames: Iterable[np.ndarray],
    points: PointSet,
    geometry: FaceGeometry | None = None,
    settings: TrackerSettings | None = None,
    fps: float = 0.0,
    where: str = "video",
    progress: Callable[[int], None] | None = None,
) -> Tracks:
    """Track ``points`` (placed on the first of ``frames``) through every frame.

    Args:
      frames: an iterable of (H, W, 3) uint8 RGB frames (e.g. :func:`~facejax.vision.video.
        iter_video`); the first is the one ``points`` were placed on.
      geometry: the 3D face (:func:`face_geometry`) for head poses, visibility and
        re-initialisation from the model, or None (image-only tracking, no head pose).
      progress: called with the frame index after each frame, or None.
    Returns:
      :class:`Tracks` (``head_pose`` filled when ``geometry`` is given).
    Raises:
      FacejaxError: no frames, a frame of another size, or every track lost.
    """
    import time

    s = settings or TrackerSettings()
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise FacejaxError(f"{where}: no frames to track") from None
    t0 = time.perf_counter()
    tr = Tracker(first, points, geometry, s, where)
    uvs, confs, poses, rms = [tr.uv.copy()], [tr.conf.copy()], [tr.head_pose], [tr.pose_rms]
    if progress is not None:
        progress(0)
    for frame in it:
        uv, conf = tr.step(frame)
        uvs.append(uv)
        confs.append(conf)
        poses.append(tr.head_pose)
        rms.append(tr.pose_rms)
        if progress is not None:
            progress(tr.k)
    wall = time.perf_counter() - t0
    info = dict(points.info)
    info.update({"stats": tr.stats, "track_s": wall,
                 "track_fps": len(uvs) / wall if wall > 0 else None})
    return Tracks(
        ids=np.asarray(points.ids, dtype=np.int64), vertices=np.asarray(points.vertices),
        uv=np.stack(uvs), confidence=np.stack(confs),
        head_pose=np.stack(poses) if geometry is not None else None,
        pose_rms=np.array(rms) if geometry is not None else None,
        width=tr.w, height=tr.h, fps=float(fps), method=points.method,
        names=points.names, settings=s.to_json(), info=info)


def tracks_from_table(table, face, vertex_map: dict | None, width: int, height: int,
                      fps: float = 0.0, nframe: int | None = None) -> Tracks:
    """:class:`Tracks` from imported tracks (:func:`facejax.vision.tracks_io.read_tracks`).

    Points are identified by iBUG-68 id (0-67, tied to ``face.ibug68``) when no ``vertex_map``
    is given — the file must then hold exactly the 68 iBUG ids — or by name/id through the
    ``vertex_map`` (point → vertex). Missing (frame, point) rows are carried as confidence 0.
    """
    src = table.source
    keys = list(table.keys)
    if vertex_map is None:
        bad = [k for k in keys if not (isinstance(k, int) and 0 <= k < NIBUG)]
        if bad:
            raise FacejaxError(f"{src}: point {bad[0]!r} is not an iBUG-68 id (0-67); give a "
                               "correspondence map (--correspondence) for other point names")
        if len(keys) != NIBUG:
            raise FacejaxError(f"{src}: has {len(keys)} distinct landmarks; expected the "
                               f"{NIBUG} iBUG-68 points (ids 0-67)")
        order = np.argsort(np.asarray(keys))
        ids = np.asarray(keys)[order]
        vertices = face.ibug68[ids]
        names = None
        scheme = SCHEME
    else:
        vm = {str(k): int(v) for k, v in vertex_map.items()}
        missing = [k for k in keys if str(k) not in vm]
        if missing:
            raise FacejaxError(f"{src}: point {missing[0]!r} is not in the correspondence map "
                               f"({len(vm)} points)")
        order = np.arange(len(keys))
        ids = np.arange(len(keys))
        vertices = np.array([vm[str(k)] for k in keys], dtype=np.int64)
        names = tuple(str(k) for k in keys)
        scheme = "named"
    uv = table.uv[:, order]
    conf = table.confidence[:, order]
    if nframe is not None and uv.shape[0] < nframe:
        pad = nframe - uv.shape[0]
        uv = np.concatenate([uv, np.full((pad, *uv.shape[1:]), np.nan)])
        conf = np.concatenate([conf, np.zeros((pad, conf.shape[1]))])
    conf = np.where(np.isfinite(uv).all(-1), conf, 0.0)
    if not np.any(conf > 0):
        raise FacejaxError(f"{src}: every track has confidence 0")
    return Tracks(ids=np.asarray(ids, np.int64), vertices=np.asarray(vertices, np.int64),
                  uv=uv, confidence=conf, head_pose=None, pose_rms=None, width=int(width),
                  height=int(height), fps=float(fps), method="imported", scheme=scheme,
                  names=names, settings={}, info={"source": src})


def tracking_error(tracks_uv, truth_uv, mask=None) -> dict:
    """Mean, 95th percentile and max of the pixel distance between two (T, n, 2) tracks over
    the entries where ``mask`` (T, n) is true (all by default)."""
    e = np.linalg.norm(np.asarray(tracks_uv, float) - np.asarray(truth_uv, float), axis=-1)
    m = np.isfinite(e) if mask is None else (np.asarray(mask, bool) & np.isfinite(e))
    v = e[m]
    if v.size == 0:
        return {"mean": math.nan, "p95": math.nan, "max": math.nan, "count": 0}
    return {"mean": float(v.mean()), "p95": float(np.percentile(v, 95)), "max": float(v.max()),
            "count": int(v.size)}
