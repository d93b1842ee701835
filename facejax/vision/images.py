"""Image kernels of the tracker (host: numpy + OpenCV; never traced).

Gray conversion, the pre-smoothing and shading removal of every frame, image gradients, the
template sample grids and bilinear sampling at arbitrary points, shared by the templates, the
first-frame initialisation and the tracker.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from facejax.errors import FacejaxError

F32 = np.float32


def to_gray(frame) -> np.ndarray:
    """(H, W) uint8 gray of an RGB (H, W, 3) or gray uint8 frame."""
    f = np.asarray(frame)
    if f.ndim == 3 and f.shape[2] == 3:
        return cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)
    if f.ndim == 2:
        return f
    raise FacejaxError(f"frames must be (H, W, 3) RGB or (H, W) gray, got {f.shape}")


def smooth(gray: np.ndarray, sigma: float, shading: float = 0.0) -> np.ndarray:
    """``gray`` smoothed by a Gaussian of ``sigma`` px, less its blur at ``shading`` px
    (0: none), which removes the slow shading so that templates match the skin's texture."""
    g = gray.astype(F32)
    out = cv2.GaussianBlur(g, (0, 0), sigma) if sigma > 0 else g
    return out - cv2.GaussianBlur(g, (0, 0), shading) if shading > 0 else out


def gradients(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Ix, Iy)`` float32 derivatives of ``img`` (Scharr)."""
    # Scharr / 32 is the derivative per pixel.
    return (cv2.Scharr(img, cv2.CV_32F, 1, 0) / F32(32.0),
            cv2.Scharr(img, cv2.CV_32F, 0, 1) / F32(32.0))


@functools.cache
def grid(window: int, samples: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Flattened template offsets: ``samples`` per axis spread evenly over ``window`` pixels
    (every pixel when ``samples`` is None or equal to ``window``)."""
    r = window // 2
    d = np.linspace(-r, r, window if samples is None else samples)
    dx, dy = np.meshgrid(d, d)
    return dx.ravel(), dy.ravel()


def remap(img, x, y):
    """Bilinear samples of ``img`` at the pixels ``(x, y)`` (arrays of one shape); the border
    is replicated outside the image."""
    return cv2.remap(img, x.astype(F32), y.astype(F32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
