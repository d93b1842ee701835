"""Video files in and out (OpenCV): RGB uint8 frames on our side, BGR inside OpenCV.

``write_video`` encodes MP4 ('mp4v') and is atomic: the file appears complete or not at all.
``read_video`` / ``iter_video`` decode any format OpenCV's backends read.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from facejax.atomic import atomic_path
from facejax.errors import FacejaxError

# FFmpeg's own messages ("moov atom not found") would precede our one-line error: quiet unless
# the user asks for them. Read when the first capture opens.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


def _check_frame(frame, index: int, shape: tuple[int, ...] | None, path) -> np.ndarray:
    f = np.asarray(frame)
    if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3:
        raise FacejaxError(
            f"{path}: frame {index} must be uint8 RGB (H, W, 3), got {f.dtype} {f.shape}"
        )
    if shape is not None and f.shape != shape:
        raise FacejaxError(f"{path}: frame {index} has shape {f.shape}, the first had {shape}")
    return f


def write_video(
    path: str | os.PathLike,
    frames: Iterable[np.ndarray] | np.ndarray,
    fps: float,
    fourcc: str = "mp4v",
) -> Path:
    """Encode RGB uint8 frames ((T, H, W, 3) array or an iterable of (H, W, 3)) to ``path``.

    Frames are streamed, so an iterator of rendered frames never has to fit in memory. The
    file is written beside ``path`` under a temporary name and renamed on success. MPEG-4
    stores even sizes only: odd-sized frames get one replicated row and/or column at the
    bottom/right (OpenCV would silently crop them instead).

    Returns:
      The path written.
    Raises:
      FacejaxError: bad fps, no frames, frames of the wrong type or changing size, or an
        encoder OpenCV cannot open for this path and codec.
    """
    path = Path(path)
    if not (np.isfinite(fps) and fps > 0):
        raise FacejaxError(f"{path}: fps must be a positive number, got {fps}")
    if len(fourcc) != 4:
        raise FacejaxError(f"{path}: fourcc must be 4 characters, got {fourcc!r}")
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise FacejaxError(f"{path}: no frames to write") from None
    first = _check_frame(first, 0, None, path)
    h, w = first.shape[:2]
    ph, pw = h % 2, w % 2

    def bgr(f):
        if ph or pw:
            f = np.pad(f, ((0, ph), (0, pw), (0, 0)), mode="edge")
        return np.ascontiguousarray(f[:, :, ::-1])

    with atomic_path(path) as tmp:
        writer = cv2.VideoWriter(
            str(tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps), (w + pw, h + ph)
        )
        if not writer.isOpened():
            raise FacejaxError(
                f"{path}: OpenCV cannot open a {fourcc!r} video writer for {w}x{h} frames"
            )
        try:
            writer.write(bgr(first))
            for i, frame in enumerate(it, start=1):
                f = _check_frame(frame, i, first.shape, path)
                writer.write(bgr(f))
        finally:
            writer.release()
        if not tmp.exists() or tmp.stat().st_size == 0:
            raise FacejaxError(f"{path}: OpenCV wrote no data (codec {fourcc!r} unavailable?)")
    return path


def _open(path: str | os.PathLike) -> cv2.VideoCapture:
    path = Path(path)
    if not path.exists():
        raise FacejaxError(f"{path}: no such video file")
    if path.is_dir():
        raise FacejaxError(f"{path}: is a directory, expected a video file")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise FacejaxError(f"{path}: cannot open as a video (unreadable or corrupt file)")
    return cap


def probe_video(path: str | os.PathLike) -> tuple[int, int, float, int | None]:
    """``(width, height, fps, frames)`` of a video, checked by decoding its first frame (fps 0.0
    and frames None when the container does not say); a one-line error for a file that is
    missing, unreadable or has no decodable frame."""
    cap = _open(path)
    try:
        ok, bgr = cap.read()
        if not ok:
            raise FacejaxError(f"{path}: video has no decodable frames (corrupt or empty file)")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        return (int(bgr.shape[1]), int(bgr.shape[0]), float(cap.get(cv2.CAP_PROP_FPS) or 0.0),
                n if n > 0 else None)
    finally:
        cap.release()


def video_fps(path: str | os.PathLike) -> float:
    """Frames per second stored in the file's header (0.0 if the container does not say)."""
    cap = _open(path)
    try:
        return float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    finally:
        cap.release()


def iter_video(path: str | os.PathLike) -> Iterator[np.ndarray]:
    """Yield the frames of a video one at a time as (H, W, 3) uint8 RGB.

    Raises FacejaxError at the first ``next`` for a missing or unreadable file, or a file that
    decodes to zero frames.
    """
    cap = _open(path)
    try:
        n = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            n += 1
            yield np.ascontiguousarray(bgr[:, :, ::-1])
        if n == 0:
            raise FacejaxError(f"{path}: video has no decodable frames (corrupt or empty file)")
    finally:
        cap.release()


def read_video(path: str | os.PathLike) -> tuple[np.ndarray, float]:
    """Decode a whole video.

    Returns:
      frames: (T, H, W, 3) uint8 RGB.
      fps: frames per second from the header (0.0 if unknown).
    """
    fps = video_fps(path)
    frames = list(iter_video(path))
    return np.stack(frames), fps
