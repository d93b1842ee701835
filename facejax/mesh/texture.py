"""The generic face's UV map and its procedural skin texture (deterministic, host side).

UVs are a cylindrical projection around the face's own vertical axis, evaluated on template-scale
face-frame positions: ``u = 0.5 + p / (2 UV_HALF)`` with ``p = R0 * atan2(x / A(y), z / F(y))``
(the angle on the generic face's base ellipse at that height, in metres at the face front), and
``v = 0.5 + y / (2 UV_HALF)``. At the front this is the orthographic frontal projection; on the
sides it does not stretch the texture. Texels are painted by mapping them back to frontal
``(x, y)``, so brows, lips, lid creases and nostrils land where the generic face's anatomy is, and
roughly where any face fitted to the template has them. ``v = 0`` is the image's bottom row.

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
    """(n, 2) texture coordinates of (n, 3) template-scale face-frame points (see module doc)."""
    v = np.asarray(vertices, float)
    y = v[:, 1]
    p = S.R0 * np.arctan2(v[:, 0] / S.base_A(y), v[:, 2] / S.base_F(y))
    return np.clip(
        np.stack([0.5 + p / (2 * UV_HALF), 0.5 + (y - UV_Y0) / (2 * UV_HALF)], axis=1), 0.0, 1.0
    )


def _pixel_xy(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Frontal (x, y) in metres at each texel centre; row 0 is the top (v = 1)."""
    c = (np.arange(n) + 0.5) / n
    p = (c - 0.5) * 2 * UV_HALF
    y = (0.5 - c) * 2 * UV_HALF + UV_Y0
    P, Y = np.meshgrid(p, y)
    return S.base_A(Y) * np.sin(np.clip(P / S.R0, -np.pi / 2, np.pi / 2)), Y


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
    for side in (-1.0, 1.0):
        xs, ys, thick = S.BROW_X, S.BROW_Y, S.BROW_THICK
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
                hp = S.R0 * np.arcsin(np.clip(hx / S.base_A(hy), -1.0, 1.0))
                j = int((hp / (2 * UV_HALF) + 0.5) * n)
                i = int((0.5 - (hy - UV_Y0) / (2 * UV_HALF)) * n)
                if 0 <= i < n and 0 <= j < n:
                    img[i, j] += 0.35
    img = gaussian_filter(img, 0.6)
    return np.clip(img, 0.0, 1.0)


def _window(x, y, x0, x1, y0, y1):
    """Row and column slices of the texel block covering the frontal box [x0, x1] x [y0, y1]."""
    m = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if len(rows) == 0:
        return slice(0, 0), slice(0, 0)
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def _final_xy(x0: float, y0: float) -> tuple[float, float]:
    """Where a frontal design point ends up on the generic face (the nose tilt moves it)."""
    p, q = S.frontal_to_domain(np.array([x0]), np.array([y0]))
    P = S.surface(p, q)[0]
    return float(P[0]), float(P[1])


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
    lip_noise = _noise(rng, n, 1.0 * scales)
    lum = 1.0 + 0.035 * blotch + 0.03 * mottle + 0.04 * grain - 0.12 * pores
    col *= lum[..., None]
    col[..., 0] *= 1.0 + 0.02 * blotch
    # Cheek redness and a warmer nose tip.
    red = np.zeros((n, n))
    for side in (-1, 1):
        red += np.exp(-0.5 * (((x - side * 0.038) / 0.014) ** 2 + ((y - S.Y_EYE + 0.030) / 0.014)
                              ** 2))
    tip = _final_xy(0.0, -0.004)
    red += 0.6 * np.exp(-0.5 * ((x / 0.008) ** 2 + ((y - tip[1]) / 0.008) ** 2))
    col += red[..., None] * np.array([8.0, -14.0, -12.0])
    # Lips, with vertical wrinkles, and a thin dark line at the slit.
    r, c = _window(x, y, -0.03, 0.03, S.Y_STOMION - 0.015, S.Y_STOMION + 0.013)
    xw, yw, cw = x[r, c], y[r, c], col[r, c]
    lip = _lip_mask(xw, yw, 1.5 * px)
    lip_detail = 1.0 + 0.08 * lip_noise[r, c] * (np.abs(np.sin(xw * 2500)) ** 8 * 0.5 + 0.5)
    cw[:] = cw * (1 - lip[..., None]) + (LIP * lip_detail[..., None]) * lip[..., None]
    slit = np.exp(-0.5 * ((yw - S.Y_STOMION) / 0.0007) ** 2) * _smoothstep(
        0.0, 0.002, S.X_SLIT - np.abs(xw)
    )
    cw *= 1.0 - 0.5 * slit[..., None]
    # Eyebrows.
    brow = _brow_strokes(rng, x, y, n)
    col = col * (1 - brow[..., None]) + BROW * brow[..., None]
    # Lid creases, lid margins (lashes) and a little darker upper-lid skin.
    for side in (-1, 1):
        xa, xb = sorted((side * (S.X_ENDO - 0.004), side * (S.X_EXO + 0.004)))
        r, c = _window(x, y, xa, xb, S.Y_EYE - 0.008, S.Y_EYE + 0.016)
        xw, yw, cw = x[r, c], y[r, c], col[r, c]
        s_, v = S._eye_local(side, xw, yw)
        sc = np.clip(s_, 0.0, 1.0)
        inside = _smoothstep(-0.05, 0.05, s_) * _smoothstep(-0.05, 0.05, 1.0 - s_)
        up = S.EYE_UPPER * np.sin(np.pi * sc**0.8) ** 0.9
        lo = -S.EYE_LOWER * np.sin(np.pi * sc**1.35) ** 0.9
        crease_v = up + 0.0042 + 0.0012 * np.sin(np.pi * sc)
        crease = inside * np.exp(-0.5 * ((v - crease_v) / 0.0006) ** 2)
        lid = inside * _smoothstep(-0.001, 0.001, v - up) * _smoothstep(-0.001, 0.001,
                                                                       crease_v - v)
        lashes = inside * np.exp(-0.5 * ((v - up - 0.0004) / 0.0006) ** 2)
        lower_lash = inside * np.exp(-0.5 * ((v - lo + 0.0003) / 0.0005) ** 2)
        cw *= (1.0 - 0.28 * crease - 0.06 * lid - 0.65 * lashes - 0.3 * lower_lash)[..., None]
        # The fissure itself (seen only if a renderer samples inside the hole): dark.
        fiss = inside * _smoothstep(-0.0005, 0.0005, up - v) * _smoothstep(-0.0005, 0.0005, v - lo)
        cw[:] = cw * (1 - fiss[..., None]) + np.array([60.0, 45.0, 40.0]) * fiss[..., None]
    # Nostrils and the alar grooves, where the (tilted) nose puts them.
    for side in (-1, 1):
        nx, ny = _final_xy(side * 0.0064, -0.0160)
        ax, ay = _final_xy(side * 0.0124, -0.0130)
        r, c = _window(x, y, min(nx, ax) - 0.012, max(nx, ax) + 0.012, ny - 0.01, ay + 0.012)
        xw, yw, cw = x[r, c], y[r, c], col[r, c]
        nos = np.exp(-0.5 * (((xw - nx) / 0.0024) ** 2 + ((yw - ny - 0.0012) / 0.0016) ** 2))
        cw *= (1.0 - 0.7 * nos)[..., None]
        d = np.hypot(xw - ax, (yw - ay) * 1.1)
        groove = np.exp(-0.5 * ((d - 0.0068) / 0.0008) ** 2) * (yw > ay - 0.003)
        cw *= (1.0 - 0.18 * groove)[..., None]
    # Nasolabial folds: faint shading along the fold.
    for side in (-1, 1):
        d, t = S._seg_dist(side * x, y, (0.0195, S.Y_SUBNASALE + 0.005),
                           (0.033, S.Y_STOMION - 0.008))
        col *= (1.0 - 0.08 * np.exp(-0.5 * (d / 0.0012) ** 2) * (t > 0) * (t < 1))[..., None]
    # Hairline: darker fringe at the top of the forehead.
    hair = _smoothstep(S.Y_TRICHION - 0.006, S.Y_TRICHION + 0.002, y + 0.15 * x**2 / 0.05)
    col = col * (1 - 0.6 * hair[..., None]) + 0.6 * hair[..., None] * BROW
    return np.clip(col, 0, 255).astype(np.uint8)
