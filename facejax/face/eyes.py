"""Eyes and eyelids: eyeballs behind the eye openings, gaze, and how the lids close (numpy).

**Eyelids.** A closing lid slides over the eyeball: the deep (bone-side) nodes of the lid's
tissue columns ride on the globe, and the lid's tissue is carried by its stiff tarsal plate. So
``eyelid_close = c`` moves the bone nodes under each lid by ``c · shift`` and pulls the lid's
tissue nodes toward ``rest + c · shift`` with a stiffness ``c · lid_k``
(:func:`facejax.face.model.eyelid_energy`), where ``shift`` carries
the upper-lid margin down to a meeting line a fifth of the way up the opening and the lower-lid
margin up to it, fading smoothly (cos²) to zero at the lid crease above and the lid-cheek
junction below. The shift follows the margins' 3D curves, so the closed lid keeps the globe's
curvature. The levator palpebrae and orbicularis oculi muscles act on the same lids by forces.

**Eyes.** Spheres sized and placed from the canthi (the globe's radius ≈ 0.38 × the palpebral
fissure's width, its centre 0.9 r behind the fissure), with iris and pupil facing the gaze
direction ``(sin yaw cos pitch, sin pitch, cos yaw cos pitch)`` (yaw toward the subject's left).
"""

from __future__ import annotations

import numpy as np

from facejax.mesh.facemesh import FaceMesh

MEETING_FRACTION = 0.2  # where the lids meet, as a fraction of the opening from the lower margin
UPPER_LID_HEIGHT = 0.010  # m (generic face), margin → crease
LOWER_LID_HEIGHT = 0.006  # m, margin → lid-cheek junction
SIDES = ("l", "r")


def _rim_curve(face: FaceMesh, key: str):
    idx = face.rims[key]
    p = face.vertices[idx]
    order = np.argsort(p[:, 0])
    return p[order]


def _interp(curve: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(x, curve[:, 0], curve[:, k]) for k in range(3)], axis=1)


def eyelid_shift(face: FaceMesh) -> np.ndarray:
    """(2, nvert, 3) m: bone-node displacement of each column at full closure, eyes (l, r).

    Zero for an eye whose rims the face lacks (and so for a mesh without eye openings).
    """
    v = face.vertices
    out = np.zeros((2, face.nvert, 3))
    scale = _face_scale(face)
    for e, side in enumerate(SIDES):
        up_key, lo_key = f"eyelid_upper_{side}", f"eyelid_lower_{side}"
        if up_key not in face.rims or lo_key not in face.rims:
            continue
        upper, lower = _rim_curve(face, up_key), _rim_curve(face, lo_key)
        x0, x1 = upper[0, 0], upper[-1, 0]
        inside = (v[:, 0] > x0) & (v[:, 0] < x1)
        xs = np.clip(v[:, 0], x0, x1)
        up, lo = _interp(upper, xs), _interp(lower, xs)
        meet = lo + MEETING_FRACTION * (up - lo)
        h_up, h_lo = UPPER_LID_HEIGHT * scale, LOWER_LID_HEIGHT * scale
        above = (v[:, 1] - up[:, 1]) / h_up
        below = (lo[:, 1] - v[:, 1]) / h_lo
        near = np.abs(v[:, 2] - up[:, 2]) < 0.015 * scale  # not the far side of the head
        w_up = np.where(inside & near & (above > -0.05) & (above < 1.0),
                        np.cos(0.5 * np.pi * np.clip(above, 0.0, 1.0)) ** 2, 0.0)
        w_lo = np.where(inside & near & (below > -0.05) & (below < 1.0),
                        np.cos(0.5 * np.pi * np.clip(below, 0.0, 1.0)) ** 2, 0.0)
        out[e] = w_up[:, None] * (meet - up) + w_lo[:, None] * (meet - lo)
    return out


def _face_scale(face: FaceMesh) -> float:
    lm, v = face.landmarks, face.vertices
    if "exocanthion_l" in lm and "exocanthion_r" in lm:
        return float(np.linalg.norm(v[lm["exocanthion_l"]] - v[lm["exocanthion_r"]]) / 0.09)
    return 1.0


def eye_geometry(face: FaceMesh) -> tuple[np.ndarray, np.ndarray]:
    """Eyeball centres (2, 3) m and radii (2,) m, eyes (l, r), from the canthi."""
    lm, v = face.landmarks, face.vertices
    centres, radii = [], []
    for side in SIDES:
        a, b = v[lm[f"endocanthion_{side}"]], v[lm[f"exocanthion_{side}"]]
        r = 0.38 * float(np.linalg.norm(a - b))
        # set back far enough to stay behind the lids at the outer corner, where the face
        # curves away
        centres.append(0.5 * (a + b) - np.array([0.0, 0.0, 0.9 * r]))
        radii.append(r)
    return np.array(centres), np.array(radii)


def gaze_direction(yaw: float, pitch: float) -> np.ndarray:
    """(3,) unit gaze direction in the face frame for yaw/pitch in radians."""
    return np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])


def pupil_centres(face: FaceMesh, yaw: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """(2, 3) m: the centre of each pupil on its eyeball's surface (a trackable feature)."""
    c, r = eye_geometry(face)
    return c + r[:, None] * gaze_direction(yaw, pitch)
