"""Tests of face import/export and input validation (facejax.mesh.io), and of the previews."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from facejax.errors import FacejaxError
from facejax.mesh.generic import generic_face
from facejax.mesh.io import load_face, load_landmarks, save_face, save_landmarks, save_mesh
from facejax.mesh.landmarks import RIM_KEYS, ibug_name

MM = 1e-3
REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "reference"
MEDIAPIPE_OBJ = REFERENCE / "canonical_face_model.obj"

# The commonly used MediaPipe FaceMesh -> iBUG 68 correspondence (dlib order).
MEDIAPIPE_TO_IBUG68 = [
    127, 234, 93, 132, 58, 136, 150, 176, 152, 400, 379, 365, 288, 361, 323, 454, 356,  # jaw
    70, 63, 105, 66, 107, 336, 296, 334, 293, 300,  # brows
    168, 197, 5, 4, 75, 97, 2, 326, 305,  # nose
    33, 160, 158, 133, 153, 144, 362, 385, 387, 263, 373, 380,  # eyes
    61, 39, 37, 0, 267, 269, 291, 405, 314, 17, 84, 181,  # outer lips
    78, 82, 13, 312, 308, 317, 14, 87,  # inner lips
]


@pytest.fixture(scope="module")
def face0():
    return generic_face(0)


@pytest.fixture()
def saved(tmp_path, face0):
    """The generic level-0 face as an untextured PLY with its landmark file."""
    mesh = tmp_path / "face.ply"
    save_mesh(face0.vertices, face0.faces, mesh)
    lms = save_landmarks(face0.landmarks, tmp_path / "face.landmarks.json")
    return mesh, lms


def _write(tmp_path, vertices, faces, landmarks, name="m.ply"):
    mesh = save_mesh(np.asarray(vertices), np.asarray(faces), tmp_path / name)
    lms = tmp_path / "lm.json"
    lms.write_text(json.dumps({k: int(v) for k, v in landmarks.items()}))
    return mesh, lms


# --- round trips -------------------------------------------------------------------------------


def test_round_trip_obj(tmp_path, face0):
    mesh, lms = save_face(face0, tmp_path / "out" / "generic.obj")
    assert mesh.exists() and lms.exists()
    assert (mesh.parent / "generic.mtl").exists() and (mesh.parent / "generic.png").exists()
    back = load_face(mesh, lms)
    assert back.nvert == face0.nvert and np.array_equal(back.faces, face0.faces)
    assert np.allclose(back.vertices, face0.vertices, atol=1e-6)
    assert np.allclose(back.uv, face0.uv, atol=1e-6)
    assert back.texture.shape == face0.texture.shape
    assert all(back.landmarks[k] == v for k, v in face0.landmarks.items())
    assert np.allclose(back.thickness, face0.thickness, atol=1e-6)
    assert np.allclose(back.mandible, face0.mandible, atol=1e-3)
    assert np.allclose(back.hinge, face0.hinge, atol=1e-6)
    for key in RIM_KEYS:
        assert np.array_equal(back.rims[key], face0.rims[key])
    assert back.name == "generic"


@pytest.mark.parametrize("suffix", [".ply", ".glb", ".stl"])
def test_round_trip_formats(tmp_path, face0, suffix):
    mesh = save_mesh(face0.vertices, face0.faces, tmp_path / f"f{suffix}", uv=face0.uv,
                     texture=face0.texture if suffix == ".glb" else None)
    landmarks = dict(face0.landmarks)
    if suffix == ".stl":
        # STL has no shared vertices: indices count vertices in order of first appearance.
        _, first = np.unique(face0.faces.ravel(), return_index=True)
        rank = np.argsort(np.argsort(first))
        landmarks = {k: int(rank[i]) for k, i in landmarks.items()}
    lms = save_landmarks(landmarks, tmp_path / "lm.json")
    back = load_face(mesh, lms)
    assert back.nvert == face0.nvert  # STL's split vertices are merged back
    ids = face0.ibug68
    assert np.allclose(back.vertices[back.ibug68], face0.vertices[ids], atol=1e-5)


def test_moved_face_is_put_back_into_the_face_frame(tmp_path, face0):
    a = np.deg2rad(30.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    moved = face0.vertices @ R.T + np.array([0.3, -0.1, 0.05])
    mesh, lms = _write(tmp_path, moved, face0.faces, face0.landmarks)
    back = load_face(mesh, lms)
    assert np.allclose(back.vertices, face0.vertices, atol=1e-6)


def test_inward_faces_are_flipped(tmp_path, face0):
    mesh, lms = _write(tmp_path, face0.vertices, face0.faces[:, ::-1], face0.landmarks)
    back = load_face(mesh, lms)
    assert np.array_equal(back.faces, face0.faces[:, ::-1][:, ::-1])


def test_units(tmp_path, face0):
    for unit, factor in (("cm", 100.0), ("mm", 1000.0)):
        mesh, lms = _write(tmp_path, face0.vertices * factor, face0.faces, face0.landmarks,
                           name=f"{unit}.ply")
        with pytest.raises(FacejaxError, match=f"looks like .*--units {unit}"):
            load_face(mesh, lms)
        back = load_face(mesh, lms, units=unit)
        assert np.allclose(back.vertices, face0.vertices, atol=1e-6)
    with pytest.raises(FacejaxError, match="--units cm the face height"):
        load_face(tmp_path / "mm.ply", lms, units="cm")
    with pytest.raises(FacejaxError, match="units 'inch' is not one of"):
        load_face(tmp_path / "mm.ply", lms, units="inch")


def test_landmark_file_forms(tmp_path, face0):
    lm = tmp_path / "a.json"
    ib = [int(face0.landmarks[ibug_name(i)]) for i in range(68)]
    lm.write_text(json.dumps(ib))
    assert load_landmarks(lm)["ibug30"] == ib[30]
    lm.write_text(json.dumps({"30": ib[30], "ibug8": ib[8], "Pronasale": ib[30]}))
    got = load_landmarks(lm)
    assert got == {"ibug30": ib[30], "ibug08": ib[8], "pronasale": ib[30]}


# --- validation errors -------------------------------------------------------------------------


def test_missing_and_unreadable_files(tmp_path, saved):
    mesh, lms = saved
    with pytest.raises(FacejaxError, match="does not exist"):
        load_face(tmp_path / "nope.obj", lms)
    with pytest.raises(FacejaxError, match="landmark file .* does not exist"):
        load_face(mesh, tmp_path / "nope.json")
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"this is not a glb file at all")
    with pytest.raises(FacejaxError, match="cannot read mesh file"):
        load_face(bad, lms)
    with pytest.raises(FacejaxError, match="unsupported format '.xyz'"):
        (tmp_path / "a.xyz").write_text("1 2 3\n")
        load_face(tmp_path / "a.xyz", lms)


def test_not_a_triangle_mesh(tmp_path, saved):
    _, lms = saved
    pts = tmp_path / "points.obj"
    pts.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(FacejaxError, match="not a triangle mesh"):
        load_face(pts, lms)


def test_non_manifold(tmp_path, face0):
    v = np.concatenate([face0.vertices, [[0.0, 0.0, 0.2]]])
    a, b, _ = face0.faces[0]
    f = np.concatenate([face0.faces, [[b, a, len(v) - 1]], [[a, b, len(v) - 1]]])
    mesh, lms = _write(tmp_path, v, f, face0.landmarks)
    with pytest.raises(FacejaxError, match="non-manifold edges"):
        load_face(mesh, lms)


def test_degenerate_faces(tmp_path, face0):
    v = np.concatenate([face0.vertices, [[0.0, 0.0, 0.2], [0.0, 0.0, 0.2 + 1e-20]]])
    f = np.concatenate([face0.faces, [[0, len(v) - 2, len(v) - 1]]])
    mesh, lms = _write(tmp_path, v, f, face0.landmarks)
    with pytest.raises(FacejaxError, match="degenerate"):
        load_face(mesh, lms)


def test_inconsistent_orientation(tmp_path, face0):
    f = face0.faces.copy()
    f[100] = f[100, ::-1]
    mesh, lms = _write(tmp_path, face0.vertices, f, face0.landmarks)
    with pytest.raises(FacejaxError, match="inconsistent face orientation"):
        load_face(mesh, lms)


def test_landmark_errors(tmp_path, saved, face0):
    mesh, lms = saved
    good = json.loads(lms.read_text())
    bad = tmp_path / "bad.json"
    for payload, pattern in (
        ({**good, "ibug30": face0.nvert + 5}, "'ibug30' = .* out of range.*vertices"),
        ({**good, "nose_tip": 3}, "unknown landmark 'nose_tip'"),
        ({**good, "ibug30": "tip"}, "'ibug30' = 'tip' is not a vertex index"),
        ([1, 2, 3], "list of 3 entries"),
    ):
        bad.write_text(json.dumps(payload))
        with pytest.raises(FacejaxError, match=pattern):
            load_face(mesh, bad)
    bad.write_text("{not json")
    with pytest.raises(FacejaxError, match="not valid JSON"):
        load_face(mesh, bad)
    partial = {k: v for k, v in good.items() if k not in ("pronasale", "ibug30", "nasion",
                                                           "ibug27")}
    bad.write_text(json.dumps(partial))
    with pytest.raises(FacejaxError, match="lacks landmarks .*nasion, pronasale"):
        load_face(mesh, bad)


# --- a face nobody here made -------------------------------------------------------------------


@pytest.fixture()
def mediapipe(tmp_path):
    if not MEDIAPIPE_OBJ.exists():
        pytest.skip(f"reference mesh {MEDIAPIPE_OBJ} not available")
    lms = tmp_path / "mediapipe.landmarks.json"
    lms.write_text(json.dumps({str(i): v for i, v in enumerate(MEDIAPIPE_TO_IBUG68)}))
    return MEDIAPIPE_OBJ, lms


def test_mediapipe_face(mediapipe):
    mesh, lms = mediapipe
    with pytest.raises(FacejaxError, match="looks like centimetres; pass --units cm"):
        load_face(mesh, lms)
    face = load_face(mesh, lms, units="cm")
    assert face.nvert == 468 and face.nface == 898
    lm = face.landmarks
    p = face.vertices
    height = np.linalg.norm(p[lm["nasion"]] - p[lm["gnathion"]])
    assert 0.10 < height < 0.14
    assert p[lm["cheilion_l"], 0] > 0 > p[lm["cheilion_r"], 0]
    assert p[lm["pronasale"], 2] >= p[:, 2].max() - 2 * MM
    assert 3 * MM <= face.thickness.min() and face.thickness.max() <= 25 * MM
    assert face.mandible[lm["gnathion"]] > 0.95 and face.mandible[lm["nasion"]] < 0.05
    assert face.mandible[lm["labrale_inferius"]] > 0.8
    assert face.mandible[lm["labrale_superius"]] < 0.2
    # Hinge ends behind the face, about 10 cm apart, at the origin.
    assert np.allclose(face.hinge.mean(axis=0), 0.0, atol=1e-9)
    assert 0.08 < np.linalg.norm(face.hinge[0] - face.hinge[1]) < 0.12
    assert 0.07 < p[lm["stomion"], 2] < 0.10
    # Rims from the closed mouth and eyes: lid and lip margins through the iBUG points.
    assert set(face.rims) == set(RIM_KEYS)
    assert face.rims["lip_upper"][0] == lm["ibug60"] and face.rims["lip_upper"][-1] == lm["ibug64"]
    assert np.allclose(np.linalg.norm(face.langer, axis=1), 1.0)
    assert face.texture.shape == (1024, 1024, 3)  # no texture in the file: the procedural one
    from facejax.mesh.skull import skull_mesh

    bone, faces, is_mand = skull_mesh(face)
    assert is_mand[lm["gnathion"]] and not is_mand[lm["nasion"]]
    fn = [np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
          for x in (bone, face.vertices)]
    assert np.mean(np.sum(fn[0] * fn[1], axis=1) > 0) > 0.98


# --- previews ----------------------------------------------------------------------------------


def test_previews(tmp_path, face0):
    from facejax.mesh.preview import write_previews

    paths = write_previews(face0, tmp_path, dpi=60, maps=True)
    names = {p.name for p in paths}
    assert {"generic-L0_front.png", "generic-L0_profile.png", "generic-L0_maps.png"} <= names
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_unreferenced_vertices_are_dropped(tmp_path, face0):
    v = np.concatenate([[[0.0, 0.0, 0.3]], face0.vertices])
    lm = {k: i + 1 for k, i in face0.landmarks.items()}
    mesh, lms = _write(tmp_path, v, face0.faces + 1, lm)
    back = load_face(mesh, lms)
    assert back.nvert == face0.nvert and back.landmarks == face0.landmarks
    lms.write_text(json.dumps({**lm, "glabella": 0}))
    with pytest.raises(FacejaxError, match="'glabella' = 0 is a vertex no face uses"):
        load_face(mesh, lms)
