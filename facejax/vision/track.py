"""Feature tracking through a face video (host: numpy + OpenCV; never traced).

The points are placed on the first frame by :mod:`facejax.vision.init` (a
:class:`~facejax.vision.points.PointSet`); :class:`Tracker` (:func:`track_frames`) then follows
them. Each frame:
  1. frame-to-frame pyramidal Lucas–Kanade (``cv2.calcOpticalFlowPyrLK``) with a
     forward–backward check predicts every point;
  2. points whose prediction failed are re-initialised from the model and their neighbours:
     the model projection under the current head pose plus the non-rigid offset their
     neighbours show (or, without a model, the neighbours' median motion);
  3. every point is refined against its *first-frame template* by a batched Gauss–Newton
     affine Lucas–Kanade with gain and bias (:func:`~facejax.vision.templates.refine_affine`):
     no drift accumulates, and local stretch, foreshortening and shading changes are absorbed
     by the warp; template windows are Gaussian-weighted and, with a known model, masked to the
     point's own surface (:func:`~facejax.vision.templates.model_masks`), so lip and lid points
     do not follow the other lip or lid, and silhouette points do not follow the background;
  4. confidence in [0, 1] = match quality (weighted normalised cross-correlation) ×
     forward–backward agreement × visibility under the solved head pose (back-facing
     vertices get 0). A point whose refinement fails keeps its prediction with low
     confidence; partial loss is carried as low confidence, never dropped. When fewer than
     ``min_tracked`` points stay above ``min_confidence`` a FacejaxError says so.

Pixel coordinates follow :mod:`facejax.render.camera`: pixel centres at integer ``(u, v)``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable

import cv2
import numpy as np
from scipy.spatial import cKDTree

from facejax.errors import FacejaxError
from facejax.vision import headpose as hp
from facejax.vision import shape as sh
from facejax.vision.images import F32, gradients, smooth, to_gray
from facejax.vision.points import FaceGeometry, PointSet, project, ramp, view_cos
from facejax.vision.templates import make_templates, refine_affine, texture_factor
from facejax.vision.tracks_io import SCHEME

PARTIAL_MASK = 0.9  # template mask coverage below which a point is an edge point


# ----------------------------------------------------------------------------- settings


@dataclasses.dataclass(frozen=True)
class TrackerSettings:
    """Tracker parameters (all recorded in ``features.json``).

    Attributes:
      window_size: refinement template size, pixels (odd).
      samples: template samples per axis spread over the window (None: every pixel); fewer
        samples than pixels keep large windows cheap (frames are pre-smoothed).
      sigma: Gaussian weight of the template window, pixels (None: window_size / 4).
      smooth: Gaussian pre-smoothing of every frame for refinement, pixels (0: none).
      shading_px: the refinement matches each frame less its Gaussian blur of this width, pixels
        (0: none): the slow shading of a curved surface (the chin toward its outline) stays
        with the geometry as the skin slides over it, and with it in the templates the weakly
        textured skin points followed the shading instead of the skin.
      flow_window, pyramid_levels: frame-to-frame pyramidal LK window (pixels) and levels.
      max_iterations, epsilon: the pyramidal LK's stopping rule per level (iterations, and
        the update size in pixels).
      fb_threshold_px: forward–backward error above which a frame-to-frame prediction fails,
        pixels.
      fb_scale: forward–backward error that halves the confidence factor, pixels.
      iterations, translation_iterations: Gauss–Newton iterations of the refinement, the first
        ``translation_iterations`` with translation + gain/bias only.
      affine: refine an affine warp (else translation only).
      affine_damping: pull of the affine part toward its previous value (relative).
      ramp: model a linear illumination ramp across each window (shading changes).
      max_shift: largest accepted refinement move away from the prediction, pixels.
      ncc_low, ncc_high: match NCC mapped to confidence 0 and 1.
      min_confidence: a point below this counts as lost (and is re-initialised).
      reinit: re-acquire lost points (template match at their prediction); without it a lost
        point keeps confidence 0 (its prediction is still carried) for the rest of the clip.
      min_tracked: fewer points above ``min_confidence`` than this is "every track lost".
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

    window_size: int = 21
    samples: int | None = 13
    sigma: float | None = None
    smooth: float = 0.8
    shading_px: float = 4.0
    flow_window: int = 21
    pyramid_levels: int = 3
    max_iterations: int = 30
    epsilon: float = 0.01
    fb_threshold_px: float = 2.0
    fb_scale: float = 0.5
    iterations: int = 6
    translation_iterations: int = 2
    affine: bool = True
    affine_damping: float = 0.3
    ramp: bool = True
    max_shift: float = 3.0
    ncc_low: float = 0.5
    ncc_high: float = 0.85
    min_confidence: float = 0.2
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
        for name, value, hi in (("window_size", self.window_size, None),
                                ("samples", self.samples, self.window_size),
                                ("flow_window", self.flow_window, None)):
            if value is not None and (value < 5 or value % 2 == 0 or hi is not None and value > hi):
                limit = " and <= window_size" if hi is not None else ""
                raise FacejaxError(f"tracker {name} must be odd and >= 5{limit}, got {value}")
        if not self.shading_px >= 0:
            raise FacejaxError(f"tracker shading must be >= 0 px (0: off), got {self.shading_px}")
        if self.max_iterations < 1 or not self.epsilon > 0:
            raise FacejaxError(f"need max_iterations >= 1 and epsilon > 0, got "
                               f"{self.max_iterations} and {self.epsilon}")
        if not 0 <= self.pyramid_levels <= 6:
            raise FacejaxError(f"pyramid_levels must be 0-6, got {self.pyramid_levels}")
        if not 0 < self.ncc_low < self.ncc_high <= 1:
            raise FacejaxError("need 0 < ncc_low < ncc_high <= 1")
        if self.iterations < 1 or not 0 <= self.translation_iterations <= self.iterations:
            raise FacejaxError("need iterations >= 1 and 0 <= translation_iterations <= "
                               "iterations")

    @property
    def weight_sigma(self) -> float:
        return self.window_size / 4.0 if self.sigma is None else float(self.sigma)

    @classmethod
    def from_config(cls, tracking) -> TrackerSettings:
        """From the ``[tracking]`` section (:class:`facejax.config.TrackingConfig`): its tracker
        keys, named as here."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{f.name: getattr(tracking, f.name) for f in dataclasses.fields(tracking)
                      if f.name in names})

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["sigma"] = self.weight_sigma
        return d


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
        img = smooth(g8, s.smooth, s.shading_px)
        masks = points.masks
        self.tmpl = make_templates(img, uv, s.window_size, s.weight_sigma, masks, s.samples)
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
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, s.max_iterations, s.epsilon)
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
        s = self.s
        ref = self.tmpl.center
        anchors = good & (prev_conf >= s.min_confidence)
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
            return project(g.camera, self.pose, g.points)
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
        good = st & stb & (fb < s.fb_threshold_px) & self._inside(q)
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
        img = smooth(g8, s.smooth, s.shading_px)
        grads = gradients(img)
        A0 = self.A.copy()
        c, A, ncc, ok, cov = refine_affine(img, grads, self.tmpl, q, A0, s.iterations,
                                         s.translation_iterations, s.affine, s.affine_damping,
                                         s.weight_sigma, s.window_size, s.ramp,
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
        c_match = ramp(ncc, s.ncc_low, s.ncc_high)
        c_fb = np.where(self.partial & flow_ok, 1.0, 1.0 / (1.0 + (fb / s.fb_scale) ** 2))
        good = good | (self.partial & flow_ok)
        conf = np.where(accept, c_match * np.where(good, 0.5 + 0.5 * c_fb, 0.6),
                        np.where(good, 0.25 * c_fb, 0.0))
        conf *= self.texture_factor
        if self._shaped:
            # A match the tracker does not trust (below the lost line: weak texture, the
            # jaw contour, a lip rim) is less accurate than the fitted model's projection.
            uv = np.where((accept & (conf < s.min_confidence))[:, None], pred, uv)
        conf = np.where(self._inside(uv), conf, 0.0)
        # Visibility under the head pose solved from the final points.
        if self.geo is not None and self._solve_pose(uv, conf):
            g = self.geo
            cosv = view_cos(g.camera, self.pose, g.points, g.normals)
            vis = np.where(np.isfinite(g.points).all(1),
                           ramp(cosv, s.visibility_low, s.visibility_high), 1.0)
            hidden = vis <= 0
            if np.any(hidden):  # back-facing: carry the model's position, confidence 0
                model = project(g.camera, self.pose, g.points) if self.model_uv is None \
                    else self.model_uv
                keep = hidden & np.isfinite(model).all(1)
                uv[keep] = model[keep]
            conf = conf * vis
        if not s.reinit:
            conf = np.where(self.lost, 0.0, conf)
            accept &= ~self.lost
            self.lost |= (conf < s.min_confidence) & self.has_template
        self.stats["refined"] += int(accept.sum())
        self.stats["predicted"] += int((~accept & good).sum())
        self.stats["lost"] += int((conf < s.min_confidence).sum())
        self.stats["reinitialised"] += int((accept & (prev_conf < s.min_confidence)).sum())
        self.uv, self.conf, self.pyr = uv, conf, pyr
        ntrack = int((conf >= s.min_confidence).sum())
        if ntrack < s.min_tracked:
            raise FacejaxError(
                f"{self.where}: every track lost at frame {self.k}: {ntrack} of {len(conf)} "
                f"points above confidence {s.min_confidence} (need {s.min_tracked}); the face "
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
      geometry: the 3D face (:func:`~facejax.vision.points.face_geometry`) for head poses,
        visibility and re-initialisation from the model, or None (image-only tracking, no head
        pose).
      progress: called with the frame index after each frame, or None.
    Returns:
      :class:`Tracks` (``head_pose`` filled when ``geometry`` is given).
    Raises:
      FacejaxError: no frames, a frame of another size, or every track lost.
    """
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
