"""Where the generic face's boundary curves, rims and landmarks lie in the shape's domain.

Everything here is deterministic and needs no meshing, so the landmark *template* (their 3D
positions on the generic face) is available cheaply to :mod:`facejax.mesh.skull`, which aligns
it to any face. The mesher keeps all these points as fixed vertices, so on the generic face the
landmarks sit exactly at their template positions.

Boundary curves are closed, periodic in their parameter ``t`` in [0, 1):

- curve 0: the outer outline (counter-clockwise in the domain, starting under the chin);
- curves 1, 2: the right and left eye openings (t in [0, 0.5] the upper lid from the inner to the
  outer canthus, then the lower lid back);
- curve 3: the mouth slit (t in [0, 0.5] the upper lip from the right corner to the left one,
  then the lower lip back).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from facejax.mesh import shape as S
from facejax.mesh.landmarks import IBUG_ALIASES, ibug_name
from facejax.mesh.meshing import resample_closed, resample_open

EYE_SEGMENTS = 9  # per lid, a multiple of 3 so iBUG 37/38 (and 43/44) are rim vertices
MOUTH_SEGMENTS = 12  # per lip, a multiple of 4 for iBUG 61-63 / 65-67
H_FINE = 0.0036  # target edge length near eyes, mouth and nose at level 0, m
H_COARSE = 0.0105  # elsewhere


def surface2(pts: np.ndarray) -> np.ndarray:
    """(n, 2) domain points -> (n, 3) positions."""
    return S.surface(pts[:, 0], pts[:, 1])


def size_field(pts: np.ndarray) -> np.ndarray:
    """Target level-0 edge length (m) at (n, 2) domain points: fine around the features."""
    x, y = S.frontal(pts[:, 0], pts[:, 1]).T
    w = np.zeros_like(x)
    for side in (-1, 1):
        cx = side * 0.5 * (S.X_ENDO + S.X_EXO)
        w = np.maximum(w, np.exp(-0.5 * (((x - cx) / 0.020) ** 2 + ((y - S.Y_EYE) / 0.014) ** 2)))
    w = np.maximum(w, np.exp(-0.5 * ((x / 0.030) ** 2 + ((y - S.Y_STOMION + 0.002) / 0.016) ** 2)))
    w = np.maximum(w, np.exp(-0.5 * ((x / 0.016) ** 2 + ((y + 0.004) / 0.024) ** 2)))
    w = np.clip(1.4 * w, 0.0, 1.0)
    return H_COARSE + (H_FINE - H_COARSE) * w


# --- boundary curves (domain) ------------------------------------------------------------------


def _eye_loop(side: int):
    def f(t):
        t = np.mod(np.asarray(t, float), 1.0)
        up = t <= 0.5
        s = np.where(up, 2.0 * t, 2.0 - 2.0 * t)
        xy = np.where(up[:, None], S.eye_curve(side, s, True), S.eye_curve(side, s, False))
        p, q = S.frontal_to_domain(xy[:, 0], xy[:, 1])
        return np.stack([p, q], axis=1)

    return f


def _mouth_loop(t):
    t = np.mod(np.asarray(t, float), 1.0)
    up = t <= 0.5
    u = np.where(up, 2.0 * t, 2.0 - 2.0 * t)  # 0 at the right corner, 1 at the left
    p = S.MOUTH_P * (2.0 * u - 1.0)
    q = S.Y_STOMION + np.where(up, 1.0, -1.0) * S.mouth_lens(p)
    return np.stack([p, q], axis=1)


@functools.lru_cache(maxsize=1)
def curves():
    """The four closed boundary curves t -> (n, 2) domain points (see module docstring)."""
    return (S.outline_curve(), _eye_loop(-1), _eye_loop(1), _mouth_loop)


def domain_from_frontal(x0, y0) -> np.ndarray:
    """Invert ``shape.frontal``: (n, 2) domain points whose frontal base coordinates are (x0, y0).

    The mouth warp is a contraction in q (|d warp / dq| < 1), so a fixed-point iteration works.
    """
    x0, y0 = np.atleast_1d(np.asarray(x0, float)), np.atleast_1d(np.asarray(y0, float))
    p, _ = S.frontal_to_domain(x0, y0)
    q = y0.copy()
    for _ in range(200):
        q = y0 + S.mouth_warp(p, q)
    return np.stack([p, q], axis=1)


# --- fixed points ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Layout:
    """All fixed points of the generic face's domain mesh.

    Attributes:
      points: (nf, 2) domain points; the mesher keeps them first and in this order.
      curve: (nf,) int boundary-curve id of each point (-1 for interior landmarks).
      param: (nf,) float curve parameter t of each boundary point (nan inside).
      landmarks: name -> index into ``points``.
      rims: rim name -> indices into ``points`` (increasing x, corners included).
      loops: per boundary curve, indices into ``points`` in curve order.
    """

    points: np.ndarray
    curve: np.ndarray
    param: np.ndarray
    landmarks: dict
    rims: dict
    loops: tuple


def _nose_bridge() -> np.ndarray:
    """Frontal y0 of iBUG 27-30: nasion, two bridge points, and the pronasale (the most anterior
    midline point), spaced evenly in final height (the nose tilt moves points down)."""
    y0 = np.linspace(-0.02, S.Y_NASION, 2001)
    P = surface2(np.stack([np.zeros_like(y0), y0], axis=1))
    tip = int(np.argmax(P[:, 2]))
    y_final = P[tip:, 1]  # increasing with y0 above the tip
    targets = np.linspace(P[tip, 1], P[-1, 1], 4)[::-1]
    return np.interp(targets, y_final, y0[tip:])


def _frontal_targets() -> dict[str, tuple[float, float]]:
    """Frontal (x0, y0) design positions of the landmarks that are not on a boundary curve."""
    t: dict[str, tuple[float, float]] = {}
    ye, yg = S.Y_EYE, S.Y_GLABELLA
    brow = list(zip(S.BROW_X[::-1].tolist(), S.BROW_Y[::-1].tolist(), strict=True))
    # 17..21 right brow lateral -> medial, 22..26 left brow medial -> lateral
    for k, (x, y) in enumerate(brow):
        t[ibug_name(17 + k)] = (-x, y)
        t[ibug_name(26 - k)] = (x, y)
    for k, y0 in enumerate(_nose_bridge()):  # 27..30 nasion to pronasale
        t[ibug_name(27 + k)] = (0.0, y0)
    base = [(-S.X_ALARE, -0.0140), (-0.0076, -0.0195), (0.0, S.Y_SUBNASALE), (0.0076, -0.0195),
            (S.X_ALARE, -0.0140)]
    for k, xy in enumerate(base):  # 31..35
        t[ibug_name(31 + k)] = xy
    t[ibug_name(48)] = (-S.X_CHEILION, S.Y_STOMION)
    t[ibug_name(54)] = (S.X_CHEILION, S.Y_STOMION)
    for k, x in enumerate([-0.0150, -0.0058, 0.0, 0.0058, 0.0150]):  # 49..53 upper outer lip
        t[ibug_name(49 + k)] = (x, float(S.vermilion_border(np.array(x), True)))
    for k, x in enumerate([0.0150, 0.0075, 0.0, -0.0075, -0.0150]):  # 55..59 lower outer lip
        t[ibug_name(55 + k)] = (x, float(S.vermilion_border(np.array(x), False)))
    t["forehead"] = (0.0, yg + 0.030)
    t["glabella"] = (0.0, yg)
    y_ls = float(S.vermilion_border(np.array(0.0), True))
    t["mid_philtrum"] = (0.0, 0.5 * (S.Y_SUBNASALE + y_ls))
    t["sublabiale"] = (0.0, S.Y_STOMION - 0.0185)
    t["pogonion"] = (0.0, S.Y_GNATHION + 0.0105)
    for side, sx in (("l", 1.0), ("r", -1.0)):
        t[f"supraorbital_{side}"] = (sx * 0.0295, ye + 0.0125)
        t[f"orbitale_{side}"] = (sx * 0.0310, ye - 0.0115)
        t[f"infraorbital_{side}"] = (sx * 0.0285, ye - 0.0205)
        t[f"malar_{side}"] = (sx * 0.0420, ye - 0.0215)
        t[f"masseter_{side}"] = (sx * 0.0480, S.Y_STOMION - 0.006)
        t[f"frontotemporale_{side}"] = (sx * 0.0500, yg + 0.021)
    return t


def _domain_targets() -> dict[str, tuple[float, float]]:
    """Landmarks placed directly in the domain (lateral points, where frontal x is ambiguous)."""
    t = {}
    for side, sp in (("l", 1.0), ("r", -1.0)):
        t[f"zygion_{side}"] = (sp * S.R0 * 1.33, S.Y_EYE - 0.0185)
        t[f"tmj_{side}"] = (sp * S.R0 * 0.5 * np.pi, 0.0)
    return t


# Template-only points (used as thickness / Langer anchors, not mesh landmarks): frontal (x0, y0).
TEMPLATE_EXTRA_FRONTAL = {
    "buccal_l": (0.040, S.Y_STOMION + 0.002),
    "buccal_r": (-0.040, S.Y_STOMION + 0.002),
    "temple_l": (0.058, S.Y_GLABELLA + 0.006),
    "temple_r": (-0.058, S.Y_GLABELLA + 0.006),
    "nasal_side_l": (0.0085, S.Y_NASION - 0.020),
    "nasal_side_r": (-0.0085, S.Y_NASION - 0.020),
    "eye_l": (0.5 * (S.X_ENDO + S.X_EXO), S.Y_EYE),
    "eye_r": (-0.5 * (S.X_ENDO + S.X_EXO), S.Y_EYE),
    "mouth": (0.0, S.Y_STOMION),
}


def _jaw_offset(bottom_q: float) -> float:
    """3D distance along the midline from the outline's bottom to the gnathion design height."""
    q = np.linspace(bottom_q, S.Y_GNATHION, 200)
    P = surface2(np.stack([np.zeros_like(q), q], axis=1))
    return float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))


def _jaw_curve(outline_pts: np.ndarray) -> np.ndarray:
    """17 iBUG jaw points: a curve inside the outline, from eye level round the chin.

    Its distance (3D) from the outline is the one that puts iBUG 8 at the gnathion height.
    """
    n = len(outline_pts)
    loop = outline_pts
    nxt = np.roll(loop, -1, axis=0)
    prv = np.roll(loop, 1, axis=0)
    tang = nxt - prv
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    inward = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    eps = 1e-5
    stretch = np.linalg.norm(surface2(loop + eps * inward) - surface2(loop), axis=1) / eps
    off = loop + inward * (_jaw_offset(float(loop[0, 1])) / stretch)[:, None]
    # Keep the part below eye level, walking from the right side (p < 0) round
    # the chin to the left; the loop starts under the chin going toward +p.
    order = np.concatenate([np.arange(n // 2, n), np.arange(0, n // 2 + 1)])
    seq = off[order]
    below = seq[:, 1] < S.Y_EYE - 0.003
    first, last = np.argmax(below), len(below) - np.argmax(below[::-1]) - 1
    seq = seq[first:last + 1]
    # Add the exact ear-level end points, then sample 17 points equally spaced in 3D.
    d3 = np.linalg.norm(np.diff(surface2(seq), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(d3)])
    si = np.linspace(0.0, s[-1], 17)
    pts = np.stack([np.interp(si, s, seq[:, 0]), np.interp(si, s, seq[:, 1])], axis=1)
    pts[8, 0] = 0.0
    return pts


@functools.lru_cache(maxsize=1)
def layout() -> Layout:
    """Sample boundary curves and place landmarks (all as fixed domain points)."""
    outline, eye_r, eye_l, mouth = curves()
    pts, curve, param = [], [], []
    landmarks: dict[str, int] = {}

    def add(p, cid, t):
        pts.append(np.asarray(p, float))
        curve.append(cid)
        param.append(t)
        return len(pts) - 1

    # Outline: spacing from the size field.
    o_pts, o_t = resample_closed(outline, surface2, size_field)
    loops = [[add(p, 0, t) for p, t in zip(o_pts, o_t, strict=True)]]
    landmarks["trichion"] = loops[0][len(o_pts) // 2]
    rims = {}

    # Eyes: each lid equally spaced in 3D, EYE_SEGMENTS segments, canthi shared.
    for cid, (side, fn) in enumerate(((-1, eye_r), (1, eye_l)), start=1):
        up_pts, up_t = resample_open(lambda s, fn=fn: fn(0.5 * s), surface2, EYE_SEGMENTS)
        lo_pts, lo_t = resample_open(lambda s, fn=fn: fn(1.0 - 0.5 * s), surface2, EYE_SEGMENTS)
        up_idx = [add(p, cid, 0.5 * t) for p, t in zip(up_pts, up_t, strict=True)]
        lo_idx = [up_idx[0]]
        lo_idx += [add(p, cid, 1.0 - 0.5 * t)
                   for p, t in zip(lo_pts[1:-1], lo_t[1:-1], strict=True)]
        lo_idx += [up_idx[-1]]
        loops.append(up_idx + lo_idx[-2:0:-1])
        k3 = EYE_SEGMENTS // 3
        sl = "l" if side > 0 else "r"
        # up_idx / lo_idx run from the inner canthus (0) to the outer canthus (-1).
        if side < 0:
            names = {36: up_idx[-1], 37: up_idx[2 * k3], 38: up_idx[k3], 39: up_idx[0],
                     40: lo_idx[k3], 41: lo_idx[2 * k3]}
            rims["eyelid_upper_r"] = up_idx[::-1]
            rims["eyelid_lower_r"] = lo_idx[::-1]
        else:
            names = {42: up_idx[0], 43: up_idx[k3], 44: up_idx[2 * k3], 45: up_idx[-1],
                     46: lo_idx[2 * k3], 47: lo_idx[k3]}
            rims["eyelid_upper_l"] = up_idx
            rims["eyelid_lower_l"] = lo_idx
        for i, v in names.items():
            landmarks[ibug_name(i)] = v
        landmarks[f"palpebrale_superius_{sl}"] = up_idx[4]
        landmarks[f"palpebrale_inferius_{sl}"] = lo_idx[5]

    # Mouth slit: MOUTH_SEGMENTS per lip, corners shared.
    up_pts, up_t = resample_open(lambda s: mouth(0.5 * s), surface2, MOUTH_SEGMENTS)
    lo_pts, lo_t = resample_open(lambda s: mouth(1.0 - 0.5 * s), surface2, MOUTH_SEGMENTS)
    up_idx = [add(p, 3, 0.5 * t) for p, t in zip(up_pts, up_t, strict=True)]
    lo_idx = [up_idx[0]]
    lo_idx += [add(p, 3, 1.0 - 0.5 * t) for p, t in zip(lo_pts[1:-1], lo_t[1:-1], strict=True)]
    lo_idx += [up_idx[-1]]
    loops.append(up_idx + lo_idx[-2:0:-1])
    rims["lip_upper"] = up_idx
    rims["lip_lower"] = lo_idx
    k4 = MOUTH_SEGMENTS // 4
    for i, v in {60: up_idx[0], 61: up_idx[k4], 62: up_idx[2 * k4], 63: up_idx[3 * k4],
                 64: up_idx[-1], 65: lo_idx[3 * k4], 66: lo_idx[2 * k4], 67: lo_idx[k4]}.items():
        landmarks[ibug_name(i)] = v

    # Interior landmarks.
    for k, p in enumerate(_jaw_curve(o_pts)):
        landmarks[ibug_name(k)] = add(p, -1, np.nan)
    ft = _frontal_targets()
    dp = domain_from_frontal([v[0] for v in ft.values()], [v[1] for v in ft.values()])
    for name, p in zip(ft, dp, strict=True):
        landmarks[name] = add(p, -1, np.nan)
    for name, p in _domain_targets().items():
        landmarks[name] = add(p, -1, np.nan)
    # Menton: the lowest point of the chin, where the mask ends under it.
    landmarks["menton"] = loops[0][0]
    # Gonion: the jaw-contour point nearest the angle of the mandible.
    for side, sp in (("l", 1.0), ("r", -1.0)):
        target = np.array([sp * S.R0 * 1.35, -0.060])
        jaw = [landmarks[ibug_name(k)] for k in range(17)]
        d = [np.linalg.norm(pts[j] - target) for j in jaw]
        landmarks[f"gonion_{side}"] = jaw[int(np.argmin(d))]

    return Layout(
        points=np.array(pts),
        curve=np.array(curve, dtype=np.int64),
        param=np.array(param, dtype=float),
        landmarks=landmarks,
        rims={k: np.array(v, dtype=np.int64) for k, v in rims.items()},
        loops=tuple(np.array(lp, dtype=np.int64) for lp in loops),
    )


@functools.lru_cache(maxsize=1)
def template() -> dict[str, np.ndarray]:
    """3D positions (m, face frame) of every named point on the generic face.

    Includes all mesh landmarks and the template-only anchors of ``TEMPLATE_EXTRA_FRONTAL``
    plus ``hinge_l`` / ``hinge_r``, the temporomandibular hinge-axis ends.
    """
    lay = layout()
    p3 = surface2(lay.points)
    out = {name: p3[i] for name, i in lay.landmarks.items()}
    xs = [v[0] for v in TEMPLATE_EXTRA_FRONTAL.values()]
    ys = [v[1] for v in TEMPLATE_EXTRA_FRONTAL.values()]
    for name, x3 in zip(TEMPLATE_EXTRA_FRONTAL, surface2(domain_from_frontal(xs, ys)), strict=True):
        out[name] = x3
    for name, i in IBUG_ALIASES.items():
        out.setdefault(name, out[ibug_name(i)])
    out["hinge_l"] = np.array([S.HINGE_HALF_WIDTH, 0.0, 0.0])
    out["hinge_r"] = np.array([-S.HINGE_HALF_WIDTH, 0.0, 0.0])
    return out
