"""Video I/O: MP4 round trip, atomic writes and the errors users meet."""

import numpy as np
import pytest

from facejax.errors import FacejaxError
from facejax.vision import video
from facejax.vision.video import iter_video, read_video, video_fps, write_video

ROUND_TRIP_MAE = 6.0  # mean |error| in 8-bit levels after lossy mp4v coding of smooth frames


def smooth_frames(t=12, h=48, w=64):
    """A moving colour gradient: the kind of content a lossy codec keeps well."""
    y, x = np.mgrid[0:h, 0:w]
    frames = []
    for k in range(t):
        r = 128 + 100 * np.sin(x / 9.0 + 0.3 * k)
        g = 128 + 100 * np.cos(y / 7.0)
        b = np.full_like(r, 60.0 + 5 * k)
        frames.append(np.stack([r, g, b], -1).astype(np.uint8))
    return np.stack(frames)


def test_round_trip(tmp_path):
    frames = smooth_frames()
    path = write_video(tmp_path / "out" / "clip.mp4", frames, fps=24)
    assert path.exists()
    assert [p.name for p in path.parent.iterdir()] == ["clip.mp4"]  # no temporaries left
    back, fps = read_video(path)
    assert back.shape == frames.shape and back.dtype == np.uint8
    assert fps == pytest.approx(24.0)
    assert np.abs(back.astype(float) - frames).mean() < ROUND_TRIP_MAE
    # channel order survives: red stays red
    assert abs(back[..., 0].mean() - frames[..., 0].mean()) < 3
    assert abs(back[..., 2].mean() - frames[..., 2].mean()) < 3
    assert video_fps(path) == pytest.approx(24.0)
    assert sum(1 for _ in iter_video(path)) == len(frames)


def test_iterator_input_and_odd_size(tmp_path):
    frames = smooth_frames(t=5, h=31, w=45)
    path = write_video(tmp_path / "odd.mp4", (f for f in frames), fps=10)
    back, _ = read_video(path)
    assert back.shape == (5, 32, 46, 3)  # padded to even by one replicated row and column
    assert np.abs(back[:, :31, :45].astype(float) - frames).mean() < ROUND_TRIP_MAE


def test_write_errors(tmp_path):
    frames = smooth_frames(t=3)
    with pytest.raises(FacejaxError, match="no frames to write"):
        write_video(tmp_path / "a.mp4", [], fps=10)
    with pytest.raises(FacejaxError, match="fps must be a positive number"):
        write_video(tmp_path / "a.mp4", frames, fps=0)
    with pytest.raises(FacejaxError, match="frame 0 must be uint8 RGB"):
        write_video(tmp_path / "a.mp4", frames.astype(np.float32), fps=10)
    with pytest.raises(FacejaxError, match="frame 1 has shape"):
        write_video(tmp_path / "a.mp4", [frames[0], frames[0, :10]], fps=10)
    with pytest.raises(FacejaxError, match="cannot open a 'mp4v' video writer"):
        write_video(tmp_path / "a.unknownext", frames, fps=10)
    assert not any(tmp_path.iterdir())  # failed writes leave nothing behind


def test_read_errors(tmp_path, monkeypatch):
    with pytest.raises(FacejaxError, match="no such video file"):
        read_video(tmp_path / "missing.mp4")
    with pytest.raises(FacejaxError, match="is a directory"):
        read_video(tmp_path)
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"this is not a video" * 50)
    with pytest.raises(FacejaxError, match="unreadable or corrupt"):
        read_video(bad)

    class NoFrames:  # a container that opens but decodes nothing
        def __init__(self, path):
            pass

        def isOpened(self):
            return True

        def read(self):
            return False, None

        def get(self, prop):
            return 25.0

        def release(self):
            pass

    good = write_video(tmp_path / "good.mp4", smooth_frames(t=2), fps=5)
    monkeypatch.setattr(video.cv2, "VideoCapture", NoFrames)
    with pytest.raises(FacejaxError, match="no decodable frames"):
        read_video(good)
