"""The 35 facial muscles: names, kinds, bones and where they sit, placed from landmarks (numpy).

SCIENCE.md §2: 17 bilateral pairs plus orbicularis oris, as Waters' linear, sphincter and sheet
muscles. Each muscle is written once for the subject's left side (+x) in terms of landmark
positions; the right side is the same rule on the mirrored landmarks (``_l`` ↔ ``_r``, iBUG
points by their mirror partner), so the musculature is symmetric whenever the face is.

A muscle's geometry is:

- an **insertion region**: a centre point on the skin, a radius, and an optional side
  restriction (upper lip only, lower lip only, above the eye, ...) so that a region never leaks
  across the mouth slit or an eye opening; weights fall off smoothly (cos²) from the centre;
- an **attachment**: for a linear muscle a bone point the fibres pull toward; for a sheet muscle a
  direction (parallel fibres); for a sphincter a centre and the two semi-axes of its ellipse.

Maximal forces (``fmax``, N) are of the order of PCSA × 30 N/cm² for the larger muscles
(zygomaticus major ~0.5 cm², 18 N) and scaled with muscle size for the others; they are
calibrated against the lattice so that a full activation gives the displacements of a strong
expression (mouth corner ~8 mm for zygomaticus major, brows ~5 mm for frontalis), and the
``fmax_scale`` of :func:`facejax.muscles.facial.build_muscles` scales them all.

Positions are built from landmarks only, scaled by the face's size (outer-canthal width relative
to the generic 9 cm), so the same rules place the musculature on any face that
:func:`facejax.mesh.skull.annotate_face` has put into the face frame.

Anatomical sources for origins and insertions: Gray's Anatomy (41st ed.), ch. 29 (face); the
attachment points are the bony origins named there (zygomatic bone for the zygomatici, canine
fossa for levator anguli oris, oblique line of the mandible for the depressors, incisive fossa for
mentalis, infraorbital margin for levator labii superioris, frontal process of the maxilla for
levator labii superioris alaeque nasi, medial supraorbital margin for the corrugator, nasal bone
for procerus, galea aponeurotica for frontalis, orbital roof for levator palpebrae).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import numpy as np

from facejax.errors import FacejaxError
from facejax.mesh.facemesh import FaceMesh
from facejax.mesh.layout import template

GENERIC_OUTER_CANTHAL = 0.09  # m, SCIENCE.md §3

# The 17 bilateral muscles in anatomical order (forehead → chin), then the single sphincter.
BILATERAL = (
    "frontalis_medialis",
    "frontalis_lateralis",
    "corrugator_supercilii",
    "procerus",
    "orbicularis_oculi",
    "levator_palpebrae_superioris",
    "levator_labii_superioris_alaeque_nasi",
    "levator_labii_superioris",
    "zygomaticus_minor",
    "zygomaticus_major",
    "levator_anguli_oris",
    "risorius",
    "buccinator",
    "depressor_anguli_oris",
    "depressor_labii_inferioris",
    "mentalis",
    "nasalis",
)
MUSCLE_NAMES: tuple[str, ...] = tuple(
    f"{m}_{s}" for m in BILATERAL for s in ("l", "r")
) + ("orbicularis_oris",)
NMUSCLE = len(MUSCLE_NAMES)

_IBUG_MIRROR = {
    **{i: 16 - i for i in range(17)},
    **{17 + i: 26 - i for i in range(10)},
    27: 27, 28: 28, 29: 29, 30: 30, 31: 35, 32: 34, 33: 33, 34: 32, 35: 31,
    36: 45, 37: 44, 38: 43, 39: 42, 40: 47, 41: 46, 42: 39, 43: 38, 44: 37, 45: 36, 46: 41, 47: 40,
    48: 54, 49: 53, 50: 52, 51: 51, 52: 50, 53: 49, 54: 48, 55: 59, 56: 58, 57: 57, 58: 56, 59: 55,
    60: 64, 61: 63, 62: 62, 63: 61, 64: 60, 65: 67, 66: 66, 67: 65,
}


@dataclasses.dataclass(frozen=True)
class MuscleGeometry:
    """Where one muscle sits on one face (face frame, m).

    kind: "linear" | "sheet" | "sphincter".
    bone: "cranium" | "maxilla" | "mandible" (what the attachment moves with).
    centre: (3,) insertion centre on the skin (the ellipse centre for a sphincter).
    radius: insertion radius, m (for a sphincter, the outer elliptical radius in units of the
      semi-axes).
    attachment: (3,) bone point (linear), or the far end of the parallel fibres seen from the
      centre (sheet); unused for a sphincter.
    axes: (2,) sphincter semi-axes along x and y, m.
    side: a predicate on (points (n, 3), mandible weights (n,)) -> bool (n,) restricting the
      insertion region, or None.
    fmax: N, force at full activation and optimal length.
    """

    name: str
    kind: str
    bone: str
    centre: np.ndarray
    radius: float
    attachment: np.ndarray
    axes: np.ndarray
    side: Callable | None
    fmax: float


@functools.lru_cache(maxsize=1)
def _unsided_template_names() -> frozenset[str]:
    return frozenset(k for k in template() if not k.endswith(("_l", "_r")))


class _Landmarks:
    """Landmark positions for one side: ``p("cheilion")`` is cheilion_l on the left side."""

    def __init__(self, face: FaceMesh, side: str):
        self.face, self.side = face, side
        self.sign = 1.0 if side == "l" else -1.0
        lm = face.landmarks
        need = ("exocanthion_l", "exocanthion_r")
        missing = [n for n in need if n not in lm]
        if missing:
            raise FacejaxError(f"muscle placement needs landmarks {', '.join(missing)}")
        v = face.vertices
        self.scale = float(np.linalg.norm(v[lm["exocanthion_l"]] - v[lm["exocanthion_r"]])
                           / GENERIC_OUTER_CANTHAL)

    def p(self, name: str) -> np.ndarray:
        lm, v = self.face.landmarks, self.face.vertices
        if name.startswith("ibug"):
            i = int(name[4:])
            key = f"ibug{(i if self.side == 'l' else _IBUG_MIRROR[i]):02d}"
        elif name in lm or name in _unsided_template_names():
            key = name
        else:
            key = f"{name}_{self.side}"
        if key in lm:
            return np.asarray(v[lm[key]], np.float64)
        # A mask cut tighter than the generic face (no zygion, no trichion): the generic
        # template's point at this face's scale, in the same face frame.

        tmpl = template()
        if key not in tmpl:
            raise FacejaxError(f"muscle placement needs landmark '{key}', which this face lacks")
        return self.scale * np.asarray(tmpl[key], np.float64)

    def mm(self, dx=0.0, dy=0.0, dz=0.0) -> np.ndarray:
        """An offset in face-size-scaled millimetres, x mirrored on the right side."""
        return 1e-3 * self.scale * np.array([self.sign * dx, dy, dz])

    def bone_under(self, point: np.ndarray, deeper_mm: float = 0.0,
                   depth_fraction: float = 1.0) -> np.ndarray:
        """The skull point under the skin at ``point``'s frontal (x, y) position.

        The facial mask is a height field over (x, y), so the frontal projection names the skin
        point without the bias toward the nose that a 3D nearest point would have. Skin
        position, tissue thickness and bone direction are interpolated from the nearest
        vertices (inverse-distance weights), so the attachment moves smoothly with the
        landmarks and does not depend on where the mesh happens to have a vertex.
        ``depth_fraction < 1`` stops short of the bone (a fascia attachment); ``deeper_mm``
        goes past it.
        """
        face = self.face
        d = np.linalg.norm(face.vertices[:, :2] - point[:2], axis=1)
        k = np.argsort(d)[:6]
        w = 1.0 / (d[k] + 1e-4 * self.scale) ** 2
        w /= w.sum()
        skin = w @ face.vertices[k]
        normal = w @ face.bone_normals[k]
        normal /= np.linalg.norm(normal)
        depth = depth_fraction * (w @ face.thickness[k]) + 1e-3 * self.scale * deeper_mm
        return skin - depth * normal


def _above(y):
    return lambda pts, mand: pts[:, 1] > y


def _upper_lip(pts, mand):
    return mand < 0.5


def _lower_lip(pts, mand):
    return mand >= 0.5


def _bilateral(face: FaceMesh, muscle: str, side: str) -> MuscleGeometry:
    L = _Landmarks(face, side)
    p, mm, bone = L.p, L.mm, L.bone_under
    s = L.scale
    eye = np.mean([p(f"ibug{i}") for i in range(42, 48)], axis=0)
    brow_y = np.mean([p(f"ibug{i}") for i in range(22, 27)], axis=0)[1]
    corner = p("cheilion")
    none = np.zeros(3)
    ax0 = np.zeros(2)

    def linear(centre, radius_mm, attach, bone_name, fmax, side_fn=None):
        return MuscleGeometry(f"{muscle}_{side}", "linear", bone_name, centre, 1e-3 * s * radius_mm,
                              attach, ax0, side_fn, fmax)

    if muscle in ("frontalis_medialis", "frontalis_lateralis"):
        i, j = (22, 23) if muscle == "frontalis_medialis" else (24, 25)
        centre = 0.5 * (p(f"ibug{i}") + p(f"ibug{j}")) + mm(dy=7.0)
        top = bone(np.array([centre[0], p("trichion")[1], 0.0]), depth_fraction=0.0)
        up = top - centre
        attach = centre + 60e-3 * s * up / np.linalg.norm(up)
        return MuscleGeometry(f"{muscle}_{side}", "sheet", "cranium", centre, 16e-3 * s, attach,
                              ax0, _above(brow_y - 3e-3 * s), 9.0)
    if muscle == "corrugator_supercilii":
        centre = 0.5 * (p("ibug23") + p("ibug24")) + mm(dy=2.0)
        attach = bone(p("nasion") + mm(dx=7.0, dy=4.0), deeper_mm=2.0)
        return linear(centre, 11.0, attach, "cranium", 7.5, _above(eye[1] + 6e-3 * s))
    if muscle == "procerus":
        centre = p("glabella") + mm(dx=4.0, dy=-2.0)
        attach = bone(p("ibug28") + mm(dx=3.0), deeper_mm=1.0)
        return linear(centre, 9.0, attach, "cranium", 4.5, _above(eye[1] + 4e-3 * s))
    if muscle == "orbicularis_oculi":
        half_w = 0.5 * np.linalg.norm(p("ibug45") - p("ibug42"))
        axes = np.array([1.15 * half_w, 0.85 * half_w])
        return MuscleGeometry(f"{muscle}_{side}", "sphincter", "cranium", eye, 1.9, none, axes,
                              None, 6.0)
    if muscle == "levator_palpebrae_superioris":
        centre = p("palpebrale_superius") + mm(dy=2.5)
        attach = eye + mm(dy=22.0, dz=-20.0)  # up under the orbital roof, and back
        return linear(centre, 8.0, attach, "cranium", 3.0, _above(eye[1] + 2e-3 * s))
    if muscle == "levator_labii_superioris_alaeque_nasi":
        centre = 0.5 * (p("alare") + p("crista_philtri")) + mm(dx=1.0, dy=-1.0)
        attach = bone(0.5 * (p("endocanthion") + p("nasion")) + mm(dy=-6.0), deeper_mm=1.0)
        return linear(centre, 8.0, attach, "maxilla", 7.5, _upper_lip)
    if muscle == "levator_labii_superioris":
        centre = p("ibug52") + mm(dy=2.0)
        attach = bone(p("infraorbital") + mm(dy=-3.0), deeper_mm=1.0)
        return linear(centre, 9.0, attach, "maxilla", 9.0, _upper_lip)
    if muscle == "zygomaticus_minor":
        centre = 0.5 * (p("ibug53") + corner) + mm(dy=3.0)
        attach = bone(p("malar") + mm(dy=-2.0), deeper_mm=1.0)
        return linear(centre, 8.0, attach, "cranium", 7.5, _upper_lip)
    if muscle == "zygomaticus_major":
        centre = corner + mm(dx=3.0)
        attach = bone(0.5 * (p("zygion") + p("malar")), deeper_mm=1.0)
        return linear(centre, 10.0, attach, "cranium", 18.0)
    if muscle == "levator_anguli_oris":
        centre = corner + mm(dx=1.0, dy=4.0)
        target = np.array([0.8 * corner[0], p("infraorbital")[1] - 13e-3 * s, corner[2]])
        return linear(centre, 8.0, bone(target, deeper_mm=2.0), "maxilla", 9.0)
    if muscle == "risorius":
        centre = corner + mm(dx=2.0)
        # the parotid-masseteric fascia, not bone: halfway down the tissue over the masseter
        attach = bone(p("masseter") + mm(dy=10.0), depth_fraction=0.5)
        return linear(centre, 8.0, attach, "cranium", 9.0)
    if muscle == "buccinator":
        centre = corner + mm(dx=1.0)
        attach = bone(corner + mm(dx=20.0, dz=-15.0), deeper_mm=4.0)
        return linear(centre, 7.0, attach, "maxilla", 9.0)
    if muscle == "depressor_anguli_oris":
        centre = corner + mm(dx=1.0, dy=-3.0)
        attach = bone(np.array([corner[0], p("gnathion")[1], corner[2]]) + mm(dx=14.0, dy=10.0),
                      deeper_mm=1.0)
        return linear(centre, 8.0, attach, "mandible", 12.0)
    if muscle == "depressor_labii_inferioris":
        centre = p("ibug56") + mm(dy=-2.0)
        attach = bone(np.array([centre[0], p("sublabiale")[1], centre[2]]) + mm(dx=3.0, dy=-14.0),
                      deeper_mm=1.0)
        return linear(centre, 8.0, attach, "mandible", 9.0, _lower_lip)
    if muscle == "mentalis":
        centre = p("pogonion") + mm(dx=7.0, dy=1.0)
        attach = bone(p("sublabiale") + mm(dx=5.0, dy=-1.0), deeper_mm=3.0)
        return linear(centre, 9.0, attach, "mandible", 9.0, _lower_lip)
    if muscle == "nasalis":
        centre = 0.5 * (p("ibug29") + p("ibug30")) + mm(dx=6.0)
        attach = bone(p("alare") + mm(dx=8.0, dy=2.0), deeper_mm=1.0)
        return linear(centre, 6.0, attach, "maxilla", 3.0, _upper_lip)
    raise KeyError(muscle)


def orbicularis_oris(face: FaceMesh) -> MuscleGeometry:
    """The lip sphincter: an ellipse through the mouth corners, centred between them."""
    L = _Landmarks(face, "l")
    left, right = L.p("cheilion_l"), L.p("cheilion_r")
    centre = 0.5 * (left + right)
    centre[1] = 0.5 * (L.p("ibug62")[1] + L.p("ibug66")[1])
    half_w = 0.5 * np.linalg.norm(left - right)
    axes = np.array([1.1 * half_w, 0.55 * half_w])
    return MuscleGeometry("orbicularis_oris", "sphincter", "maxilla", centre, 1.8, np.zeros(3),
                          axes, None, 18.0)


def place_muscles(face: FaceMesh) -> list[MuscleGeometry]:
    """Geometry of all 35 muscles on ``face``, in :data:`MUSCLE_NAMES` order."""
    out = [_bilateral(face, m, s) for m in BILATERAL for s in ("l", "r")]
    out.append(orbicularis_oris(face))
    assert tuple(g.name for g in out) == MUSCLE_NAMES
    return out
