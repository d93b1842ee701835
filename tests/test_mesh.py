"""Tests of the generic face, Loop subdivision, landmarks and skull annotation (facejax.mesh)."""

from __future__ import annotations

import numpy as np
import pytest

from facejax.mesh.generic import DEFAULT_LEVEL, generic_face
from facejax.mesh.landmarks import RIM_KEYS, boundary_loops
from facejax.mesh.subdivide import loop_subdivide


@pytest.fixture(scope="module")
def face0():
    return generic_face(0)


@pytest.fixture(scope="module")
def face1():
    return generic_face(DEFAULT_LEVEL)


def test_vertex_counts(face0, face1):
    assert 700 <= face0.nvert <= 1200
    assert 2000 <= face1.nvert <= 8000


def test_all_fields_filled(face1):
    n = face1.nvert
    assert face1.uv.shape == (n, 2)
    assert face1.thickness.shape == (n,)
    assert face1.mandible.shape == (n,)
    assert face1.langer.shape == (n, 3)
    assert face1.hinge.shape == (2, 3)
    assert face1.texture.dtype == np.uint8 and face1.texture.shape == (1024, 1024, 3)
    assert len(face1.ibug68) == 68
    assert set(face1.rims) == set(RIM_KEYS)


def test_holes(face0):
    loops = boundary_loops(face0.faces)
    assert len(loops) == 4  # outline, two eyes, mouth slit


def test_loop_subdivide_keeps_landmarks(face0):
    f1 = loop_subdivide(face0)
    assert f1.nvert > 3 * face0.nvert
    assert f1.landmarks == face0.landmarks
    assert len(boundary_loops(f1.faces)) == 4
