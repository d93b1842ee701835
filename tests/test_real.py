"""Real people's footage (../shared/data/real/, py-feat's test data and a Pexels clip): the
68-point detector, tracking with re-detection, frames without a face, and the fit."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facejax.app.cli import main

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.heavy(2),
              pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real is not present")]


def _iod(uv):
    """Outer eye-corner distance (iBUG 36-45) per frame, px."""
    return np.linalg.norm(uv[..., 36, :] - uv[..., 45, :], axis=-1)


@pytest.fixture(scope="module")
def detector():
    from facejax.vision.landmarks68 import Detector68

    return Detector68()


def test_the_detector_finds_one_face_in_a_photograph(detector):
    import cv2

    img = cv2.imread(str(REAL / "single_face.jpg"))[:, :, ::-1]
    pts = detector.detect_landmarks(img)
    assert pts.shape == (68, 2) and np.all(np.isfinite(pts))
    assert 80 < _iod(pts) < 250  # a face about 215 px wide in a 572 px photograph


def test_the_largest_face_is_taken_among_several(detector):
    import cv2

    from facejax.vision.landmarks68 import to_gray8

    gray = to_gray8(cv2.imread(str(REAL / "multi_face.jpg"))[:, :, ::-1])
    boxes = detector.detect(gray)
    assert len(boxes) >= 3
    areas = [(b[2] - b[0]) * (b[3] - b[1]) for b in boxes]
    assert areas == sorted(areas, reverse=True)
    pts = detector.detect_landmarks(gray)
    x0, y0, x1, y1 = boxes[0]
    assert x0 - 20 < np.median(pts[:, 0]) < x1 + 20 and y0 - 20 < np.median(pts[:, 1]) < y1 + 20


def test_tracking_a_real_clip_jitters_less_than_the_detector(detector):
    """single_face.mp4 (a near still face): the fused tracker's frame-to-frame noise is below
    the detector run on every frame on its own; every frame has the face; poses are finite."""
    from facejax.face.build import face_mesh
    from facejax.vision.follow import follow_video
    from facejax.vision.points import default_landmark_vertices, nominal_camera
    from facejax.vision.video import read_video

    frames, fps = read_video(REAL / "single_face.mp4")
    face = face_mesh({"level": 0})
    h, w = frames.shape[1:3]
    tr = follow_video(frames, face, nominal_camera(w, h), default_landmark_vertices(face),
                      fps=fps, detector=detector)
    assert tr.info["frames_without_face"] == []
    assert np.all(np.isfinite(tr.head_pose)) and np.all(np.isfinite(tr.uv))
    alone = np.stack([detector.detect_landmarks(f) for f in frames])

    def jitter(uv):
        step = np.sqrt(np.mean(np.sum(np.diff(uv, axis=0) ** 2, -1), 1))
        return float(np.median(step / _iod(uv)[1:]))

    fused, raw = jitter(tr.uv[:, :68]), jitter(alone)
    assert fused < 0.8 * raw, (fused, raw)
    # and it does not drift away from the detector
    assert np.median(np.linalg.norm(tr.uv[:, :68] - alone, axis=-1)) < 0.05 * _iod(alone).mean()


def test_a_video_without_a_face_is_refused(tmp_path, capsys):
    assert main(["track", str(REAL / "no_face.mp4"), "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no face found in any of its frames" in err, err
    assert not (tmp_path / "t").exists()


@pytest.fixture(scope="module")
def face_noface(tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "track"
    r = subprocess.run([sys.executable, "-m", "facejax.app.cli", "track",
                        str(REAL / "face_noface.mov"), "--out", str(out)],
                       capture_output=True, text=True, env=dict(os.environ))
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_frames_without_a_face_are_listed_and_have_no_rows(face_noface):
    meta = json.loads((face_noface / "features.json").read_text())
    missing = meta["frames_without_face"]
    assert meta["init"]["method"] == "detector" and meta["frames"] == 169
    assert missing == list(range(72, 169))  # the face leaves at frame 72, a title follows
    text = (face_noface / "features.csv").read_text()
    assert "nan" not in text
    frames = {int(line.split(",")[0]) for line in text.splitlines()[1:]}
    assert frames == set(range(72))


def test_the_face_part_of_a_clip_is_fitted(face_noface, tmp_path):
    from facejax.fit.io import read_features

    feats = read_features(face_noface)
    assert list(feats.frame_index) == list(range(72)) and feats.frames_skipped == tuple(
        range(72, 169))
    out = tmp_path / "fit"
    r = subprocess.run([sys.executable, "-m", "facejax.app.cli", "fit", str(face_noface),
                        "--max-frames", "3", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 3 and s["neutral"] is not None and s["neutral"]["frames"]
    assert s["mean_residual_px"] < 5.0
    rows = (out / "landmarks2d_model.csv").read_text().splitlines()
    assert rows[0] == "frame,landmark,u,v" and len(rows) - 1 == 3 * s["points"]
    assert (out / "overlay.mp4").stat().st_size > 10_000


def test_imported_tracks_with_missing_frames_write_no_nan_rows(tmp_path):
    """Another tool's 68-point tracks that lack some frames: those frames are listed as
    without face in features.json and have no rows (they used to be NaN rows that `facejax fit`
    then refused)."""
    from facejax.fit.io import read_features
    from facejax.vision.video import read_video

    frames, _ = read_video(REAL / "single_face.mp4")
    from facejax.vision.landmarks68 import Detector68

    det = Detector68()
    with open(tmp_path / "tracks.csv", "w") as fh:
        fh.write("frame,landmark,u,v\n")
        for k in range(0, 12):
            if k in (4, 5, 9):
                continue
            pts = det.detect_landmarks(frames[k])
            fh.writelines(f"{k},{i},{pts[i, 0]:.2f},{pts[i, 1]:.2f}\n" for i in range(68))
    out = tmp_path / "track"
    assert main(["track", str(REAL / "single_face.mp4"), "--import-tracks",
                 str(tmp_path / "tracks.csv"), "--out", str(out)]) == 0
    meta = json.loads((out / "features.json").read_text())
    assert set(meta["frames_without_face"]) >= {4, 5, 9} and 11 not in meta["frames_without_face"]
    assert "nan" not in (out / "features.csv").read_text()
    feats = read_features(out)
    assert 4 not in feats.frame_index and 11 in feats.frame_index


@pytest.mark.slow
def test_a_real_clip_is_fitted_end_to_end(tmp_path):
    """facejax fit on a real person's video: tracked, the neutral found, every frame fitted
    with a small residual (minutes)."""
    out = tmp_path / "fit"
    r = subprocess.run([sys.executable, "-m", "facejax.app.cli", "fit",
                        str(REAL / "single_face.mp4"), "--out", str(out)], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 72 and s["mean_residual_px"] < 3.0
    assert len(s["frames_not_converged"]) <= 0.2 * s["frames"]
