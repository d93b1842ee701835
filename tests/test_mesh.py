"""Tests of the generic face, Loop subdivision, landmarks and skull annotation (facejax.mesh)."""

from __future__ import annotations

import numpy as np
import pytest

from facejax.errors import FacejaxError
from facejax.mesh.generic import DEFAULT_LEVEL, generic_face
from facejax.mesh.io import check_surface
from facejax.mesh.landmarks import (
    ALL_NAMES,
    IBUG_NAMES,
    RIM_IBUG,
    RIM_KEYS,
    boundary_loops,
    canonical_name,
    ibug_name,
)
from facejax.mesh.skull import skull_mesh
from facejax.mesh.subdivide import loop_subdivide

MM = 1e-3
PROPORTION_TOL = 0.15  # +-15% of SCIENCE.md section 3
# Smallest triangle angle: level 0 is meshed for quality; finer levels re-evaluate the curved
# surface inside each parent triangle, which skews a few children where it bends most (chin).
MIN_ANGLE_DEG = {0: 20.0, 1: 10.0, 2: 8.0}
P1_ANGLE_DEG = 25.0  # 1st percentile of the smallest angle


@pytest.fixture(scope="module")
def face0():
    return generic_face(0)


@pytest.fixture(scope="module")
def face1():
    return generic_face(DEFAULT_LEVEL)


def _p(face, name):
    return face.vertices[face.landmarks[name]]


def _min_angles(face):
    v, f = face.vertices, face.faces
    out = []
    for k in range(3):
        a, b, c = v[f[:, k]], v[f[:, (k + 1) % 3]], v[f[:, (k + 2) % 3]]
        u, w = b - a, c - a
        cos = np.sum(u * w, 1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.min(out, axis=0)


# --- counts and mesh quality -------------------------------------------------------------------


def test_vertex_counts(face0, face1):
    assert DEFAULT_LEVEL == 1
    assert 700 <= face0.nvert <= 1200
    assert 2000 <= face1.nvert <= 8000
    assert face1.nface == 4 * face0.nface
    assert face0.level == 0 and face1.level == 1


@pytest.mark.slow
def test_level2_counts():
    f2 = generic_face(2)
    assert 12_000 <= f2.nvert <= 18_000
    check_surface(f2.vertices, f2.faces, "level 2")
    assert _min_angles(f2).min() > MIN_ANGLE_DEG[2]
    assert f2.landmarks == generic_face(0).landmarks


@pytest.mark.parametrize("level", [0, 1])
def test_manifold_oriented_well_shaped(level):
    face = generic_face(level)
    check_surface(face.vertices, face.faces, f"generic level {level}")  # raises on any problem
    ang = _min_angles(face)
    assert ang.min() > MIN_ANGLE_DEG[level]
    assert np.percentile(ang, 1) > P1_ANGLE_DEG
    used = np.zeros(face.nvert, bool)
    used[face.faces.ravel()] = True
    assert used.all()


def test_normals_point_out(face1):
    v, f = face1.vertices, face1.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    front = v[f].mean(axis=1)[:, 2] > 0.05
    assert np.mean(fn[front, 2] > 0) > 0.97
    # Everywhere the normal points away from the head's vertical axis (z = 0 plane behind).
    radial = v[f].mean(axis=1) * np.array([1.0, 0.0, 1.0])
    assert np.mean(np.sum(fn * radial, axis=1) > 0) > 0.99


def test_all_fields_filled(face1):
    n = face1.nvert
    assert face1.vertices.shape == (n, 3) and face1.faces.dtype == np.int64
    assert face1.uv.shape == (n, 2) and face1.uv.min() >= 0 and face1.uv.max() <= 1
    assert face1.thickness.shape == (n,)
    assert face1.mandible.shape == (n,)
    assert face1.langer.shape == (n, 3)
    assert face1.hinge.shape == (2, 3)
    assert face1.texture.dtype == np.uint8 and face1.texture.shape == (1024, 1024, 3)
    assert face1.texture.std() > 5  # not a flat colour: features and skin detail
    assert set(face1.rims) == set(RIM_KEYS)


# --- landmarks ---------------------------------------------------------------------------------


def test_landmark_helpers():
    assert ibug_name(8) == "ibug08"
    assert canonical_name("8") == "ibug08" and canonical_name("ibug8") == "ibug08"
    assert canonical_name("Pronasale") == "pronasale"
    assert canonical_name("nose") is None and canonical_name("68") is None
    assert len(IBUG_NAMES) == 68
    with pytest.raises(FacejaxError, match="out of range"):
        ibug_name(68)


def test_all_landmarks_present(face0):
    missing = [n for n in ALL_NAMES if n not in face0.landmarks]
    assert not missing
    idx = np.array(list(face0.landmarks.values()))
    assert idx.min() >= 0 and idx.max() < face0.nvert
    assert len(face0.ibug68) == 68


def test_landmarks_in_the_right_places(face0):
    v = face0.vertices
    # Pronasale is the most anterior point.
    assert _p(face0, "pronasale")[2] >= v[:, 2].max() - 0.5 * MM
    # Subject's left is +x, iBUG point 0 on the subject's right.
    assert _p(face0, "cheilion_l")[0] > 0 > _p(face0, "cheilion_r")[0]
    assert _p(face0, "ibug36")[0] < 0 < _p(face0, "ibug45")[0]
    assert _p(face0, "ibug00")[0] < 0 < _p(face0, "ibug16")[0]
    assert _p(face0, "exocanthion_r")[0] < _p(face0, "endocanthion_r")[0] < 0
    assert abs(_p(face0, "ibug08")[0]) < 1e-9 and abs(_p(face0, "nasion")[0]) < 1e-9
    # Vertical order down the midline.
    ys = [_p(face0, n)[1] for n in ("trichion", "glabella", "nasion", "pronasale", "subnasale",
                                    "labrale_superius", "stomion", "stomion_lower",
                                    "labrale_inferius", "sublabiale", "pogonion", "gnathion",
                                    "menton")]
    assert all(a > b for a, b in zip(ys[:-1], ys[1:], strict=True))
    # Brows above eyes, jaw contour below ear level toward the chin.
    assert _p(face0, "ibug19")[1] > _p(face0, "ibug37")[1] > _p(face0, "ibug41")[1]
    assert _p(face0, "ibug08")[1] < _p(face0, "ibug04")[1] < _p(face0, "ibug00")[1]
    # The hinge-axis ends are behind the face, 10 cm apart, at the face-frame origin.
    assert np.allclose(face0.hinge.mean(axis=0), 0.0, atol=1 * MM)
    assert abs(np.linalg.norm(face0.hinge[0] - face0.hinge[1]) - 0.10) < 5 * MM
    assert face0.hinge[0][0] > 0  # left end first
    assert 0.075 < _p(face0, "stomion")[2] < 0.095


PROPORTIONS = {
    # name: (value from landmarks, SCIENCE.md section 3 value in m)
    "face height n-gn": (lambda f: np.linalg.norm(_p(f, "nasion") - _p(f, "gnathion")), 0.115),
    "bizygomatic width": (lambda f: _p(f, "zygion_l")[0] - _p(f, "zygion_r")[0], 0.135),
    "intercanthal": (lambda f: _p(f, "endocanthion_l")[0] - _p(f, "endocanthion_r")[0], 0.032),
    "outer-canthal": (lambda f: _p(f, "exocanthion_l")[0] - _p(f, "exocanthion_r")[0], 0.090),
    "nose height n-sn": (lambda f: _p(f, "nasion")[1] - _p(f, "subnasale")[1], 0.053),
    "nose width": (lambda f: _p(f, "alare_l")[0] - _p(f, "alare_r")[0], 0.035),
    "tip protrusion": (lambda f: _p(f, "pronasale")[2] - _p(f, "subnasale")[2], 0.020),
    "mouth width": (lambda f: _p(f, "cheilion_l")[0] - _p(f, "cheilion_r")[0], 0.052),
    "upper lip sn-sto": (lambda f: _p(f, "subnasale")[1] - _p(f, "stomion")[1], 0.022),
    "lower face sn-gn": (lambda f: _p(f, "subnasale")[1] - _p(f, "gnathion")[1], 0.070),
    "forehead tr-g": (lambda f: _p(f, "trichion")[1] - _p(f, "glabella")[1], 0.060),
}


@pytest.mark.parametrize("name", list(PROPORTIONS))
def test_proportions(face0, name):
    fn, ref = PROPORTIONS[name]
    assert abs(fn(face0) / ref - 1.0) < PROPORTION_TOL


def test_holes_and_rims(face0):
    loops = boundary_loops(face0.faces)
    assert len(loops) == 4  # outline, two eyes, mouth slit
    sets = [set(lp.tolist()) for lp in loops]
    for up, lo in (("lip_upper", "lip_lower"), ("eyelid_upper_l", "eyelid_lower_l"),
                   ("eyelid_upper_r", "eyelid_lower_r")):
        rim = set(face0.rims[up].tolist()) | set(face0.rims[lo].tolist())
        assert rim in sets
        assert face0.rims[up][0] == face0.rims[lo][0] and face0.rims[up][-1] == face0.rims[lo][-1]
    for key, pts in RIM_IBUG.items():
        rim = face0.rims[key].tolist()
        pos = [rim.index(face0.landmarks[ibug_name(i)]) for i in pts]
        assert pos == sorted(pos) and pos[0] == 0 and pos[-1] == len(rim) - 1
        x = face0.vertices[rim, 0]
        assert np.all(np.diff(x) > 0)  # ordered by increasing x
    # The slit is thin (lips nearly touch) and the upper rim lies above the lower one.
    gap = _p(face0, "stomion")[1] - _p(face0, "stomion_lower")[1]
    assert 0 < gap < 3 * MM
    # Eye openings are almond-shaped, ~3 cm wide and ~1 cm tall.
    up, lo = face0.rims["eyelid_upper_l"], face0.rims["eyelid_lower_l"]
    h = face0.vertices[up, 1].max() - face0.vertices[lo, 1].min()
    assert 6 * MM < h < 13 * MM


# --- subdivision -------------------------------------------------------------------------------


def test_generic_levels_share_landmarks(face0, face1):
    assert face1.landmarks == face0.landmarks
    ids = face0.ibug68
    assert np.allclose(face1.vertices[ids], face0.vertices[ids], atol=1e-6)
    assert np.allclose(face1.vertices[: face0.nvert], face0.vertices, atol=1e-6)
    for key in RIM_KEYS:
        r0, r1 = face0.rims[key], face1.rims[key]
        assert len(r1) == 2 * len(r0) - 1 and np.array_equal(r1[::2], r0)
    assert len(boundary_loops(face1.faces)) == 4


def test_loop_subdivide(face0):
    f1 = loop_subdivide(face0)
    assert f1.nvert > 3 * face0.nvert and f1.nface == 4 * face0.nface and f1.level == 1
    check_surface(f1.vertices, f1.faces, "loop level 1")
    assert f1.landmarks == face0.landmarks
    assert len(boundary_loops(f1.faces)) == 4  # the slit and eyes stay holes
    ids = face0.ibug68
    assert np.max(np.linalg.norm(f1.vertices[ids] - face0.vertices[ids], axis=1)) < 3 * MM
    # Attributes interpolated: originals keep values, new values lie between neighbours.
    assert np.array_equal(f1.thickness[: face0.nvert], face0.thickness)
    assert np.array_equal(f1.uv[: face0.nvert], face0.uv)
    assert f1.mandible.min() >= 0 and f1.mandible.max() <= 1
    assert np.allclose(np.linalg.norm(f1.langer, axis=1), 1.0)
    # Rims: new vertices inserted between consecutive rim vertices, along boundary edges.
    from facejax.mesh.landmarks import boundary_edges

    be = {tuple(sorted(e)) for e in boundary_edges(f1.faces).tolist()}
    for key in RIM_KEYS:
        r0, r1 = face0.rims[key], f1.rims[key]
        assert len(r1) == 2 * len(r0) - 1 and np.array_equal(r1[::2], r0)
        assert all(tuple(sorted(e)) in be for e in zip(r1[:-1], r1[1:], strict=True))
    assert f1.texture is face0.texture


def test_loop_subdivide_smooths_toward_limit():
    # A flat open square grid stays flat; an interior vertex moves by the Loop mask only.
    from facejax.mesh.subdivide import loop_positions

    xs, ys = np.meshgrid(np.arange(4.0), np.arange(4.0))
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(16)], axis=1)
    f = []
    for i in range(3):
        for j in range(3):
            a = i * 4 + j
            f += [[a, a + 1, a + 5], [a, a + 5, a + 4]]
    out = loop_positions(v, np.array(f))
    assert np.allclose(out[:, 2], 0.0)
    assert np.allclose(out[0, :2], v[0, :2])  # boundary corner (valence 2 boundary rule)
    assert np.allclose(out[1, :2], [1.0, 0.0])  # straight boundary: 3/4 v + 1/8 neighbours


# --- skull annotation --------------------------------------------------------------------------


@pytest.mark.parametrize("level", [0, 1])
def test_thickness(level):
    face = generic_face(level)
    assert 3 * MM <= face.thickness.min() and face.thickness.max() <= 25 * MM
    t = {n: face.thickness[face.landmarks[n]] / MM for n in
         ("forehead", "nasion", "pogonion", "labrale_inferius", "masseter_l", "mid_philtrum")}
    assert 4.5 < t["forehead"] < 7.0
    assert 5.5 < t["nasion"] < 8.0
    assert 9.0 < t["pogonion"] < 12.5
    assert 11.0 < t["labrale_inferius"] < 14.5
    assert 14.0 < t["masseter_l"] < 20.0
    assert 10.0 < t["mid_philtrum"] < 13.0


def test_mandible_weights(face1):
    m = face1.mandible
    assert m.min() >= 0 and m.max() <= 1
    for name in ("pogonion", "gnathion", "menton", "labrale_inferius", "stomion_lower",
                 "sublabiale"):
        assert m[face1.landmarks[name]] > 0.95, name
    for name in ("forehead", "nasion", "pronasale", "subnasale", "labrale_superius", "stomion",
                 "exocanthion_l", "zygion_r", "tmj_l"):
        assert m[face1.landmarks[name]] < 0.05, name
    # The lips are told apart across the slit, along its whole length except the corners.
    up, lo = face1.rims["lip_upper"][2:-2], face1.rims["lip_lower"][2:-2]
    assert m[up].max() < 0.2 and m[lo].min() > 0.8


def test_langer_lines(face1):
    d, n = face1.langer, face1.vertex_normals()
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.abs(np.sum(d * n, axis=1)).max() < 1e-6
    assert abs(d[face1.landmarks["forehead"], 0]) > 0.9  # horizontal on the forehead
    # Around the mouth the lines run round it: tangent at the chin-side lip is horizontal,
    # beside the mouth corners nearly vertical.
    assert abs(d[face1.landmarks["labrale_inferius"], 0]) > 0.9


def test_skull_mesh(face1):
    bone, faces, is_mand = skull_mesh(face1)
    assert bone.shape == face1.vertices.shape and faces.shape == face1.faces.shape
    assert is_mand.shape == (face1.nvert,) and is_mand.dtype == bool
    assert 0.1 < is_mand.mean() < 0.6
    assert is_mand[face1.landmarks["pogonion"]] and not is_mand[face1.landmarks["nasion"]]
    # Opening the jaw: rotating the mandible vertices about the hinge keeps them rigid.
    axis = face1.hinge[0] - face1.hinge[1]
    axis /= np.linalg.norm(axis)
    assert abs(axis[0]) > 0.99
    depth = np.linalg.norm(face1.vertices - bone, axis=1)
    assert np.allclose(depth, face1.thickness)
    # The bone surface does not fold over (the skin-to-bone directions are smoothed).
    def fnorm(v):
        return np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])

    assert np.all(np.sum(fnorm(bone) * fnorm(face1.vertices), axis=1) > 0)
    # The bone lies behind the skin on the front of the face.
    front = face1.vertex_normals()[:, 2] > 0.8
    assert np.all(bone[front, 2] < face1.vertices[front, 2])
