"""Face detection with OpenCV's bundled Haar cascades (host, OpenCV; never traced).

:func:`detect_faces` runs a frontal-face cascade and returns every box with the cascade's
final-stage certainty; :func:`detect_face` keeps the most confident one (ties: the larger), and
:func:`require_face` turns "no face" into a one-line :class:`~facejax.errors.FacejaxError`.
Boxes are in pixels of the image given, ``(x, y)`` the top-left corner.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import cv2
import numpy as np

from facejax.errors import FacejaxError

DEFAULT_CASCADE = "haarcascade_frontalface_default.xml"
# Tried in order when the default finds nothing (alt2 is stricter on false positives and finds
# some faces the default misses at other scales).
FALLBACK_CASCADES = ("haarcascade_frontalface_alt2.xml",)
SCALE_FACTOR = 1.1
MIN_NEIGHBORS = 5
MIN_SIZE_FRACTION = 0.08  # smallest face searched for, as a fraction of the image's short side


@dataclasses.dataclass(frozen=True)
class FaceBox:
    """A detected face: ``x, y`` top-left corner, ``width, height`` in pixels, and ``score``
    (the cascade's final-stage certainty; larger is more confident, not a probability)."""

    x: int
    y: int
    width: int
    height: int
    score: float
    cascade: str = DEFAULT_CASCADE

    @property
    def center(self) -> tuple[float, float]:
        """Box centre ``(u, v)`` in the pixel-centre convention of :mod:`facejax.render.camera`."""
        return self.x + (self.width - 1) / 2.0, self.y + (self.height - 1) / 2.0

    @property
    def area(self) -> int:
        return int(self.width * self.height)

    def as_rect(self) -> tuple[int, int, int, int]:
        """``(x, y, w, h)`` as OpenCV takes it."""
        return int(self.x), int(self.y), int(self.width), int(self.height)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@functools.cache
def _cascade(name: str) -> cv2.CascadeClassifier:
    path = name if os.path.isabs(name) else os.path.join(cv2.data.haarcascades, name)
    if not os.path.isfile(path):
        raise FacejaxError(f"Haar cascade {path} does not exist (OpenCV data files missing?)")
    c = cv2.CascadeClassifier(path)
    if c.empty():
        raise FacejaxError(f"Haar cascade {path} could not be loaded")
    return c


def _gray(image) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise FacejaxError(f"face detection needs a uint8 image, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.ndim == 2:
        return img
    raise FacejaxError(f"face detection needs an (H, W) or (H, W, 3) image, got {img.shape}")


def detect_faces(
    image,
    cascade: str = DEFAULT_CASCADE,
    scale_factor: float = SCALE_FACTOR,
    min_neighbors: int = MIN_NEIGHBORS,
    min_size: int | None = None,
) -> list[FaceBox]:
    """Every face the cascade finds in ``image`` (RGB (H, W, 3) or gray (H, W) uint8).

    Returns boxes sorted by decreasing score (then area). The image is histogram-equalised first
    (as the cascades were trained). ``min_size`` is the smallest face side searched, pixels
    (default :data:`MIN_SIZE_FRACTION` of the short side).
    """
    g = cv2.equalizeHist(_gray(image))
    if min_size is None:
        min_size = max(20, int(MIN_SIZE_FRACTION * min(g.shape)))
    boxes, _, weights = _cascade(cascade).detectMultiScale3(
        g, scaleFactor=scale_factor, minNeighbors=min_neighbors,
        minSize=(int(min_size), int(min_size)), outputRejectLevels=True)
    out = [FaceBox(int(x), int(y), int(w), int(h), float(s), cascade)
           for (x, y, w, h), s in zip(np.reshape(boxes, (-1, 4)), np.ravel(weights), strict=True)]
    return sorted(out, key=lambda b: (-b.score, -b.area))


def detect_face(image, cascades=(DEFAULT_CASCADE, *FALLBACK_CASCADES), **kwargs) -> FaceBox | None:
    """The most confident face in ``image`` (ties: the larger), or None.

    ``cascades`` are tried in order until one finds a face; ``kwargs`` go to :func:`detect_faces`.
    """
    for name in cascades:
        found = detect_faces(image, cascade=name, **kwargs)
        if found:
            return found[0]
    return None


def require_face(image, where: str, **kwargs) -> FaceBox:
    """:func:`detect_face`, raising ``FacejaxError("{where}: no face found ...")`` when none."""
    box = detect_face(image, **kwargs)
    if box is None:
        h, w = np.asarray(image).shape[:2]
        raise FacejaxError(
            f"{where}: no face found in the first frame ({w}x{h}) by OpenCV's frontal-face Haar "
            "cascades; give --camera, --landmarks or --import-tracks instead")
    return box
