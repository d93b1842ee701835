"""Feature tracking: detection, tracking accuracy on rendered clips with known truth, head pose,
file formats, the ``facejax track`` command and its bad-input messages.

Test clips are rendered here from the generic face (Loop level 1) with a known camera: a rigid
±15° yaw, and a non-rigid stand-in for an expression (the mesh warped smoothly: mouth corners
up and out, brows up, jaw opened with the mandible weights) until ``facejax synth`` clips exist.
Truth is the projection of the point vertices; points the renderer finds hidden are left out of
the accuracy figures and must carry low confidence.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from facejax.app.outputs import MARKER
from facejax.errors import FacejaxError
from facejax.mesh import generic_face
from facejax.mesh.landmarks import boundary_loops
from facejax.render.camera import camera_to_json, frontal_camera, posed_camera, project
from facejax.render.raster import Mesh, Renderer
from facejax.render.scene import eye_meshes
from facejax.vision import headpose as hp
from facejax.vision import imported as IM
from facejax.vision import init as VI
from facejax.vision import points as P
from facejax.vision import track as T
from facejax.vision import tracks_io as io
from facejax.vision.detect import detect_face, detect_faces, require_face
from facejax.vision.video import read_video, write_video

pytestmark = pytest.mark.heavy(2)

SIZE = 512
LEVEL = 1
YAW_DEG = 15.0
YAW_FPS = 15.0  # the ±15° clip: 2 s at 15 frames/s (30 frames, up to 2° per frame)
EXPR_FRAMES = 24
NOISE = 5.0 / 255.0
# Accuracy targets (issue 4), pixels / degrees.
MEAN_PX, P95_PX, NOISY_MEAN_PX, POSE_DEG = 0.5, 1.5, 1.0, 2.0
CONFIDENT = 0.5  # "confident" points for the accuracy figures
HIDDEN_CONF_MAX = 0.1  # mean confidence of points the renderer finds hidden


# ----------------------------------------------------------------------------- clips


def _expression(face, smile: float, surprise: float) -> np.ndarray:
    """A smooth non-rigid warp of the skin standing in for smile → surprise (m)."""
    V = face.vertices
    v = V.copy()
    lm = face.landmarks
    for side, sx in (("l", 1.0), ("r", -1.0)):
        w = np.exp(-np.sum((V - V[lm[f"cheilion_{side}"]]) ** 2, 1) / (2 * 0.015**2))
        v += smile * w[:, None] * np.array([sx * 0.004, 0.004, -0.001])
    for i in range(17, 27):
        w = np.exp(-np.sum((V - V[lm[f"ibug{i}"]]) ** 2, 1) / (2 * 0.012**2))
        v[:, 1] += surprise * 0.004 * w
    th = surprise * math.radians(8.0) * face.mandible  # jaw opens about the hinge axis (x)
    y, z = v[:, 1].copy(), v[:, 2].copy()
    v[:, 1] = np.cos(th) * y - np.sin(th) * z
    v[:, 2] = np.sin(th) * y + np.cos(th) * z
    return v


class Clip:
    """Rendered frames with their truth: ``uv`` (T, n, 2), ``visible`` (T, n), poses (T, 6)."""

    def __init__(self, face, camera, verts, poses, fps):
        self.face, self.camera, self.poses, self.fps = face, camera, np.asarray(poses), fps
        self.lv = P.default_landmark_vertices(face)
        eyes = eye_meshes(face)
        frames, uv, vis = [], [], []
        for k in range(len(verts)):
            cam = posed_camera(camera, self.poses[k, :3], self.poses[k, 3:])
            r = Renderer(cam, background=(30, 30, 30), supersample=2)
            skin = Mesh(verts[k], face.faces, uv=face.uv, texture=face.texture)
            frames.append(r.render([skin, *eyes]))
            uv.append(np.asarray(project(cam, verts[k][self.lv]), dtype=float))
            vis.append(r.visible([Mesh(verts[k], face.faces)], verts[k][self.lv]))
        self.frames, self.uv, self.visible = np.stack(frames), np.stack(uv), np.stack(vis)

    def noisy(self, sigma: float, seed: int = 0) -> np.ndarray:
        rng = np.random.default_rng(seed)
        f = self.frames + rng.normal(0.0, 255.0 * sigma, self.frames.shape)
        return np.clip(np.rint(f), 0, 255).astype(np.uint8)

    def write(self, folder, frames=None) -> None:
        """A clip folder as ``facejax synth`` writes it."""
        (folder / "truth").mkdir(parents=True, exist_ok=True)
        write_video(folder / "video.mp4", self.frames if frames is None else frames, self.fps)
        (folder / "camera.json").write_text(json.dumps(camera_to_json(self.camera)))
        io.write_clip_json(folder / "clip.json", io.clip_metadata(
            self.lv, SIZE, SIZE, self.fps, len(self.frames), {"level": LEVEL}))
        io.write_features_csv(folder / "truth" / "landmarks2d.csv", self.uv,
                              np.ones(self.uv.shape[:2]), np.arange(len(self.lv)))
        io.write_head_pose_csv(folder / "truth" / "head_pose.csv", self.poses)


@pytest.fixture(scope="module")
def face():
    return generic_face(LEVEL)


@pytest.fixture(scope="module")
def camera():
    return frontal_camera(SIZE, SIZE)


@pytest.fixture(scope="module")
def yaw_clip(face, camera):
    n = int(2 * YAW_FPS)
    yaw = np.radians(YAW_DEG) * np.sin(2 * np.pi * np.arange(n) / n)
    poses = np.zeros((n, 6))
    poses[:, 1] = yaw
    return Clip(face, camera, [face.vertices] * n, poses, YAW_FPS)


@pytest.fixture(scope="module")
def expr_clip(face, camera):
    s = np.linspace(0.0, 1.0, EXPR_FRAMES)
    smile = np.clip(2 * s, 0, 1) * np.sqrt(np.clip(2 - 2 * s, 0, 1))
    surprise = np.clip(2 * s - 1, 0, 1)
    verts = [_expression(face, a, b) for a, b in zip(smile, surprise, strict=True)]
    return Clip(face, camera, verts, np.zeros((EXPR_FRAMES, 6)), 30.0)


def _track(clip, frames=None, settings=None):
    frames = clip.frames if frames is None else frames
    ps = VI.init_from_camera(frames[0], clip.face, clip.camera, clip.lv, settings=settings)
    geo = P.face_geometry(clip.face, ps.ids, ps.vertices, clip.camera)
    return T.track_frames(frames, ps, geo, settings, clip.fps)


def _errors(tracks, clip):
    e = np.linalg.norm(tracks.uv - clip.uv, axis=2)
    return e, tracks.confidence


# ----------------------------------------------------------------------------- detection


def test_haar_finds_exactly_one_face_on_astronaut():
    from skimage.data import astronaut

    img = astronaut()
    faces = detect_faces(img)
    assert len(faces) == 1
    b = faces[0]
    # Eileen Collins's face: around (225, 115) in the 512x512 photograph.
    assert 190 < b.center[0] < 260 and 80 < b.center[1] < 150
    assert 60 < b.width < 140
    assert detect_face(img) == b


def test_no_face_on_a_blank_image():
    blank = np.full((240, 320, 3), 128, np.uint8)
    assert detect_face(blank) is None
    with pytest.raises(FacejaxError, match=r"blank\.png: no face found in the first frame"):
        require_face(blank, "blank.png")


def test_detector_finds_the_rendered_face(yaw_clip):
    box = detect_face(yaw_clip.frames[0])
    assert box is not None
    inner = yaw_clip.uv[0, 17:68]
    assert box.x < inner[:, 0].mean() < box.x + box.width
    assert box.y < inner[:, 1].mean() < box.y + box.height


# ----------------------------------------------------------------------------- skin points


def test_skin_points_are_deterministic_spread_and_level_independent(face):
    lv = P.default_landmark_vertices(face)
    assert len(lv) > 68 + P.DEFAULT_SKIN_POINTS  # the spread points and the muscles' own
    assert len(P.skin_points(face, muscles=False)) == P.DEFAULT_SKIN_POINTS
    np.testing.assert_array_equal(lv[:68], face.ibug68)
    skin = lv[68:]
    assert len(np.unique(lv)) == len(lv)
    np.testing.assert_array_equal(skin, P.skin_points(face))  # deterministic
    np.testing.assert_array_equal(skin, P.skin_points(generic_face(0)))  # same ids per level
    p = face.vertices[skin]
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(len(p))
    assert d.min() > 0.005  # well spread: no two closer than 5 mm
    lm = face.landmarks
    y = p[:, 1]
    assert (y > face.vertices[lm["ibug24"], 1]).sum() >= 8  # forehead
    assert (y < face.vertices[lm["ibug57"], 1]).sum() >= 5  # chin
    assert (p[:, 0] > 0.03).sum() >= 10 and (p[:, 0] < -0.03).sum() >= 10  # both cheeks
    # No template window reaches over the face's outline in a frontal view (the chin's and the
    # forehead's receding skin is farther from the border in 3D than in the image).
    outline = max(boundary_loops(face.faces), key=len)
    gap = np.linalg.norm(p[:, None, :2] - face.vertices[outline][None, :, :2], axis=2).min(1)
    assert gap.min() > P.SKIN_BORDER_CLEARANCE


def test_each_side_of_every_bilateral_muscle_has_its_own_point(face):
    """A point within each insertion, and not the same one for the left and right muscle:
    one midline chin point could not tell mentalis left from right (farthest-point sampling
    alone gave both the menton landmark as nearest)."""
    from facejax.muscles.anatomy import place_muscles

    lv = P.default_landmark_vertices(face)
    p = face.vertices[lv]
    insertions = {g.name: g for g in place_muscles(face) if g.kind != "sphincter"}
    for name, left in insertions.items():
        if not name.endswith("_l"):
            continue
        right = insertions[name[:-2] + "_r"]
        nearest = []
        for g in (left, right):
            d = np.linalg.norm(p - g.centre, axis=1)
            assert d.min() < g.radius, (g.name, d.min())
            nearest.append(int(np.argmin(d)))
        assert nearest[0] != nearest[1], name


# ----------------------------------------------------------------------------- head pose


def test_head_pose_recovers_a_known_pose_in_the_camera_convention(face, camera):
    lv = P.default_landmark_vertices(face)
    X = face.vertices[lv]
    pose = np.array([0.1, -0.2, 0.05, 0.004, -0.003, 0.01])
    uv = np.asarray(project(posed_camera(camera, pose[:3], pose[3:]), X))
    res = hp.solve_head_pose(uv, X, camera)
    assert res.ok and res.rms_px < 1e-3
    np.testing.assert_allclose(res.rvec, pose[:3], atol=1e-6)
    np.testing.assert_allclose(res.tvec, pose[3:], atol=1e-7)
    # Low-confidence points are dropped: garbage there does not move the pose.
    bad = uv.copy()
    bad[:20] += 40.0
    conf = np.ones(len(uv))
    conf[:20] = 0.1
    res2 = hp.solve_head_pose(bad, X, camera, conf)
    np.testing.assert_allclose(res2.rvec, pose[:3], atol=1e-6)
    assert not res2.used[:20].any()
    assert not hp.solve_head_pose(uv, X, camera, np.zeros(len(uv))).ok


# ----------------------------------------------------------------------------- tracking


def test_rigid_yaw_clip_head_pose_within_2_degrees(yaw_clip):
    tr = _track(yaw_clip)
    err = hp.rotation_error_deg(tr.head_pose[:, :3], yaw_clip.poses[:, :3])
    assert np.all(np.isfinite(err))
    assert err.max() <= POSE_DEG
    assert np.abs(tr.head_pose[:, 3:] - yaw_clip.poses[:, 3:]).max() < 0.005  # m
    e, c = _errors(tr, yaw_clip)
    vis = yaw_clip.visible
    good = vis & (c >= CONFIDENT)
    assert e[good].mean() <= MEAN_PX and np.percentile(e[good], 95) <= P95_PX
    assert e[vis].mean() <= 2 * MEAN_PX
    # Points the renderer finds hidden are carried with (near) zero confidence.
    assert c[~vis].mean() <= HIDDEN_CONF_MAX
    assert np.all((c >= 0) & (c <= 1))


def test_nonrigid_clip_landmark_accuracy(expr_clip):
    tr = _track(expr_clip)
    e, c = _errors(tr, expr_clip)
    vis = expr_clip.visible
    ibug = np.zeros_like(vis)
    ibug[:, :68] = True
    good = ibug & vis & (c >= CONFIDENT)
    assert good.sum() > 0.6 * (ibug & vis).sum()  # most visible landmarks stay confident
    assert e[good].mean() <= MEAN_PX
    assert np.percentile(e[good], 95) <= P95_PX
    skin = ~ibug & vis
    assert e[skin].mean() <= MEAN_PX and np.percentile(e[skin], 95) <= P95_PX
    assert c[~vis].mean() <= HIDDEN_CONF_MAX
    # Confidence means something: the least confident visible points are the least accurate.
    low = vis & (c < 0.2)
    if low.sum() > 20:
        assert e[low].mean() > e[good].mean()


def test_nonrigid_clip_with_image_noise(expr_clip):
    tr = _track(expr_clip, expr_clip.noisy(NOISE))
    e, c = _errors(tr, expr_clip)
    vis = expr_clip.visible
    good = vis & (c >= CONFIDENT)
    assert e[good].mean() <= NOISY_MEAN_PX
    assert e[vis].mean() <= 2 * NOISY_MEAN_PX


def test_shading_that_stays_while_weak_texture_moves():
    """Skin texture of 1 gray level (std) sliding up 1 px per frame over a dark band that stays
    where it is (the shading toward the chin's outline): templates matched on the frame less
    its 4-px blur follow the texture; on the raw frame they lag toward the band."""
    size = 160
    rng = np.random.default_rng(0)
    tex0 = cv2.GaussianBlur(rng.normal(0, 1, (2 * size, 2 * size)).astype(np.float32), (0, 0), 1)
    tex0 /= tex0.std()
    rows = np.arange(size, dtype=np.float32)[:, None] * np.ones((1, size), np.float32)
    shade = 60 + 120 / (1 + np.exp((rows - 100) / 5))
    frames, moved = [], np.array([[0.0, -k] for k in range(6)])
    for d in moved:
        M = np.float32([[1, 0, d[0] - size / 2], [0, 1, d[1] - size / 2]])
        tex = cv2.warpAffine(tex0, M, (size, size), flags=cv2.INTER_CUBIC)
        img = np.clip(shade * (1 + tex / 100) + tex, 0, 255).astype(np.uint8)
        frames.append(np.repeat(img[..., None], 3, 2))
    gx, gy = np.meshgrid(np.arange(50, 111, 12.0), np.arange(70, 95, 6.0))
    uv = np.stack([gx.ravel(), gy.ravel()], 1)
    n = len(uv)
    ps = P.PointSet(np.arange(n) + 68, uv, np.ones(n), -np.ones(n, int), "test")
    err = {}
    for shading in (0.0, T.TrackerSettings().shading_px):
        tr = T.track_frames(frames, ps, None, T.TrackerSettings(shading_px=shading))
        err[shading] = np.linalg.norm(tr.uv - (uv[None] + moved[:, None]), axis=2).mean()
    raw, flat = err.values()  # measured 0.10 and 0.04 px
    assert flat <= 0.5 * raw and flat < 0.06, err


def test_init_from_camera_refines_a_wrong_frame0_pose(yaw_clip):
    # Frame 10 is turned ~13°; start from the identity pose and let the render match find it.
    k = 10
    ps = VI.init_from_camera(yaw_clip.frames[k], yaw_clip.face, yaw_clip.camera, yaw_clip.lv)
    err = hp.rotation_error_deg(ps.pose0[:3], yaw_clip.poses[k, :3])
    assert err < 1.0
    ok = ps.confidence > 0.5
    assert np.median(np.linalg.norm(ps.uv[ok] - yaw_clip.uv[k][ok], axis=1)) < 0.5


def test_every_track_lost_is_an_error(yaw_clip):
    frames = yaw_clip.frames[:4].copy()
    frames[2:] = 128  # the face disappears
    with pytest.raises(FacejaxError, match=r"clip\.mp4: every track lost at frame 2"):
        ps = VI.init_from_camera(frames[0], yaw_clip.face, yaw_clip.camera, yaw_clip.lv)
        geo = P.face_geometry(yaw_clip.face, ps.ids, ps.vertices, yaw_clip.camera)
        T.track_frames(frames, ps, geo, where="clip.mp4")


def test_partial_occlusion_is_low_confidence_not_lost(yaw_clip):
    clean = yaw_clip.frames[:6]
    frames = clean.copy()
    frames[3:, :, 256:] = 30  # the subject's left half of the image goes dark

    def run(f):
        ps = VI.init_from_camera(f[0], yaw_clip.face, yaw_clip.camera, yaw_clip.lv)
        geo = P.face_geometry(yaw_clip.face, ps.ids, ps.vertices, yaw_clip.camera)
        return T.track_frames(f, ps, geo)

    tr, ref = run(frames), run(clean)
    right = yaw_clip.uv[0, :, 0] > 270
    # Visible in the last frame and clear of the dark edge at u = 256 by a template's half
    # window and the reach of the shading blur the refinement subtracts (10 + 3 x 4 px).
    s = T.TrackerSettings()
    left = yaw_clip.uv[len(clean) - 1, :, 0] < 256 - s.window_size // 2 - 3 * s.shading_px
    assert tr.confidence[-1, right].mean() < 0.1  # hidden: carried, not trusted
    # The visible half keeps its confidence (what the clean clip gives it).
    assert tr.confidence[-1, left].mean() > ref.confidence[-1, left].mean() - 0.05
    assert np.all(np.isfinite(tr.uv))


# ----------------------------------------------------------------------------- (b) and (c)


def _write_tiny_lbf(path, face):
    """A valid one-stage FacemarkLBF model with zero regression: it returns the mean shape
    (the generic face's iBUG-68, in Haar-box units) inside the face box."""
    box = VI.mean_shape_in_box(face, _Box(133, 110, 245, 245))
    c = np.array([133 + 245 / 2, 110 + 245 / 2])
    ms = (box - c) / (245 / 2)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in (("stages_n", 1), ("tree_n", 1), ("tree_depth", 2), ("n_landmarks", 68)):
        fs.write(k, v)
    fs.write("regressor_meanshape", ms.astype(np.float64))
    for i in range(68):
        fs.write(f"tree_0_{i}_0", np.zeros((4, 4)))
        fs.startWriteStruct(f"thresholds_0_{i}_0", cv2.FileNode_SEQ)
        for _ in range(4):
            fs.write("", 0)
        fs.endWriteStruct()
    fs.write("weights_0", np.zeros((136, 136)))
    fs.release()


class _Box:
    def __init__(self, x, y, w, h):
        self.x, self.y, self.width, self.height = x, y, w, h


def test_facemark_init_with_a_tiny_model(tmp_path, yaw_clip):
    model = tmp_path / "lbfmodel.yaml"
    _write_tiny_lbf(model, yaw_clip.face)
    f0 = yaw_clip.frames[0]
    ps = VI.init_from_facemark(f0, model, yaw_clip.face, yaw_clip.camera, yaw_clip.lv)
    assert ps.method == "facemark" and ps.npoint == len(yaw_clip.lv)
    box = detect_face(f0)
    np.testing.assert_allclose(ps.uv[:68], VI.mean_shape_in_box(yaw_clip.face, box), atol=1e-3)
    # The mean shape in the box lands near the true landmarks of this face.
    assert np.median(np.linalg.norm(ps.uv[:68] - yaw_clip.uv[0, :68], axis=1)) < 8.0
    assert np.all(np.isfinite(ps.uv)) and ps.pose0 is not None


def test_landmark_file_init_places_skin_points(tmp_path, yaw_clip):
    path = tmp_path / "lm.csv"
    io.write_landmarks_2d(path, yaw_clip.uv[0, :68])
    uv68 = io.read_landmarks_2d(path)
    np.testing.assert_allclose(uv68, yaw_clip.uv[0, :68], atol=1e-4)
    ps = VI.init_from_landmarks(yaw_clip.frames[0], uv68, yaw_clip.face, yaw_clip.camera,
                               yaw_clip.lv)
    # Skin points come from the pose solved from the 68: exact for the model's own face.
    ok = ps.confidence[68:] > 0
    assert ok.sum() > 60
    np.testing.assert_allclose(ps.uv[68:][ok], yaw_clip.uv[0, 68:][ok], atol=0.05)
    # JSON form: a list of [u, v].
    jpath = tmp_path / "lm.json"
    jpath.write_text(json.dumps({"landmarks": yaw_clip.uv[0, :68].tolist()}))
    np.testing.assert_allclose(io.read_landmarks_2d(jpath), uv68, atol=1e-4)


def test_imported_ibug_tracks_give_head_pose(tmp_path, yaw_clip):
    path = tmp_path / "other_tool.csv"
    io.write_features_csv(path, yaw_clip.uv[:, :68], np.ones((len(yaw_clip.uv), 68)),
                          np.arange(68))
    table = io.read_tracks(path)
    tr = IM.tracks_from_table(table, yaw_clip.face, None, SIZE, SIZE, yaw_clip.fps)
    np.testing.assert_array_equal(tr.vertices, yaw_clip.face.ibug68)
    geo = P.face_geometry(yaw_clip.face, tr.ids, tr.vertices, yaw_clip.camera)
    poses, rms = hp.track_head_pose(tr.uv, geo.points, yaw_clip.camera, tr.confidence,
                                    geo.rigid)
    assert hp.rotation_error_deg(poses[:, :3], yaw_clip.poses[:, :3]).max() < 0.01
    # A point -> vertex map for named points (JSON tracks).
    names = [f"p{i}" for i in range(10)]
    jpath = tmp_path / "named.json"
    jpath.write_text(json.dumps({"landmarks": names,
                                 "frames": yaw_clip.uv[:, 68:78].tolist()}))
    vmap = {n: int(v) for n, v in zip(names, yaw_clip.lv[68:78], strict=True)}
    mpath = tmp_path / "map.json"
    mpath.write_text(json.dumps(vmap))
    tr2 = IM.tracks_from_table(io.read_tracks(jpath), yaw_clip.face,
                              io.read_correspondence(mpath, yaw_clip.face.nvert), SIZE, SIZE)
    assert tr2.scheme == "named" and tr2.names == tuple(names)
    np.testing.assert_array_equal(tr2.vertices, yaw_clip.lv[68:78])


# ----------------------------------------------------------------------------- formats


def test_file_formats_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    uv = rng.uniform(0, 500, (5, 7, 2))
    conf = rng.uniform(0, 1, (5, 7))
    ids = np.array([0, 1, 2, 3, 68, 69, 70])
    io.write_features_csv(tmp_path / "f.csv", uv, conf, ids)
    t = io.read_tracks(tmp_path / "f.csv")
    assert t.keys == tuple(int(i) for i in ids)
    np.testing.assert_allclose(t.uv, uv, atol=1e-4)
    np.testing.assert_allclose(t.confidence, conf, atol=1e-4)
    poses = rng.normal(size=(5, 6))
    poses[2] = np.nan
    io.write_head_pose_csv(tmp_path / "p.csv", poses)
    np.testing.assert_allclose(io.read_head_pose_csv(tmp_path / "p.csv"), poses, rtol=1e-6)
    meta = io.clip_metadata(list(range(100)), 512, 384, 30.0, 60, {"level": 1}, [0] * 6)
    io.write_clip_json(tmp_path / "clip.json", meta)
    m = io.read_clip_json(tmp_path / "clip.json")
    assert (m.width, m.height, m.fps, m.frames) == (512, 384, 30.0, 60)
    np.testing.assert_array_equal(m.landmark_vertices, np.arange(100))


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("content, match", [
    ("landmark,u,v\n" + "".join(f"{i},{i}.0,{i}.0\n" for i in range(67)),
     r"has 67 points; expected 68 iBUG-68 points \(ids 0-67\)"),
    ("landmark,u,v\n" + "".join(f"{i},{'nan' if i == 5 else i},{i}\n" for i in range(68)),
     r"line 7: u is 'nan'; every coordinate must be a finite number"),
    ("landmark,u,v\n" + "".join(f"{i + 1},{i},{i}\n" for i in range(68)),
     r"landmark ids \[68\] are outside 0-67"),
    ("x,y\n1,2\n", r"landmark CSV must start with the header landmark,u,v"),
])
def test_bad_landmark_files(tmp_path, content, match):
    p = tmp_path / "lm.csv"
    p.write_text(content)
    with pytest.raises(FacejaxError, match=r"lm\.csv: " + match):
        io.read_landmarks_2d(p)


@pytest.mark.parametrize("kw, match", [
    ({"window_size": 20}, r"window_size must be odd"),
    ({"shading_px": -1.0}, r"shading must be >= 0 px"),
    ({"shading_px": float("nan")}, r"shading must be >= 0 px"),
    ({"ncc_low": 0.9, "ncc_high": 0.8}, r"ncc_low < ncc_high"),
])
def test_bad_tracker_settings(kw, match):
    with pytest.raises(FacejaxError, match=match):
        T.TrackerSettings(**kw)


def test_bad_landmark_json_and_missing_files(tmp_path):
    p = tmp_path / "lm.json"
    p.write_text(json.dumps([[1.0, 2.0]] * 67 + [[float("nan"), 1.0]]))
    with pytest.raises(FacejaxError, match=r"lm\.json: landmarks \[67\] have NaN or inf"):
        io.read_landmarks_2d(p)
    p.write_text("{not json")
    with pytest.raises(FacejaxError, match=r"lm\.json: landmark file is not valid JSON"):
        io.read_landmarks_2d(p)
    with pytest.raises(FacejaxError, match=r"nope\.csv: no such landmark file"):
        io.read_landmarks_2d(tmp_path / "nope.csv")
    with pytest.raises(FacejaxError, match=r"no such landmark model file"):
        VI.check_lbf_model(tmp_path / "lbfmodel.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\n---\nfoo: 1\n")
    with pytest.raises(FacejaxError, match=r"bad\.yaml: not an OpenCV FacemarkLBF model"):
        VI.check_lbf_model(bad)
    bad.write_bytes(b"\x00\x01garbage")
    with pytest.raises(FacejaxError, match=r"bad\.yaml: not an OpenCV FacemarkLBF model"):
        VI.check_lbf_model(bad)


def test_bad_imported_tracks(tmp_path, face):
    p = tmp_path / "t.csv"
    p.write_text("frame,landmark,u,v\n0,0,1,2\n0,1,nan,2\n")
    with pytest.raises(FacejaxError, match=r"t\.csv: line 3: u is 'nan'"):
        io.read_tracks(p)
    p.write_text("frame,landmark,u,v\n" + "".join(f"0,{i},1,2\n" for i in range(60)))
    with pytest.raises(FacejaxError, match=r"t\.csv: has 60 distinct landmarks; expected the "
                                           r"68 iBUG-68 points"):
        IM.tracks_from_table(io.read_tracks(p), face, None, SIZE, SIZE)
    p.write_text("frame,landmark,x\n")
    with pytest.raises(FacejaxError, match=r"t\.csv: track CSV needs the columns"):
        io.read_tracks(p)
    m = tmp_path / "map.json"
    m.write_text(json.dumps({"a": face.nvert}))
    with pytest.raises(FacejaxError, match=r"map\.json: point 'a': vertex \d+ is outside"):
        io.read_correspondence(m, face.nvert)


# ----------------------------------------------------------------------------- the command


def _run(argv, capsys):
    from facejax.app.cli import main

    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_track_command_on_a_synthetic_clip_folder(tmp_path, yaw_clip, capsys):
    clip = tmp_path / "clip"
    yaw_clip.write(clip)
    out = tmp_path / "out"
    rc, stdout, err = _run(["track", str(clip / "video.mp4"), "--out", str(out)], capsys)
    assert rc == 0, err
    assert f"results: {out}" in stdout
    names = sorted(p.name for p in out.iterdir() if p.name != MARKER)
    assert names == ["confidence.png", "config.json", "features.csv", "features.json",
                     "head_pose.csv", "overlay.mp4"]
    meta = json.loads((out / "features.json").read_text())
    n = len(yaw_clip.lv)
    assert meta["scheme"] == "ibug68+skin" and meta["image_size"] == [SIZE, SIZE]
    assert meta["fps"] == pytest.approx(YAW_FPS) and meta["points"] == n
    assert meta["landmark_vertices"] == [int(v) for v in yaw_clip.lv]
    assert meta["init"]["method"] == "camera+model" and meta["camera_source"] == "camera.json"
    assert meta["tracker"]["window_size"] == T.TrackerSettings().window_size
    feats = io.read_tracks(out / "features.csv")
    assert feats.uv.shape == (len(yaw_clip.frames), n, 2)
    assert np.all((feats.confidence >= 0) & (feats.confidence <= 1))
    truth = io.read_tracks(clip / "truth" / "landmarks2d.csv")
    e = np.linalg.norm(feats.uv - truth.uv, axis=2)
    good = yaw_clip.visible & (feats.confidence >= CONFIDENT)
    assert e[good].mean() < 1.0  # through MPEG-4 compression
    poses = io.read_head_pose_csv(out / "head_pose.csv")
    assert hp.rotation_error_deg(poses[:, :3], yaw_clip.poses[:, :3]).max() <= POSE_DEG
    video, _ = read_video(out / "overlay.mp4")
    assert video.shape == (len(yaw_clip.frames), SIZE, SIZE, 3)
    png = cv2.imread(str(out / "confidence.png"))
    assert png is not None and png.shape[0] > 400 and png.shape[1] > 600
    # A second run replaces the earlier results folder; an unrelated folder is refused.
    rc, _, _ = _run(["track", str(clip / "video.mp4"), "--out", str(out)], capsys)
    assert rc == 0
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    rc, _, err = _run(["track", str(clip / "video.mp4"), "--out", str(other)], capsys)
    assert rc == 2 and "not a facejax results folder" in err


def _one_line_error(argv, capsys, match):
    rc, _, err = _run(argv, capsys)
    assert rc == 2
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("facejax track: error: ")
    assert __import__("re").search(match, lines[-1]), lines[-1]
    return lines[-1]


def test_track_command_bad_inputs(tmp_path, yaw_clip, capsys):
    out = str(tmp_path / "out")
    _one_line_error(["track", str(tmp_path / "missing.mp4"), "--out", out], capsys,
                    r"missing\.mp4: no such video file")
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(np.random.default_rng(0).bytes(5000))
    _one_line_error(["track", str(corrupt), "--out", out], capsys,
                    r"corrupt\.mp4: (cannot open as a video|video has no decodable frames)")
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    _one_line_error(["track", str(empty), "--out", out], capsys,
                    r"empty\.mp4: (cannot open as a video|video has no decodable frames)")
    blank = tmp_path / "blank" / "video.mp4"
    blank.parent.mkdir()
    write_video(blank, np.full((3, 128, 128, 3), 90, np.uint8), 30.0)
    _one_line_error(["track", str(blank), "--out", out], capsys,
                    r"video\.mp4: no face found in any of its frames")
    _one_line_error(["track", str(blank), "--init", "haar", "--out", out], capsys,
                    r"video\.mp4: no face found in the first frame")
    _one_line_error(["track", str(blank), "--out", out, "--landmark-model",
                     str(tmp_path / "lbfmodel.yaml")], capsys,
                    r"--landmark-model .*lbfmodel\.yaml: no such file")
    lm = tmp_path / "lm.csv"
    lm.write_text("landmark,u,v\n" + "".join(f"{i},{i},{i}\n" for i in range(50)))
    _one_line_error(["track", str(blank), "--out", out, "--landmarks", str(lm)], capsys,
                    r"lm\.csv: has 50 points; expected 68 iBUG-68 points")
    # The face disappears after the first frame of a clip with a known camera.
    gone = tmp_path / "gone"
    frames = yaw_clip.frames[:5].copy()
    frames[1:] = 128
    yaw_clip.write(gone, frames)
    _one_line_error(["track", str(gone / "video.mp4"), "--out", out], capsys,
                    r"video\.mp4: every track lost at frame 1")
    assert not (tmp_path / "out").exists()  # nothing half-written
