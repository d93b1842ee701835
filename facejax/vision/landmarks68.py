"""A real face detector and 68-point (iBUG 300-W) landmark predictor: dlib, models from PyPI.

``dlib-bin`` gives dlib's frontal-face HOG detector and shape predictor; the model files come
with ``face-recognition-models`` (located on disk, not imported: that package's ``__init__``
needs the removed ``pkg_resources``). Nothing is downloaded at run time.

    det = Detector68()                        # loads the models once (about a second)
    pts = det.detect_landmarks(frame)         # (68, 2) px of the largest face, or None
    follow = FaceFollower(det)                # a video: one face, re-found when lost
    for frame in frames: pts = follow(frame)

Detection runs on the frame shrunk to :data:`DETECT_WIDTH` px wide (HOG finds faces down to about
65 px in the image it searches, so 130 px in a 640 px frame), the box mapped back; the predictor
runs on the full frame, on a crop enlarged :data:`REFINE` times so that its whole-pixel points
come in sub-pixel steps. The 68-point model was trained on iBUG 300-W, whose licence excludes
commercial use: see the README.
"""

from __future__ import annotations

import importlib.util
import os

import cv2
import dlib
import numpy as np

from facejax.errors import FacejaxError

DETECT_WIDTH = 320  # px: the width detection searches
REFINE = 2  # the predictor's crop is enlarged this many times
REDETECT_EVERY = 30  # frames between full-frame searches while following a face
MODEL_FILE = "shape_predictor_68_face_landmarks.dat"


def model_path() -> str:
    """The 68-point model file of the installed ``face-recognition-models``."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise FacejaxError("the 68-point landmark model is not installed: "
                           "pip install face-recognition-models")
    path = os.path.join(list(spec.submodule_search_locations)[0], "models", MODEL_FILE)
    if not os.path.isfile(path):
        raise FacejaxError(f"{path}: the 68-point landmark model is missing (reinstall "
                           "face-recognition-models)")
    return path


def to_gray8(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey of an (H, W) or (H, W, 3) RGB uint8 image."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise FacejaxError(f"expected an (H, W) or (H, W, 3) uint8 image, got {img.dtype} "
                           f"{img.shape}")
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)


def _resize(img: np.ndarray, width: int, height: int | None = None) -> np.ndarray:
    h, w = img.shape[:2]
    size = (int(width), int(height or max(1, round(h * width / w))))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if size[0] < w else
                      cv2.INTER_LINEAR)


def _area(b) -> float:
    return (b[2] - b[0]) * (b[3] - b[1])


def _iou(a, b) -> float:
    x0, y0, x1, y1 = max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    return inter / max(_area(a) + _area(b) - inter, 1e-9)


class Detector68:
    """dlib's HOG face detector and 68-point shape predictor, loaded once."""

    def __init__(self):
        self._predictor = dlib.shape_predictor(model_path())
        self._detector = dlib.get_frontal_face_detector()

    def detect(self, gray: np.ndarray, width: int | None = DETECT_WIDTH,
               upsample: int = 0) -> list[tuple[float, float, float, float]]:
        """Face boxes ``(x0, y0, x1, y1)`` px of grey image ``gray``, largest first; the
        search runs on the image shrunk to ``width`` px wide (None: as it is), then, when that
        finds none, on the whole image (smaller faces: a group photograph)."""
        scale = 1.0
        small = gray
        if width is not None and gray.shape[1] > width:
            scale = gray.shape[1] / width
            small = _resize(gray, width)
        rects = self._detector(small, upsample)
        if not len(rects) and small is not gray:
            scale, rects = 1.0, self._detector(gray, upsample)
        boxes = [(r.left() * scale, r.top() * scale, r.right() * scale, r.bottom() * scale)
                 for r in rects]
        return sorted(boxes, key=_area, reverse=True)

    def landmarks(self, gray: np.ndarray, box) -> np.ndarray:
        """(68, 2) px: the iBUG-68 points of the face in ``box`` (x0, y0, x1, y1)."""
        x0, y0, x1, y1 = (float(v) for v in box)
        h, w = gray.shape
        m = 0.3 * max(x1 - x0, y1 - y0)
        cx0, cy0 = int(max(0, np.floor(x0 - m))), int(max(0, np.floor(y0 - m)))
        cx1, cy1 = int(min(w, np.ceil(x1 + m))), int(min(h, np.ceil(y1 + m)))
        if cx1 - cx0 < 2 or cy1 - cy0 < 2:
            raise FacejaxError(f"face box {box} lies outside the {w}x{h} image")
        k = REFINE
        crop = _resize(gray[cy0:cy1, cx0:cx1], k * (cx1 - cx0), k * (cy1 - cy0))

        def up(v, c):  # image px -> enlarged-crop px (pixel centres)
            return int(round((v - c + 0.5) * k - 0.5))

        rect = dlib.rectangle(up(x0, cx0), up(y0, cy0), up(x1, cx0), up(y1, cy0))
        pts = np.array([(p.x, p.y) for p in self._predictor(crop, rect).parts()], np.float64)
        return (pts + 0.5) / k - 0.5 + np.array([cx0, cy0], np.float64)

    def detect_landmarks(self, image: np.ndarray) -> np.ndarray | None:
        """(68, 2) px of the largest face in ``image`` (RGB or grey uint8), or None."""
        gray = to_gray8(image)
        boxes = self.detect(gray)
        return self.landmarks(gray, boxes[0]) if boxes else None


def first_face(frames, detector: Detector68 | None = None) -> int | None:
    """The index of the first of ``frames`` (RGB or grey uint8) with a face, or None."""
    detector = detector or Detector68()
    for k, frame in enumerate(frames):
        if detector.detect(to_gray8(frame)):
            return k
    return None


class FaceFollower:
    """One face through a video: each frame, the detector searches a window around the last
    box (the face shrunk to about 100 px); a full-frame search runs when that finds nothing and
    every :data:`REDETECT_EVERY` frames, and keeps the face that overlaps the last one most
    (else the largest). Returns the frame's (68, 2) px, or None when the face is not found."""

    def __init__(self, detector: Detector68 | None = None, redetect_every: int = REDETECT_EVERY,
                 margin: float = 0.4, window_face_px: int = 100):
        self.det = detector or Detector68()
        self.redetect_every, self.margin, self.window_face_px = (redetect_every, margin,
                                                                 window_face_px)
        self.box = None
        self.frame = 0

    def _window(self, gray):
        x0, y0, x1, y1 = self.box
        bw, bh = x1 - x0, y1 - y0
        h, w = gray.shape
        cx0, cy0 = int(max(0, x0 - self.margin * bw)), int(max(0, y0 - self.margin * bh))
        cx1, cy1 = int(min(w, x1 + self.margin * bw)), int(min(h, y1 + self.margin * bh))
        if cx1 - cx0 < 40 or cy1 - cy0 < 40:
            return None
        s = min(1.0, self.window_face_px / max(bw, 1.0))
        boxes = self.det.detect(gray[cy0:cy1, cx0:cx1],
                                width=max(1, int((cx1 - cx0) * s)) if s < 1 else None)
        if not boxes:
            return None
        b = boxes[0]
        return (cx0 + b[0], cy0 + b[1], cx0 + b[2], cy0 + b[3])

    def _full(self, gray):
        boxes = self.det.detect(gray)
        if not boxes:
            return None
        if self.box is not None:
            best = max(boxes, key=lambda b: _iou(b, self.box))
            if _iou(best, self.box) > 0.2:
                return best
        return boxes[0]

    def __call__(self, image: np.ndarray) -> np.ndarray | None:
        gray = to_gray8(image)
        box = None
        if self.box is not None and self.frame % self.redetect_every:
            box = self._window(gray)
        if box is None:
            box = self._full(gray)
        self.box = box
        self.frame += 1
        return None if box is None else self.det.landmarks(gray, box)
