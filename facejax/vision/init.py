"""First-frame initialisation: the tracked points placed on frame 0.

The result is a :class:`~facejax.vision.points.PointSet`, made by one of:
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
solved from the 68 points (:mod:`facejax.vision.headpose`). The tracker
(:mod:`facejax.vision.track`) takes the points from there.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import cv2
import numpy as np

from facejax.errors import FacejaxError
from facejax.render.camera import frontal_camera, posed_camera
from facejax.render.camera import project as project_camera
from facejax.render.raster import Mesh, Renderer
from facejax.render.raster import Mesh as RMesh
from facejax.render.scene import eye_meshes
from facejax.vision import headpose as hp
from facejax.vision.detect import require_face
from facejax.vision.images import F32, to_gray
from facejax.vision.points import PointSet, project, ramp, view_cos
from facejax.vision.templates import half_masks, model_masks
from facejax.vision.track import TrackerSettings
from facejax.vision.tracks_io import NIBUG

# ----------------------------------------------------------------------------- init (a)


def _pose_camera(camera, pose):
    pose = np.zeros(6) if pose is None else np.asarray(pose, dtype=float)
    return posed_camera(camera, pose[:3], pose[3:])


def render_gray(face, camera, pose=None, vertex_positions=None, supersample: int = 2):
    """(H, W) uint8 gray render of the textured face (with eyes) under a head pose."""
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
        uv = project(camera, pose, points)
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
    uv = project(camera, pose, X)

    cam = _pose_camera(camera, pose)
    vis = Renderer(cam).visible([RMesh(face.vertices, face.faces)], X)
    cosv = view_cos(camera, pose, X, face.vertex_normals()[lv])
    conf = vis * ramp(cosv, settings.visibility_low, settings.visibility_high)
    mk = model_masks(face, cam, lv, uv, settings.window_size, samples=settings.samples) if masks \
        else None
    ids = np.arange(len(lv))
    info["pose0"] = [float(x) for x in pose]
    return PointSet(ids, uv, conf.astype(float), lv, "camera+model", mk, pose, None, info)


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
        uv[NIBUG:] = project(camera, pose, X[NIBUG:])
        cosv = view_cos(camera, pose, X[NIBUG:], face.vertex_normals()[lv[NIBUG:]])
        h, w = np.asarray(frame0).shape[:2]
        inside = ((uv[NIBUG:, 0] >= 0) & (uv[NIBUG:, 0] <= w - 1) & (uv[NIBUG:, 1] >= 0)
                  & (uv[NIBUG:, 1] <= h - 1))
        # Placed by a generic model, not measured: capped below full confidence.
        conf[NIBUG:] = 0.7 * inside * ramp(cosv, settings.visibility_low,
                                           settings.visibility_high)
        info["pose0_rms_px"] = res.rms_px
    elif len(lv) > NIBUG:
        keep = np.arange(NIBUG)
        lv, uv, conf = lv[keep], uv[keep], conf[keep]
        info["skin_points"] = "dropped: no head pose from the 68 landmarks"
    uv = np.where(np.isfinite(uv), uv, 0.0)
    ids = np.arange(len(lv))
    return PointSet(ids, uv, conf, lv, method,
                    half_masks(ids, settings.window_size, settings.samples), pose, None, info)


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
    cam = frontal_camera(512, 512)
    uv = np.asarray(project_camera(cam, face.vertices[face.ibug68]), dtype=float)
    # Calibration on the generic face's render: box = (133, 110, 245, 245) at 512² (default
    # cascade); express the shape in box units then map into the given box.
    ref = np.array([133.0, 110.0, 245.0, 245.0])
    rel = (uv - ref[:2]) / ref[2:]
    return np.array([box.x, box.y]) + rel * np.array([box.width, box.height])


def init_from_box(frame0, face, camera, landmark_vertices, box=None,
                  settings: TrackerSettings | None = None, source: str = "video") -> PointSet:
    """Initialisation (d): the mean shape in the Haar box (approximate landmark semantics)."""
    box = box or require_face(frame0, source)
    uv68 = mean_shape_in_box(face, box)
    ps = init_from_landmarks(frame0, uv68, face, camera, landmark_vertices, settings,
                             source=source, method="haar-mean-shape")
    ps.info["box"] = box.to_json()
    ps.info["note"] = ("landmarks placed by the model's mean shape in the Haar box: their "
                       "positions on a real face are approximate")
    return ps
