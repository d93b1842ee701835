"""The generic face's UV map and its procedural skin texture (deterministic, host side).

UVs are an orthographic frontal projection: ``u = 0.5 + x / (2 UV_HALF)``,
``v = 0.5 + (y - UV_Y0) / (2 UV_HALF)`` at template scale, so the texture's features (brows, lips,
lid creases, nostrils) are painted where the generic face's anatomy is, and roughly where any
face fitted to the template has them. ``v = 0`` is the image's bottom row (FaceMesh contract).

The skin carries fine multi-scale detail (pores, blotches, fine lines) so an optical-flow or
KLT tracker has texture to follow everywhere on the face.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.ndimage import gaussian_filter

from facejax.mesh import shape as S

UV_HALF = 0.115  # m of face per half texture width
UV_Y0 = -0.0  # face-frame y at the texture's centre row
TEXTURE_SIZE = 1024
TEXTURE_SEED = 20240611

SKIN = np.array([224.0, 172.0, 145.0])  # a light-medium skin tone, sRGB
LIP = np.array([178.0, 88.0, 88.0])
BROW = np.array([70.0, 50.0, 38.0])


def frontal_uv(vertices: np.ndarray) -> np.ndarray:
    """(n, 2) texture coordinates of (n, 3) template-scale face-frame points."""
    v = np.asarray(vertices, float)
    return np.clip(
        np.stack([0.5 + v[:, 0] / (2 * UV_HALF), 0.5 + (v[:, 1] - UV_Y0) / (2 * UV_HALF)], axis=1),
        0.0,
        1.0,
    )


def _pixel_xy(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Frontal (x, y) in metres at each texel centre; row 0 is the top (v = 1)."""
    c = (np.arange(n) + 0.5) / n
    x = (c - 0.5) * 2 * UV_HALF
    y = (0.5 - c) * 2 * UV_HALF + UV_Y0
    return np.meshgrid(x, y)


def _noise(rng: np.random.Generator, n: int, sigma_px: float) -> np.ndarray:
    z = gaussian_filter(rng.standard_normal((n, n)), sigma_px, mode="wrap")
    return z / (z.std() + 1e-12)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _lip_mask(x, y, px):
    """Soft mask of the red vermilion (between the vermilion borders, inside the corners)."""
    yu = S.vermilion_border(x, True)
    yl = S.vermilion_border(x, False)
    inside = _smoothstep(-px, px, yu - y) * _smoothstep(-px, px, y - yl)
    lat = _smoothstep(0.0, 0.003, S.X_CHEILION + 0.0005 - np.abs(x))
    return inside * lat


def _brow_strokes(rng, x, y, n):
    """Eyebrow hairs: short dark strokes along each brow arch, tilted outward and up."""
    img = np.zeros((n, n))
    px = 2 * UV_HALF / n
    for side in (-1.0, 1.0):
        xs = np.array([0.0125, 0.0220, 0.0315, 0.0415, 0.0500])
        ys = S.Y_EYE + np.array([0.0160, 0.0185, 0.0190, 0.0165, 0.0105])
        thick = np.array([0.0042, 0.0048, 0.0044, 0.0036, 0.0024])
        for _ in range(900):
            s = rng.uniform(0.0, 1.0)
            cx = np.interp(s, np.linspace(0, 1, 5), xs)
            cy = np.interp(s, np.linspace(0, 1, 5), ys) + rng.normal(0, 0.33) * np.interp(
                s, np.linspace(0, 1, 5), thick
            )
            ang = np.deg2rad(25.0 - 30.0 * s + rng.normal(0, 10.0))
            length = rng.uniform(0.004, 0.008)
            for k in np.linspace(-0.5, 0.5, 9):
                hx = side * (cx + k * length * np.cos(ang))
                hy = cy + k * length * np.sin(ang)
                j = int((hx / (2 * UV_HALF) + 0.5) * n)
                i = int((0.5 - (hy - UV_Y0) / (2 * UV_HALF)) * n)
                if 0 <= i < n and 0 <= j < n:
                    img[i, j] += 0.35
    img = gaussian_filter(img, 0.6)
    del px
    return np.clip(img, 0.0, 1.0)


@functools.lru_cache(maxsize=2)
def skin_texture(size: int = TEXTURE_SIZE, seed: int = TEXTURE_SEED) -> np.ndarray:
    """(size, size, 3) uint8 RGB procedural face texture (cached; treat as read-only)."""
    rng = np.random.default_rng(seed)
    n = size
    x, y = _pixel_xy(n)
    px = 2 * UV_HALF / n
    col = np.broadcast_to(SKIN, (n, n, 3)).copy()
    # Multi-scale skin detail: large blotches, mid mottling, pores (dark specks), fine grain.
    scales = n / 1024.0
    blotch = _noise(rng, n, 24 * scales)
    mottle = _noise(rng, n, 5 * scales)
    grain = _noise(rng, n, 0.8 * scales)
    pores = np.clip(-_noise(rng, n, 1.2 * scales) - 1.6, 0.0, None)
    lum = 1.0 + 0.035 * blotch + 0.03 * mottle + 0.04 * grain - 0.12 * pores
    col *= lum[..., None]
    col[..., 0] *= 1.0 + 0.02 * blotch
    # Cheek redness and a warmer nose tip.
    red = np.zeros((n, n))
    for side in (-1, 1):
        red += np.exp(-0.5 * (((x - side * 0.038) / 0.014) ** 2 + ((y - S.Y_EYE + 0.030) / 0.014)
                              ** 2))
    red += 0.6 * np.exp(-0.5 * ((x / 0.008) ** 2 + ((y + 0.012) / 0.008) ** 2))
    col += red[..., None] * np.array([8.0, -14.0, -12.0])
    # Lips.
    lip = _lip_mask(x, y, 1.5 * px)
    lip_detail = 1.0 + 0.08 * _noise(rng, n, 1.0 * scales) * (np.abs(np.sin(x * 2500)) ** 8 * 0.5
                                                                  + 0.5)
    col = col * (1 - lip[..., None]) + (LIP * lip_detail[..., None]) * lip[..., None]
    # Thin dark line at the slit.
    slit = np.exp(-0.5 * ((y - S.Y_STOMION) / 0.0007) ** 2) * _smoothstep(
        0.0, 0.002, S.X_SLIT - np.abs(x)
    )
    col *= 1.0 - 0.5 * slit[..., None]
    # Eyebrows.
    brow = _brow_strokes(rng, x, y, n)
    col = col * (1 - brow[..., None]) + BROW * brow[..., None]
    # Lid creases, lid margins (lashes) and a little darker upper-lid skin.
    for side in (-1, 1):
        s, v = S._eye_local(side, x, y)
        sc = np.clip(s, 0.0, 1.0)
        inside = _smoothstep(-0.05, 0.05, s) * _smoothstep(-0.05, 0.05, 1.0 - s)
        up = S.EYE_UPPER * np.sin(np.pi * sc**0.8) ** 0.9
        lo = -S.EYE_LOWER * np.sin(np.pi * sc**1.35) ** 0.9
        crease_v = up + 0.0042 + 0.0012 * np.sin(np.pi * sc)
        crease = inside * np.exp(-0.5 * ((v - crease_v) / 0.0006) ** 2)
        lid = inside * _smoothstep(-0.001, 0.001, v - up) * _smoothstep(-0.001, 0.001,
                                                                       crease_v - v)
        lashes = inside * np.exp(-0.5 * ((v - up - 0.0004) / 0.0006) ** 2)
        lower_lash = inside * np.exp(-0.5 * ((v - lo + 0.0003) / 0.0005) ** 2)
        col *= (1.0 - 0.28 * crease - 0.06 * lid - 0.65 * lashes - 0.3 * lower_lash)[..., None]
        # The fissure itself (seen only if a renderer samples inside the hole): dark.
        fiss = inside * _smoothstep(-0.0005, 0.0005, up - v) * _smoothstep(-0.0005, 0.0005, v - lo)
        col = col * (1 - fiss[..., None]) + np.array([60.0, 45.0, 40.0]) * fiss[..., None]
    # Nostrils and the alar grooves.
    for side in (-1, 1):
        nos = np.exp(-0.5 * (((x - side * 0.0068) / 0.0024) ** 2 + ((y + 0.0196) / 0.0014) ** 2))
        col *= (1.0 - 0.7 * nos)[..., None]
        d = np.hypot(x - side * 0.0128, (y + 0.0172) * 1.1)
        groove = np.exp(-0.5 * ((d - 0.0067) / 0.0007) ** 2) * (y > -0.0205)
        col *= (1.0 - 0.18 * groove)[..., None]
    # Nasolabial folds: faint shading along the fold.
    for side in (-1, 1):
        d, t = S._seg_dist(side * x, y, (0.0195, S.Y_SUBNASALE + 0.005),
                           (0.033, S.Y_STOMION - 0.008))
        col *= (1.0 - 0.08 * np.exp(-0.5 * (d / 0.0012) ** 2) * (t > 0) * (t < 1))[..., None]
    # Hairline: darker fringe at the top of the forehead.
    hair = _smoothstep(S.Y_TRICHION - 0.006, S.Y_TRICHION + 0.002, y + 0.15 * x**2 / 0.05)
    col = col * (1 - 0.6 * hair[..., None]) + 0.6 * hair[..., None] * BROW
    return np.clip(col, 0, 255).astype(np.uint8)
