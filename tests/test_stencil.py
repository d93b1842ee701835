"""Window-averaging stencils of tracked points (:mod:`facejax.fit.stencil`) on the generic face:
weights, the neutral offset, the surface reach (no averaging across the mouth slit), and that
they model what a window tracker reports where the motion field varies across the window."""

from __future__ import annotations

import numpy as np
import pytest

from facejax.fit.stencil import window_stencil
from facejax.mesh import generic_face
from facejax.render.camera import frontal_camera, project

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
    """At 192 px the mouth is 31 px wide, so the path round a mouth corner is within a window's
    reach (6σ): only the detour test keeps the other lip out of the windows of the points on
    the lips (without it up to 6 % of a lip point's weight comes from the other lip, measured).
    Skin beside a mouth corner, above or below the lips, reaches round the commissure where the
    lips join, and so does the tracker's template there."""
    from matplotlib.path import Path

    from facejax.vision.points import default_landmark_vertices

    face, _ = face_pixels
    V = face.vertices
    px = np.asarray(project(frontal_camera(192, 192), V), np.float64)
    lm = face.landmarks
    pts = np.asarray(default_landmark_vertices(face))
    y = V[:, 1]
    slit = 0.5 * (y[lm["ibug62"]] + y[lm["ibug66"]])
    half = 0.5 * abs(V[lm["ibug54"], 0] - V[lm["ibug48"], 0])
    front = V[:, 2] > V[lm["ibug62"], 2] - 0.01
    mouth = (np.abs(V[:, 0]) < half) & (np.abs(y - slit) < 0.02) & front  # the lips
    index, weight, _ = window_stencil(V, face.faces, pts, px, SIGMA_PX)
    outline = Path(V[np.asarray(face.ibug68)[48:60], :2])  # the lips' outer contour
    on_lips = outline.contains_points(V[pts, :2], radius=-0.002) | outline.contains_points(
        V[pts, :2], radius=0.002)  # within 2 mm of it (the sign of radius follows its turn)
    lips = [k for k, v in enumerate(pts) if mouth[v] and on_lips[k]]
    assert len(lips) > 10
    averaged = 0
    for k in lips:
        other = mouth[index[k]] & ((y[index[k]] > slit) != (y[pts[k]] > slit))
        assert float((weight[k] * other).sum()) == 0.0, pts[k]
        averaged += int((weight[k] > 1e-6).sum() > 1)
    assert averaged >= 3  # some lip points are averaged (the rest sit on the rim)


def test_points_on_an_open_rim_stay_their_vertex(face_pixels):
    """The inner lip rims (iBUG 60-67) lie on the mouth slit's edge, where the tracker masks
    its template: they keep vertex semantics; the outer lip points (48-59) are averaged."""
    face, px = face_pixels
    inner = np.asarray(face.ibug68)[60:68]
    index, weight, offset = window_stencil(face.vertices, face.faces, inner, px, SIGMA_PX)
    np.testing.assert_array_equal(index[:, 0], inner)
    np.testing.assert_array_equal(weight[:, 0], 1.0)
    assert not offset.any()
    mid_brow = np.array([face.landmarks["ibug19"], face.landmarks["ibug24"]])
    _, w, _ = window_stencil(face.vertices, face.faces, mid_brow, px, SIGMA_PX)
    assert np.all(w[:, 0] < 0.5)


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
