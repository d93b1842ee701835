"""Window-averaging stencils of tracked points (:mod:`facejax.fit.stencil`) on the generic face:
weights, the neutral offset, the surface reach (no averaging across the mouth slit), and that
they model what a window tracker reports where the motion field varies across the window."""

from __future__ import annotations

import numpy as np
import pytest

from facejax.fit.stencil import window_stencil
from facejax.mesh import generic_face
from facejax.vision.camera import frontal_camera, project

SIGMA_PX = 5.25  # the default tracker's (window 21 / 4)


@pytest.fixture(scope="module")
def face_pixels():
    face = generic_face(0)
    cam = frontal_camera(384, 384)
    return face, np.asarray(project(cam, face.vertices), np.float64)


def _apply(stencil, x):
    index, weight, offset = stencil
    return np.einsum("nk,nkd->nd", weight, x[index]) + offset


def test_weights_offset_and_a_zero_window(face_pixels):
    face, px = face_pixels
    v = np.asarray(face.ibug68)
    st = window_stencil(face.vertices, face.faces, v, px, SIGMA_PX)
    index, weight, offset = st
    assert np.all(weight >= 0)
    np.testing.assert_allclose(weight.sum(1), 1.0, atol=1e-12)
    assert np.median((weight > 1e-3).sum(1)) >= 6  # a window spans several vertices
    np.testing.assert_allclose(_apply(st, face.vertices), face.vertices[v], atol=1e-12)
    # A rigid translation moves every point by exactly that much (weights sum to one).
    t = np.array([0.001, -0.002, 0.0005])
    np.testing.assert_allclose(_apply(st, face.vertices + t), face.vertices[v] + t, atol=1e-12)
    # No window: each point is its vertex.
    i0, w0, o0 = window_stencil(face.vertices, face.faces, v, px, 0.0)
    np.testing.assert_array_equal(i0[:, 0], v)
    np.testing.assert_array_equal(w0[:, 0], 1.0)
    assert not w0[:, 1:].any() and not o0.any()


def test_windows_do_not_reach_across_the_mouth_slit(face_pixels):
    """At 192 px the mouth is 31 px wide: the path round a mouth corner is within the window's
    reach (6σ), and only the detour test keeps the other lip out (half the weight without)."""
    face, _ = face_pixels
    px = np.asarray(project(frontal_camera(192, 192), face.vertices), np.float64)
    lm = face.landmarks
    upper, lower = lm["ibug62"], lm["ibug66"]  # the inner lip rims, facing across the slit
    index, weight, _ = window_stencil(face.vertices, face.faces, np.array([upper, lower]), px,
                                      SIGMA_PX)
    gap_px = np.linalg.norm(px[upper] - px[lower])
    assert gap_px < 3 * SIGMA_PX  # close enough in the image that a plain window would mix
    y = face.vertices[:, 1]
    slit = 0.5 * (y[upper] + y[lower])
    support = [index[k][weight[k] > 1e-6] for k in range(2)]
    assert len(support[0]) > 5 and len(support[1]) > 5
    assert np.all(y[support[0]] > slit - 1e-4)  # the upper rim's window stays on the upper lip
    assert np.all(y[support[1]] < slit + 1e-4)


def test_a_window_reports_the_weighted_mean_of_a_varying_motion(face_pixels):
    """A motion that varies across the window (a bump peaking at the point): the stencil
    reports less than the vertex moves, as much as a Gaussian window average of the same field
    sampled densely over the image."""
    face, px = face_pixels
    v = face.landmarks["ibug19"]  # mid brow
    centre = face.vertices[v]
    width = 0.006  # m: a bump about as wide as the window
    bump = np.exp(-np.sum((face.vertices - centre) ** 2, 1) / (2 * width**2))
    motion = bump[:, None] * np.array([0.0, 0.002, 0.0])
    st = window_stencil(face.vertices, face.faces, np.array([v]), px, SIGMA_PX)
    reported = (_apply(st, face.vertices + motion) - face.vertices[v])[0, 1]
    assert 0.3 * 0.002 < reported < 0.95 * 0.002
    # The same average by dense sampling of the triangles near the point in the image.
    from facejax.fit.stencil import _BARY

    tri = face.faces[np.all(np.linalg.norm(px[face.faces] - px[v], axis=2) < 4 * SIGMA_PX, 1)]
    sp = np.einsum("sc,fck->fsk", _BARY, px[tri]).reshape(-1, 2)
    sm = np.einsum("sc,fc->fs", _BARY, motion[tri, 1]).ravel()
    g = np.exp(-np.sum((sp - px[v]) ** 2, 1) / (2 * SIGMA_PX**2))
    assert reported == pytest.approx(float(g @ sm / g.sum()), rel=0.05)
