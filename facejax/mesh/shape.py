"""The procedural shape of the generic face: a 2D domain and a smooth map from it into 3D.

The face is a height-field-like sheet over a planar **domain** ``(p, q)`` (metres):

- ``q`` is height, ``p = R0 * theta`` an angle around a vertical axis scaled to metres. The base is
  a stack of horizontal half-ellipses ``x = A(y) sin(theta)``, ``z = F(y) cos(theta)``: ``A`` is the
  half-width at the side of the head, ``F`` the depth of the face front, both from tables of
  adult values. The mask reaches ``theta ~ 1.65 rad`` at the sides, just in front of the ears.
- Anatomical features (nose, lips, brows, eye sockets, cheeks, chin) are sums of smooth bumps
  written in the **frontal** coordinates ``(x0, y0)`` of the base point: front features displace
  along +z, so the landmark proportions read directly off the frontal tables; lateral ones
  (zygoma, masseter, temples) displace along the base ellipse's normal.
- The mouth is a lens-shaped hole in the domain; a local vertical warp closes it to a thin slit
  in 3D (``MOUTH_GAP``), so the domain triangulation never has to resolve a sliver-thin gap.
  The eyes are almond-shaped holes (palpebral fissures) used as they are.

Proportions (SCIENCE.md section 3, Farkas adult means) are set by the constants below; the frame is
the face frame: origin at the temporomandibular hinge-axis midpoint, +x subject's left, +y up,
+z out of the face.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator

# ---------------------------------------------------------------------------------------------
# Anthropometric layout (metres). Heights are y in the face frame; the hinge axis is y = 0.
# The TMJ sits ~3 cm below the nasion (about the level of the tragus / lower nose).
Y_NASION = 0.030
NOSE_HEIGHT = 0.052  # n-sn 5.3 cm; with sn-gn 6.7 cm the face height n-gn is 11.9 cm
LOWER_FACE = 0.067  # sn-gn 7 cm (Farkas); compromise so n-gn stays ~11.5-12 cm
UPPER_LIP = 0.022  # sn-sto 2.2 cm
FOREHEAD = 0.060  # tr-g 6 cm
Y_SUBNASALE = Y_NASION - NOSE_HEIGHT
Y_STOMION = Y_SUBNASALE - UPPER_LIP
Y_GNATHION = Y_SUBNASALE - LOWER_FACE
Y_GLABELLA = Y_NASION + 0.010
Y_TRICHION = Y_GLABELLA + FOREHEAD
Y_EYE = Y_NASION - 0.0065  # canthal line a little below the nasion
X_ENDO = 0.016  # intercanthal width 3.2 cm
X_EXO = 0.045  # outer-canthal width 9 cm
X_ALARE = 0.0175  # nose width 3.5 cm
TIP_PROTRUSION = 0.020  # sn-prn depth 2 cm
X_CHEILION = 0.026  # mouth width 5.2 cm
X_SLIT = 0.0235  # slit corners (inner commissures) a few mm inside the outer corners
MOUTH_GAP = 0.0006  # half-gap of the closed mouth slit at its middle, m
HINGE_HALF_WIDTH = 0.050  # TMJ hinge-axis ends 10 cm apart

R0 = 0.070  # p = R0 * theta
THETA_SIDE = 1.65  # the mask's side edge, just in front of the tragus

# Base tables: height y -> half-width A (side of head) and front depth F (midline, no features).
_Y_TAB = np.array(
    [-0.105, -0.095, -0.088, -0.080, -0.065, -0.044, -0.022, 0.0, 0.020, 0.035, 0.050, 0.070,
     0.085, 0.100, 0.115]
)
_A_TAB = np.array(
    [0.030, 0.035, 0.039, 0.044, 0.050, 0.0565, 0.0625, 0.0660, 0.0670, 0.0665, 0.0660, 0.0635,
     0.0610, 0.0580, 0.0530]
)
_F_TAB = np.array(
    [0.045, 0.066, 0.0770, 0.0810, 0.0835, 0.0855, 0.0870, 0.0885, 0.0905, 0.0918, 0.0925,
     0.0895, 0.0840, 0.0765, 0.0660]
)
_A_OF_Y = PchipInterpolator(_Y_TAB, _A_TAB, extrapolate=True)
_F_OF_Y = PchipInterpolator(_Y_TAB, _F_TAB, extrapolate=True)


def base_A(y):
    return _A_OF_Y(y)


def base_F(y):
    return _F_OF_Y(y)


# ---------------------------------------------------------------------------------------------
# Frontal <-> domain conversion away from the mouth warp.


def frontal_to_domain(x0, y0):
    """(x0, y0) frontal base coordinates -> domain (p, q); valid where the mouth warp is zero."""
    x0, y0 = np.asarray(x0, float), np.asarray(y0, float)
    s = np.clip(x0 / base_A(y0), -1.0, 1.0)
    return R0 * np.arcsin(s), y0


# ---------------------------------------------------------------------------------------------
# Mouth: a lens in the domain, warped shut to a slit in 3D.
MOUTH_HALF_OPEN = 0.004  # lens half-height in the domain at the middle
MOUTH_FALLOFF = 0.012  # vertical distance over which the warp fades out
MOUTH_P = float(frontal_to_domain(X_SLIT, Y_STOMION)[0])  # lens half-width in p


def _mouth_profile(p, height):
    t = np.clip(np.abs(p) / MOUTH_P, 0.0, 1.0)
    return height * (1.0 - t**2)


def mouth_lens(p):
    """Domain half-height of the mouth lens at ``p`` (0 beyond the corners)."""
    return _mouth_profile(p, MOUTH_HALF_OPEN)


def mouth_gap(p):
    """3D half-gap of the slit at ``p``."""
    return _mouth_profile(p, MOUTH_GAP)


def mouth_warp(p, q):
    """Vertical shift ``q -> y0 = q - warp`` that closes the domain lens to the thin 3D slit.

    Outside the lens, points at distance ``t`` from the lens edge move toward the mouth line by
    ``(lens - gap) * (1 - t/L)^3``: monotone in ``q`` (so the map stays one-to-one) and zero
    beyond ``MOUTH_FALLOFF``.
    """
    p, q = np.asarray(p, float), np.asarray(q, float)
    d = q - Y_STOMION
    r = mouth_lens(p)
    shrink = r - mouth_gap(p)
    t = np.clip((np.abs(d) - r) / MOUTH_FALLOFF, 0.0, 1.0)
    inside = np.abs(p) < MOUTH_P
    return np.where(inside, np.sign(d) * shrink * (1.0 - t) ** 3, 0.0)


# ---------------------------------------------------------------------------------------------
# Eyes: almond-shaped palpebral fissures in frontal coordinates.
EYE_UPPER = 0.0062  # upper-lid rim height above the canthal chord at its peak
EYE_LOWER = 0.0033  # lower-lid rim depth below the chord
EYE_TILT = 0.002  # exocanthion higher than endocanthion (positive canthal tilt)


# Eyebrow midline (left brow, medial -> lateral): frontal x, y and hair-band half-thickness.
BROW_X = np.array([0.0125, 0.0220, 0.0315, 0.0415, 0.0500])
BROW_Y = Y_EYE + np.array([0.0195, 0.0225, 0.0230, 0.0205, 0.0145])
BROW_THICK = np.array([0.0042, 0.0048, 0.0044, 0.0036, 0.0024])


def eye_frame(side: int):
    """Endocanthion and exocanthion (x0, y0) of eye ``side`` (+1 left, -1 right)."""
    endo = np.array([side * X_ENDO, Y_EYE - 0.5 * EYE_TILT])
    exo = np.array([side * X_EXO, Y_EYE + 0.5 * EYE_TILT])
    return endo, exo


def eye_curve(side: int, s, upper: bool):
    """Frontal (x0, y0) of the upper or lower lid rim at ``s`` in [0, 1] from endo to exo canthus.

    The upper lid peaks medially of centre, the lower lid dips laterally, as in adult eyes.
    """
    s = np.clip(np.asarray(s, float), 0.0, 1.0)
    endo, exo = eye_frame(side)
    base = endo[None, :] + s[:, None] * (exo - endo)[None, :]
    if upper:
        off = EYE_UPPER * np.sin(np.pi * s**0.8) ** 0.9
    else:
        off = -EYE_LOWER * np.sin(np.pi * s**1.35) ** 0.9
    return base + np.stack([np.zeros_like(s), off], axis=1)


def _eye_local(side: int, x0, y0):
    """Position (s along endo->exo, v height above the chord in m) relative to eye ``side``."""
    endo, exo = eye_frame(side)
    d = exo - endo
    L = np.hypot(*d)
    ux, uy = d / L
    rx, ry = x0 - endo[0], y0 - endo[1]
    s = (rx * ux + ry * uy) / L
    v = side * (-rx * uy + ry * ux)  # positive upward on both eyes
    return s, v


def _g(x, y, cx, cy, sx, sy, power: float = 1.0):
    """A (super-)gaussian bump of unit height; ``power > 1`` flattens the top, sharpens the edge."""
    r2 = ((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2
    return np.exp(-((0.5 * r2) ** power))


def _sym(f, x, *args, **kw):
    """Sum of a feature and its mirror image (features are written for the left side, x > 0)."""
    return f(x, *args, **kw) + f(-x, *args, **kw)


def _seg_dist(x, y, a, b):
    """Distance from (x, y) to the segment a-b and the segment parameter in [0, 1]."""
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    t = np.clip(((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return np.hypot(x - ax - t * dx, y - ay - t * dy), t


# ---------------------------------------------------------------------------------------------
# Features. Each returns a displacement in metres at frontal coordinates (x0, y0).


NOSE_TILT = 0.45  # rad: the nose grows forward and down, like the real nasal axis
# Midline nose profile over frontal y0 (before the tilt): height above the base and ridge width.
_NOSE_Y = np.array([-0.0222, -0.0205, -0.0175, -0.0140, -0.0100, -0.0065, -0.0040, -0.0015,
                    0.002, 0.008, 0.016, 0.026, 0.033, 0.042])
_NOSE_H = PchipInterpolator(_NOSE_Y, [0.0000, 0.0020, 0.0070, 0.0133, 0.0193, 0.0230, 0.0236,
                                      0.0215, 0.0175, 0.0125, 0.0079, 0.0037, 0.0015, 0.0000])
_NOSE_W = PchipInterpolator(_NOSE_Y, [0.0072, 0.0072, 0.0074, 0.0076, 0.0078, 0.0078, 0.0074,
                                      0.0066, 0.0060, 0.0055, 0.0053, 0.0058, 0.0066, 0.0080])


def _nose(x, y):
    """Nose height (m) along the tilted nasal axis: dorsum, tip lobule, alae, nostrils.

    Written over frontal (x0, y0) *before* the tilt moves each point down by h sin(NOSE_TILT);
    the tilt spreads the columella and nostrils (which face down) over more of the domain.
    """
    ys = _NOSE_Y
    yy = np.clip(y, ys[0], ys[-1])
    h = np.where((y < ys[0]) | (y > ys[-1]), 0.0, _NOSE_H(yy))
    w = _NOSE_W(yy)
    ridge = h * np.exp(-0.5 * np.abs(x / w) ** 2.2)
    # Tip lobule with the two domes: rounds the tip and makes it a little bulbous.
    tip = 0.0018 * _g(x, y, 0.0, -0.0045, 0.0062, 0.0048) + 0.0005 * _sym(
        _g, x, y, 0.0038, -0.0040, 0.0028, 0.0032
    )
    # Alae: rounded wings with a soft alar-facial groove around their top and back.
    alae = 0.0080 * _sym(_g, x, y, 0.0124, -0.0130, 0.0055, 0.0050, power=1.25)
    groove = -0.0007 * _sym(_ring, x, y, 0.0124, -0.0130, 0.0072, 0.0017)
    # Nostrils: pits on the underside, either side of the columella.
    nostrils = -0.0040 * _sym(_g, x, y, 0.0064, -0.0160, 0.0028, 0.0030)
    base = ridge + tip + alae
    # Keep the nostrils from digging below the lip surface (smooth minimum).
    dig = -_softplus(-nostrils, 0.5 * base, 0.0004)
    return base + groove + dig


def _softplus(a, cap, k):
    """Smooth min(a, cap) for a >= 0 with softness k (m)."""
    return cap - k * np.log1p(np.exp(np.clip((cap - a) / k, -50, 50)))


def _ring(x, y, cx, cy, r, w):
    """A gaussian ring of radius ``r`` and half-width ``w`` around (cx, cy), open below the ala."""
    d = np.hypot((x - cx), (y - cy) * 1.1)
    upper = 1.0 / (1.0 + np.exp(-(y - cy + 0.003) / 0.002))
    return np.exp(-0.5 * ((d - r) / w) ** 2) * upper


def _lip_height(x, upper: bool):
    """Vermilion height (slit to vermilion border) across the mouth, with the Cupid's bow."""
    t = np.clip(np.abs(x) / X_CHEILION, 0.0, 1.0)
    if upper:
        bow = 0.0010 * np.exp(-0.5 * ((np.abs(x) - 0.0058) / 0.0022) ** 2) - 0.0004 * np.exp(
            -0.5 * (x / 0.002) ** 2
        )
        return 0.0022 + 0.0062 * (1.0 - t**2) ** 0.8 + bow
    return 0.0022 + 0.0072 * (1.0 - t**2.2) ** 0.9


def vermilion_border(x, upper: bool):
    """Frontal y0 of the upper or lower vermilion border (the outer lip line) at x0."""
    h = _lip_height(x, upper)
    return Y_STOMION + h if upper else Y_STOMION - h


def _lips(x, y):
    """Upper and lower lip rolls, meeting at the slit (equal there so the field is continuous)."""
    lat = np.clip(1.0 - (x / X_CHEILION) ** 2, 0.0, 1.0) ** 0.6
    up = y >= Y_STOMION
    hu, hl = _lip_height(x, True), _lip_height(x, False)
    tu = np.clip((y - Y_STOMION) / hu, 0.0, None)
    tl = np.clip((Y_STOMION - y) / hl, 0.0, None)

    def roll(t, amp, h, over):
        inner = amp * (2.0 * np.minimum(t, 1.0) - np.minimum(t, 1.0) ** 2)
        outer = amp * np.exp(-0.5 * (np.maximum(t - 1.0, 0.0) * h / over) ** 2)
        ridge = 0.0005 * np.exp(-0.5 * ((t - 1.0) * h / 0.0012) ** 2)  # the white roll
        return np.where(t < 1.0, inner, outer) + ridge

    z_up = roll(tu, 0.0036, hu, 0.0045)
    z_lo = roll(tl, 0.0042, hl, 0.0035)
    return lat * np.where(up, z_up, z_lo)


def _mouth_region(x, y):
    """The muzzle (orbicularis oris over the dental arch), philtrum and mouth-corner dimples."""
    muzzle = 0.0035 * _g(x, y, 0.0, Y_STOMION, 0.024, 0.016)
    # The premaxilla carries the nose base and upper lip forward (subnasale ahead of the lips'
    # corners, as on real faces).
    muzzle += 0.0032 * _g(x, y, 0.0, Y_SUBNASALE - 0.004, 0.013, 0.011)
    # Philtral columns from the subnasale to the Cupid's bow peaks, with the dimple between.
    yt = np.clip((y - Y_STOMION) / (Y_SUBNASALE - Y_STOMION), 0.0, 1.0)
    band = np.exp(-0.5 * ((y - 0.5 * (Y_SUBNASALE + vermilion_border(x, True))) / 0.0055) ** 2)
    xc = 0.0058 - 0.0025 * yt
    columns = 0.0008 * band * _sym(lambda xx: np.exp(-0.5 * ((xx - xc) / 0.0016) ** 2), x)
    corners = -0.0016 * _sym(_g, x, y, X_CHEILION + 0.001, Y_STOMION, 0.0028, 0.0035)
    return muzzle + columns + corners


def _eyes(x, y):
    """Orbit hollow, lid bulge over the eyeball, lid crease, lower-lid roll, tear trough."""
    out = np.zeros_like(x)
    for side in (-1, 1):
        endo, exo = eye_frame(side)
        c = 0.5 * (endo + exo)
        out += -0.0095 * _g(x, y, c[0] - side * 0.0035, c[1] + 0.001, 0.0140, 0.0115)
        # The inner canthus sits deep beside the nasal bridge.
        out += -0.0028 * _g(x, y, side * (X_ENDO + 0.001), Y_EYE, 0.0050, 0.0060)
        out += 0.0052 * _g(x, y, c[0], c[1] + 0.0005, 0.0115, 0.0078)
        s, v = _eye_local(side, x, y)
        sc = np.clip(s, 0.0, 1.0)
        inside = np.exp(-0.5 * (np.maximum(np.abs(s - 0.5) - 0.45, 0.0) / 0.04) ** 2)
        crease_v = EYE_UPPER * np.sin(np.pi * sc**0.8) ** 0.9 + 0.0042 + 0.0012 * np.sin(np.pi * sc)
        out += -0.0009 * inside * np.exp(-0.5 * ((v - crease_v) / 0.0015) ** 2)
        low_v = -EYE_LOWER * np.sin(np.pi * sc**1.35) ** 0.9
        out += 0.0005 * inside * np.exp(-0.5 * ((v - low_v + 0.0024) / 0.0016) ** 2)
        # Tear trough: a soft hollow running down-out from the inner canthus.
        d, _ = _seg_dist(x, y, (side * 0.019, Y_EYE - 0.011), (side * 0.031, Y_EYE - 0.017))
        out += -0.0008 * np.exp(-0.5 * (d / 0.0045) ** 2)
    return out


def _brows_forehead(x, y):
    brow = 0.0048 * _sym(_g, x, y, 0.027, Y_GLABELLA - 0.0005, 0.0155, 0.0068)
    glabella = 0.0020 * _g(x, y, 0.0, Y_GLABELLA, 0.0085, 0.0070)
    eminence = 0.0015 * _sym(_g, x, y, 0.025, Y_GLABELLA + 0.036, 0.016, 0.016)
    # Nasal sides recede from the bridge toward the inner canthi.
    return brow + glabella + eminence


def _cheeks(x, y):
    """Front-facing cheek forms: cheek fat lateral to the nasolabial fold, fold, chin, sulcus."""
    fat = 0.0042 * _sym(_g, x, y, 0.031, Y_SUBNASALE + 0.002, 0.0105, 0.0125)
    d, t = _seg_dist(np.abs(x), y, (0.0195, Y_SUBNASALE + 0.005), (0.033, Y_STOMION - 0.008))
    fold = -0.0010 * np.exp(-0.5 * (d / 0.0028) ** 2) * np.sin(np.pi * np.clip(t, 0, 1)) ** 0.5
    chin = 0.0060 * _g(x, y, 0.0, Y_GNATHION + 0.0115, 0.0140, 0.0095)
    sulcus = -0.0024 * _g(x, y, 0.0, Y_STOMION - 0.0185, 0.0135, 0.0036)
    return fat + fold + chin + sulcus


def _lateral(x, y):
    """Features along the base normal: zygoma, zygomatic arch, temples, masseter, submalar."""
    malar = 0.0062 * _sym(_g, x, y, 0.041, Y_EYE - 0.020, 0.0140, 0.0110)
    arch = 0.0015 * _sym(_g, x, y, 0.060, Y_EYE - 0.019, 0.0120, 0.0085)
    orbit_rim = 0.0026 * _sym(_g, x, y, 0.052, Y_EYE + 0.001, 0.0055, 0.0120)
    temple = -0.0040 * _sym(_g, x, y, 0.058, Y_GLABELLA + 0.006, 0.0090, 0.0140)
    submalar = -0.0022 * _sym(_g, x, y, 0.045, Y_STOMION + 0.013, 0.0100, 0.0120)
    masseter = 0.0018 * _sym(_g, x, y, 0.052, Y_STOMION - 0.006, 0.0090, 0.0160)
    return malar + arch + orbit_rim + temple + submalar + masseter


def front_field(x0, y0):
    """Displacement along +z (m) of the front-facing features except the nose at (x0, y0)."""
    return (
        _lips(x0, y0)
        + _mouth_region(x0, y0)
        + _eyes(x0, y0)
        + _brows_forehead(x0, y0)
        + _cheeks(x0, y0)
    )


def surface(p, q):
    """Map domain points to 3D.

    Args:
      p, q: (n,) domain coordinates, m.
    Returns:
      (n, 3) float64 positions in the face frame, m.
    """
    p, q = np.asarray(p, float), np.asarray(q, float)
    y0 = q - mouth_warp(p, q)
    A, F = base_A(y0), base_F(y0)
    th = p / R0
    x0 = A * np.sin(th)
    zb = F * np.cos(th)
    # Front features fade out toward the sides, where +z runs along the surface.
    fade = np.clip(np.cos(th), 0.0, None) ** 0.5
    front = front_field(x0, y0) * fade
    nose = _nose(x0, y0) * fade
    lat = _lateral(x0, y0)
    nx, nz = F * np.sin(th), A * np.cos(th)
    nn = np.hypot(nx, nz)
    y = y0 - nose * np.sin(NOSE_TILT)
    z = zb + front + nose * np.cos(NOSE_TILT) + lat * nz / nn
    return np.stack([x0 + lat * nx / nn, y, z], axis=1)


def frontal(p, q):
    """(n, 2) frontal base coordinates (x0, y0) of domain points (features placed on these)."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    y0 = q - mouth_warp(p, q)
    return np.stack([base_A(y0) * np.sin(p / R0), y0], axis=1)


# ---------------------------------------------------------------------------------------------
# The outer boundary: hairline, sideburns in front of the ears, under the jaw line.
_P_SIDE = R0 * THETA_SIDE
_HALF_OUTLINE = np.array(
    [
        # (p, q) from the chin's underside, along under the jaw, up in front of the ear,
        # across the temple and along the hairline to the midline.
        [0.000, -0.0940],
        [0.022, -0.0922],
        [0.045, -0.0880],
        [0.068, -0.0800],
        [0.088, -0.0710],
        [0.104, -0.0610],
        [0.1125, -0.0440],
        [_P_SIDE, -0.020],
        [_P_SIDE, 0.000],
        [_P_SIDE - 0.001, 0.022],
        [0.1115, 0.040],
        [0.103, 0.056],
        [0.088, 0.072],
        [0.067, 0.0865],
        [0.040, 0.0962],
        [0.000, Y_TRICHION],
    ]
)


def outline_curve():
    """A periodic spline through the mask outline: returns f(t) -> (n, 2) domain points, t in [0,1).

    The loop runs counter-clockwise in (p, q) (mesh on its left), starting under the chin.
    """
    right = _HALF_OUTLINE
    left = right[-2:0:-1] * np.array([-1.0, 1.0])
    pts = np.concatenate([right, left, right[:1]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    t = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    spl = CubicSpline(t, pts, bc_type="periodic")

    def f(s):
        return spl(np.mod(np.asarray(s, float), 1.0))

    return f
