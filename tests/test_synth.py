"""``facejax synth``: the clip folder, its ground truth, bad input, and tracking accuracy on it.

One simulation for the whole module:
``facejax synth configs/timelines/smile_to_surprise.toml`` (generic face level 0, 2 s at 30
fps, 512x512, --lossless) runs once through the command; the rollout it made is kept (a spy on
``simulate_clip``) and rendered again for the noisy and the ±15°
turning variants with the same library code the command uses (``write_clip_folder``).

Accuracy (issue 4): tracked points vs the projected truth over the points the renderer sees
with tracking confidence >= 0.5 ("confident", as tests/test_track.py measures), tracked on the
lossless video.mkv with the tracker given the clip's neutral shape (the rest state under gravity,
which sags up to 0.5 mm from the generic rest mesh; ``facejax track`` reads it from the clip's
``face_neutral.ply``). Every visible point, the mp4 video and the ``facejax track`` command are
measured and printed too (``pytest -s``), with looser bounds.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from facejax import synth as SY
from facejax.app.commands import synth as S
from facejax.app.outputs import MARKER
from facejax.errors import FacejaxError
from facejax.face.controls import CONTROL_NAMES

pytestmark = pytest.mark.heavy(3)

ROOT = Path(__file__).resolve().parents[1]
TIMELINE = ROOT / "configs" / "timelines" / "smile_to_surprise.toml"
SIZE = 512
LEVEL = 0
FPS = 30.0
NOISE = 5.0 / 255.0
TURN_DEG = 15.0
# Targets (issue 4): pixels, degrees.
MEAN_PX, P95_PX, NOISY_MEAN_PX, POSE_DEG = 0.5, 1.5, 1.0, 2.0
CONFIDENT = 0.5

NAMES = ["camera.json", "clip.json", "config.json", "contact_sheet.png", "face_neutral.ply",
         "summary.json", "truth", "video.mkv", "video.mp4"]
TRUTH = ["activations.csv", "head_pose.csv", "landmarks2d.csv", "landmarks3d.csv",
         "muscle_activation.csv"]


def _main(argv, capsys):
    from facejax.app.cli import main

    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@dataclasses.dataclass
class Synth:
    root: Path
    built: object
    clip: object
    folders: dict


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from facejax.app.cli import main

    root = tmp_path_factory.mktemp("synth")
    kept = {}
    real_build, real_clip = S.build, S.simulate_clip

    def spy_build(*a, **kw):
        kept["built"] = real_build(*a, **kw)
        return kept["built"]

    def spy_clip(*a, **kw):
        kept["clip"] = real_clip(*a, **kw)
        return kept["clip"]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(S, "build", spy_build)
        mp.setattr(S, "simulate_clip", spy_clip)
        rc = main(["synth", str(TIMELINE), "--out", str(root / "base"), "--level", str(LEVEL),
                   "--size", str(SIZE), str(SIZE), "--lossless"])
    assert rc == 0
    b, clip = kept["built"], kept["clip"]
    n = len(clip.times)
    folders = {"base": root / "base"}
    S.write_clip_folder(root / "noisy", b, clip, {"level": LEVEL}, FPS, (SIZE, SIZE),
                        np.zeros((n, 6)), noise=NOISE, seed=3, lossless=True)
    folders["noisy"] = root / "noisy"
    S.write_clip_folder(root / "turn", b, clip, {"level": LEVEL}, FPS, (SIZE, SIZE),
                        SY.head_motion("turn", TURN_DEG, clip.times, duration=2.0), lossless=True)
    folders["turn"] = root / "turn"
    return Synth(root, b, clip, folders)


def _csv(path):
    lines = Path(path).read_text().splitlines()
    return lines[0].split(","), np.array([[float(c) for c in ln.split(",")] for ln in lines[1:]])


def _truth(folder):
    """(uv (T, n, 2), poses (T, 6), camera) of a clip folder."""
    from facejax.vision import tracks_io as io

    uv = io.read_tracks(folder / "truth" / "landmarks2d.csv").uv
    return uv, io.read_head_pose_csv(folder / "truth" / "head_pose.csv"), \
        io.read_camera_json(folder / "camera.json")


# ----------------------------------------------------------------------------- the folder


def test_folder_is_complete(synth):
    from facejax.vision import points as P
    from facejax.vision import tracks_io as io
    from facejax.vision.video import read_video

    base, clip, face = synth.folders["base"], synth.clip, synth.built.face
    n = len(clip.times)
    assert n == 61 and clip.times[-1] == pytest.approx(2.0)
    assert sorted(p.name for p in base.iterdir() if p.name != MARKER) == NAMES
    assert sorted(p.name for p in (base / "truth").iterdir()) == TRUTH
    cfg = json.loads((base / "config.json").read_text())
    assert cfg["command"] == "synth" and cfg["face"] == {"level": LEVEL}
    assert cfg["fps"] == FPS and cfg["size"] == [SIZE, SIZE] and cfg["lossless"]
    summary = json.loads((base / "summary.json").read_text())
    assert summary["frames"] == n and summary["head_motion"]["max_rotation_deg"] == 0.0
    assert summary["displacement_mm"]["max"] > 5.0  # the face moves: smile, then surprise
    meta = io.read_clip_json(base / "clip.json")
    lv = P.default_landmark_vertices(face)
    np.testing.assert_array_equal(meta.landmark_vertices, lv)
    assert (meta.width, meta.height, meta.fps, meta.frames) == (SIZE, SIZE, FPS, n)
    assert meta.face == {"level": LEVEL}
    cam = io.read_camera_json(base / "camera.json")
    assert (cam.width, cam.height) == (SIZE, SIZE)
    # activations.csv: simulate's format, the timeline's controls.
    header, act = _csv(base / "truth" / "activations.csv")
    assert header == ["frame", "time", *CONTROL_NAMES]
    assert act.shape == (n, 2 + len(CONTROL_NAMES))
    np.testing.assert_allclose(act[:, 1], clip.times, atol=1e-6)
    col = {k: 2 + i for i, k in enumerate(CONTROL_NAMES)}
    k_smile, k_surprise = int(0.7 * FPS), n - 1
    assert act[0, 2:].max() == 0.0
    smile, surprise = act[k_smile], act[k_surprise]
    assert smile[col["zygomaticus_major_l"]] > 0.5 > smile[col["frontalis_medialis_l"]]
    assert surprise[col["frontalis_medialis_l"]] > 0.5 and surprise[col["jaw_open"]] > 0.1
    assert surprise[col["zygomaticus_major_l"]] == 0
    # landmarks3d.csv: every point of every frame, face frame; ids 0-67 the iBUG-68 vertices.
    header, l3 = _csv(base / "truth" / "landmarks3d.csv")
    assert header == ["frame", "landmark", "x", "y", "z"]
    assert l3.shape == (n * len(lv), 5)
    xyz = l3[:, 2:].reshape(n, len(lv), 3)
    np.testing.assert_allclose(xyz, clip.skin[:, lv], atol=1e-8)
    np.testing.assert_allclose(xyz[:, :68], clip.skin[:, face.ibug68], atol=1e-8)
    header, hp = _csv(base / "truth" / "head_pose.csv")
    assert header == ["frame", "rx", "ry", "rz", "tx", "ty", "tz"]
    assert hp.shape == (n, 7) and np.all(hp[:, 1:] == 0)
    # Both videos have every frame; the mkv is exact (frame 0 rendered again).
    mp4, fps = read_video(base / "video.mp4")
    mkv, _ = read_video(base / "video.mkv")
    assert mp4.shape == mkv.shape == (n, SIZE, SIZE, 3) and fps == pytest.approx(FPS)
    from facejax.render.scene import FaceRenderer

    f0 = SY.render_frames(FaceRenderer(face, SIZE, SIZE), clip.controls[:1], clip.skin[:1],
                         np.zeros((1, 6)))[0]
    np.testing.assert_array_equal(mkv[0], f0)
    assert np.abs(mp4[0].astype(int) - f0).mean() < 5.0  # lossy (and its YUV round trip)


def test_landmarks2d_is_the_projection_of_landmarks3d(synth):
    from facejax.render.camera import posed_camera, project

    turn = synth.folders["turn"]
    uv, poses, cam = _truth(turn)
    _, l3 = _csv(turn / "truth" / "landmarks3d.csv")
    n = len(poses)
    xyz = l3[:, 2:].reshape(n, -1, 3)
    proj = np.stack([np.asarray(project(posed_camera(cam, p[:3], p[3:]), x))
                     for x, p in zip(xyz, poses, strict=True)])
    np.testing.assert_allclose(uv, proj, atol=2e-4)
    # ±15° yaw, one cycle over the clip, starting at the identity.
    np.testing.assert_allclose(np.degrees(np.abs(poses[:, 1]).max()), TURN_DEG, atol=0.1)
    assert np.all(poses[0] == 0) and np.all(poses[:, [0, 2, 3, 4, 5]] == 0)
    meta = json.loads((turn / "clip.json").read_text())
    assert meta["head_pose0"] == [0.0] * 6
    # The points lie on the face in the image, which turns: u moves with the yaw.
    assert 0 < uv[..., 0].min() and uv[..., 0].max() < SIZE
    assert 0 < uv[..., 1].min() and uv[..., 1].max() < SIZE
    k = int(np.argmax(poses[:, 1]))
    assert abs(uv[k, 30, 0] - uv[0, 30, 0]) > 20  # the nose tip (iBUG 30) swings sideways


def test_contact_sheet_and_noise(synth):
    import cv2

    from facejax.vision.video import read_video

    sheet = cv2.imread(str(synth.folders["base"] / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[0] > 500 and sheet.shape[1] > 1000
    clean, _ = read_video(synth.folders["base"] / "video.mkv")
    noisy, _ = read_video(synth.folders["noisy"] / "video.mkv")
    d = noisy[0].astype(float) - clean[0]
    assert d.std() == pytest.approx(255 * NOISE, rel=0.1)  # ~5 grey levels (less where clipped)
    assert abs(d.mean()) < 0.2


def test_head_motions_are_smooth_and_bounded():
    t = np.arange(61) / 30.0
    for kind in SY.HEAD_MOTIONS:
        p = SY.head_motion(kind, 15.0, t, seed=1, duration=2.0)
        assert p.shape == (61, 6) and np.all(p[0] == 0)
        assert np.degrees(np.abs(p[:, :3]).max()) <= 15.0 + 1e-9
        assert np.abs(np.diff(p[:, :3], axis=0)).max() < np.radians(3.5)  # per frame
    r1, r2 = (SY.head_motion("random", 15.0, t, seed=s) for s in (1, 2))
    assert not np.allclose(r1, r2) and np.abs(r1[:, 3:]).max() <= 0.004
    np.testing.assert_array_equal(r1, SY.head_motion("random", 15.0, t, seed=1))
    assert np.abs(SY.head_motion("nod", 10, t)[:, 0]).max() == pytest.approx(np.radians(10), 1e-3)


def test_lights():
    from facejax.render.raster import Light

    assert SY.make_light() == Light()
    front = SY.make_light("frontal", azimuth=0.0, elevation=0.0)
    np.testing.assert_allclose(front.direction, (0, 0, -1), atol=1e-12)
    right = SY.make_light("right")
    assert right.direction[0] > 0.5 and right.direction[1] < 0  # image right, above
    assert SY.make_light("flat").intensity == 0.0
    # Azimuth only keeps the default light's elevation.
    d = np.asarray(SY.make_light(azimuth=30.0).direction)
    d0 = np.asarray(Light().direction, float)
    assert d[1] / np.linalg.norm(d) == pytest.approx(d0[1] / np.linalg.norm(d0))


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("extra, match", [
    (["--noise", "-0.1"], r"--noise must be a standard deviation in \[0, 0\.5\]"),
    (["--noise", "0.7"], r"--noise must be a standard deviation in \[0, 0\.5\]"),
    (["--size", "32", "512"], r"--size must be two integers W H in 64-4096 pixels, got 32 512"),
    (["--head-amplitude", "90"], r"--head-amplitude must be in 0-60 degrees, got 90"),
    (["--fps", "0"], r"--fps must be in \(0, 1000\] frames per second, got 0"),
    (["--duration", "-1"], r"--duration must be a positive number of seconds"),
    (["--duration", "0.001"], r"--duration 0\.001 s at 30 fps gives no frame"),
    (["--light", "flat", "--light-azimuth", "10"], r"--light flat has no key light"),
    (["--light-elevation", "120"], r"--light-elevation must be in -90\.\.90 degrees, got 120"),
    (["--seed", "-3"], r"--seed must be a non-negative integer, got -3"),
    (["--level", "9"], r"--level must be in"),
    (["--level", "0", "--mesh", "x.obj", "--landmarks", "y.json"], r"--level selects the "),
])
def test_bad_options(tmp_path, capsys, extra, match):
    out = tmp_path / "out"
    _one_line_error(["synth", str(TIMELINE), "--out", str(out), *extra], capsys, match)
    assert not out.exists()
    assert not list(tmp_path.iterdir())  # nothing half-written beside --out either


def test_bad_timelines_and_out(tmp_path, capsys):
    out = tmp_path / "out"
    _one_line_error(["synth", str(tmp_path / "nope.toml"), "--out", str(out)], capsys,
                    r"nope\.toml: no such timeline file \(expected a TOML timeline")
    _one_line_error(["synth", str(tmp_path), "--out", str(out)], capsys,
                    r"is a directory, expected a TOML timeline file")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[keyframe]\ntime = 0\n")
    _one_line_error(["synth", str(bad), "--out", str(out)], capsys, r"bad\.toml: invalid TOML")
    bad.write_text('fps = 30\n[[keyframe]]\ntime = 0.0\nexpression = "glee"\n')
    _one_line_error(["synth", str(bad), "--out", str(out)], capsys, r"bad\.toml:keyframe\[0\]")
    bad.write_text("speed = 3\n")
    _one_line_error(["synth", str(bad), "--out", str(out)], capsys,
                    r"bad\.toml:speed: unknown key")
    assert not out.exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    _one_line_error(["synth", str(TIMELINE), "--out", str(other)], capsys,
                    r"not a facejax results folder")
    assert sorted(p.name for p in other.iterdir()) == ["keep.txt"]
    with pytest.raises(SystemExit) as exc:  # argparse: usage and a one-line error, exit 2
        _main(["synth", str(TIMELINE), "--head-motion", "spin"], capsys)
    assert exc.value.code == 2 and "invalid choice: 'spin'" in capsys.readouterr().err


def test_failure_while_writing_leaves_no_folder(tmp_path, capsys, monkeypatch, synth):
    """A failure after the rollout (here: in the middle of writing) leaves neither --out nor a
    temporary folder behind; an earlier results folder at --out survives untouched."""
    monkeypatch.setattr(S, "build", lambda spec: synth.built)
    monkeypatch.setattr(S, "simulate_clip", lambda *a, **kw: synth.clip)

    def broken(folder, *a, **kw):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "video.mp4").write_bytes(b"partial")
        raise FacejaxError("disk full (simulated)")

    monkeypatch.setattr(S, "write_clip_folder", broken)
    out = tmp_path / "out"
    _one_line_error(["synth", str(TIMELINE), "--out", str(out)], capsys, r"disk full")
    assert not list(tmp_path.iterdir())
    out.mkdir()
    (out / "config.json").write_text('{"command": "synth"}')
    _one_line_error(["synth", str(TIMELINE), "--out", str(out)], capsys, r"disk full")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (out / "config.json").read_text() == '{"command": "synth"}'


def _one_line_error(argv, capsys, match):
    import re

    rc, _, err = _main(argv, capsys)
    assert rc == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("facejax synth: error: "), err
    assert re.search(match, lines[-1]), lines[-1]


# ----------------------------------------------------------------------------- tracking


def _track(synth, name, video="video.mkv", frame0_shape=True, shape_prior=True):
    """Track a clip folder's video with the clip's camera and points (and the face model's
    shape space, as ``facejax track`` does by default); returns the figures."""
    from facejax.face.reduced import load_or_build_basis
    from facejax.vision import headpose as hp
    from facejax.vision import init as VI
    from facejax.vision import points as P
    from facejax.vision import track as T
    from facejax.vision import tracks_io as io
    from facejax.vision.metrics import tracking_error
    from facejax.vision.shape import shape_model
    from facejax.vision.video import read_video

    folder = synth.folders[name]
    face = synth.built.face
    if frame0_shape:  # the model as the clip starts: the neutral state under gravity
        face = dataclasses.replace(face, vertices=np.asarray(synth.clip.skin[0]))
    uv, poses, cam = _truth(folder)
    lv = io.read_clip_json(folder / "clip.json").landmark_vertices
    frames, fps = read_video(folder / video)
    ps = VI.init_from_camera(frames[0], face, cam, lv, poses[0])
    geo = P.face_geometry(face, ps.ids, ps.vertices, cam)
    if shape_prior:
        model = synth.built.model
        shape = shape_model(synth.built.face.faces, model, load_or_build_basis(model), geo.points)
        geo = dataclasses.replace(geo, shape=shape)
    tr = T.track_frames(frames, ps, geo, None, fps)
    vis = SY.visibility(cam, synth.built.face, synth.clip.skin, lv, poses)
    good = vis & (tr.confidence >= CONFIDENT)
    ibug = vis & (np.asarray(ps.ids) < 68)[None, :]
    fig = {"confident": tracking_error(tr.uv, uv, good),
           "visible": tracking_error(tr.uv, uv, vis),
           "landmarks": tracking_error(tr.uv, uv, ibug),
           "confident_share": float(good.sum() / vis.sum()),
           "pose_deg": float(np.nanmax(hp.rotation_error_deg(tr.head_pose[:, :3], poses[:, :3]))),
           "track_fps": tr.info["track_fps"]}
    print(f"\n{name} {video} frame0_shape={frame0_shape} shape_prior={shape_prior}: "
          + "; ".join(f"{k} mean {v['mean']:.3f} p95 {v['p95']:.3f} px (n={v['count']})"
                      for k, v in fig.items() if isinstance(v, dict))
          + f"; confident {fig['confident_share']:.0%} of visible; pose max "
            f"{fig['pose_deg']:.2f} deg; {fig['track_fps']:.0f} frames/s")
    return fig, tr, vis


def test_tracked_landmarks_vs_truth(synth):
    """Issue 4: the 2 s smile → surprise clip at 512x512, mean <= 0.5 px, p95 <= 1.5 px over
    every point the renderer sees (the 68 landmarks on their own too), whatever its confidence:
    the jaw contour, mouth corners and inner lips, where template matches fail, are predicted
    by the face model's shape space fitted to the tracked points."""
    fig, tr, vis = _track(synth, "base")
    for group in ("visible", "landmarks", "confident"):  # measured 0.26/0.81, 0.41/1.20, 0.17/0.59
        assert fig[group]["mean"] <= MEAN_PX and fig[group]["p95"] <= P95_PX, group
    assert fig["confident_share"] > 0.7
    # Through MPEG-4 compression (lossy: 20 % slack; measured 0.40 / 1.30 px over every
    # visible point, 0.54 / 1.63 px over the landmarks).
    mp4, _, _ = _track(synth, "base", "video.mp4")
    for group in ("visible", "landmarks"):
        assert mp4[group]["mean"] <= 1.2 * MEAN_PX and mp4[group]["p95"] <= 1.2 * P95_PX, group
    # Without the shape prior (neighbours and the rigid face predict failed points): the
    # confident points still meet the targets; the jaw contour and lips do not (measured
    # 0.41 / 2.10 px over every visible point, 0.81 / 4.1 px over the landmarks).
    rigid, _, _ = _track(synth, "base", shape_prior=False)
    assert rigid["confident"]["mean"] <= MEAN_PX and rigid["confident"]["p95"] <= P95_PX
    assert rigid["visible"]["p95"] <= 3 * P95_PX


def test_tracked_landmarks_with_image_noise(synth):
    """Issue 4: with image noise sigma = 5/255, mean <= 1 px."""
    fig, _, _ = _track(synth, "noisy")
    assert fig["confident"]["mean"] <= NOISY_MEAN_PX
    assert fig["visible"]["mean"] <= NOISY_MEAN_PX
    assert fig["landmarks"]["mean"] <= NOISY_MEAN_PX


def test_head_pose_on_a_turning_clip(synth):
    """Issue 4: head pose within 2° on a clip with ±15° head rotation (and the expression)."""
    fig, _, _ = _track(synth, "turn")
    assert fig["pose_deg"] <= POSE_DEG
    assert fig["confident"]["mean"] <= 2 * MEAN_PX


def test_facejax_track_on_the_synth_folder(synth, tmp_path, capsys):
    """The command on the turning clip's compressed video.mp4, starting from the clip's
    face_neutral.ply (without it the points start ~0.6 px off: 0.81 px mean measured)."""
    from facejax.vision import headpose as hp
    from facejax.vision import tracks_io as io

    folder = synth.folders["turn"]
    out = tmp_path / "track"
    rc, stdout, err = _main(["track", str(folder / "video.mp4"), "--out", str(out)], capsys)
    assert rc == 0, err
    meta = json.loads((out / "features.json").read_text())
    assert meta["init"]["method"] == "camera+model" and meta["camera_source"] == "camera.json"
    uv, poses, cam = _truth(folder)
    feats = io.read_tracks(out / "features.csv")
    lv = io.read_clip_json(folder / "clip.json").landmark_vertices
    vis = SY.visibility(cam, synth.built.face, synth.clip.skin, lv, poses)
    e = np.linalg.norm(feats.uv - uv, axis=2)
    good = vis & (feats.confidence >= CONFIDENT)
    pose = hp.rotation_error_deg(io.read_head_pose_csv(out / "head_pose.csv")[:, :3],
                                 poses[:, :3])
    print(f"\nfacejax track turn/video.mp4: confident mean {e[good].mean():.3f} p95 "
          f"{np.percentile(e[good], 95):.3f} px; visible mean {e[vis].mean():.3f} p95 "
          f"{np.percentile(e[vis], 95):.3f} px; pose max {np.nanmax(pose):.2f} deg")
    # measured 0.426 / 1.11 px and 1.74 deg: the targets, with 10 % slack on the
    # pixel figures for the compressed video
    assert e[good].mean() <= 1.1 * MEAN_PX and np.percentile(e[good], 95) <= 1.1 * P95_PX
    assert np.nanmax(pose) <= POSE_DEG
