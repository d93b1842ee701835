"""The tracker's shape prior (:mod:`facejax.vision.shape`): interpolation of the model's modes
on its skin, the point Jacobian, and the Gauss–Newton fit recovering a known shape, jaw angle
and head pose from part of the points (the rest predicted).

The model is a small spherical patch with its lower half on the mandible and a random
6-mode basis; the truth is built with the simulator's own jaw rotation and camera projection,
not with the module under test.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from facejax.face.model import _hinge, rotate_about_axis
from facejax.render.camera import Camera, posed_camera, project
from facejax.vision import headpose as hp
from facejax.vision import shape as sh


@pytest.fixture(scope="module")
def patch():
    from conftest import _jaw_patch

    face, model, rb = _jaw_patch(7, nmode=6, seed=1)
    cam = Camera(2000.0, 2000.0, 255.5, 255.5, np.eye(3), [0.0, 0.0, 0.3], 512, 512)
    return face, model, rb, cam


def test_modes_interpolate_on_the_skin(patch):
    face, model, rb, _ = patch
    skin = np.asarray(rb.origin)[: model.nvert]
    a, b = face.faces[0, 0], face.faces[0, 1]
    far = skin[a] + np.array([0.0, 0.0, 0.01])  # 1 cm off the skin
    pts = np.stack([skin[a], skin[b], 0.5 * (skin[a] + skin[b]), far, np.full(3, np.nan)])
    s = sh.shape_model(face.faces, model, rb, pts)
    basis = np.asarray(rb.basis)
    np.testing.assert_allclose(s.modes[0], basis[a], atol=1e-9)
    np.testing.assert_allclose(s.modes[1], basis[b], atol=1e-9)
    np.testing.assert_allclose(s.modes[2], 0.5 * (basis[a] + basis[b]), atol=1e-9)
    np.testing.assert_allclose(s.mean[:3], pts[:3])
    assert np.isnan(s.mean[3:]).all()  # too far from the skin, or unknown: not used
    mand = np.asarray(model.mandible)
    np.testing.assert_allclose(s.mandible[2], 0.5 * (mand[a] + mand[b]), atol=1e-9)
    # LᵀL is the reduced stiffness.
    k = np.linalg.inv(np.asarray(rb.stiffness_inv))
    np.testing.assert_allclose(s.stiffness_sqrt.T @ s.stiffness_sqrt, 0.5 * (k + k.T),
                               rtol=1e-6, atol=1e-6 * np.abs(k).max())


def test_point_jacobian_matches_finite_differences(patch):
    face, model, rb, _ = patch
    s = sh.shape_model(face.faces, model, rb, np.asarray(rb.origin)[: model.nvert])
    rng = np.random.default_rng(2)
    q, jaw = 1e-3 * rng.normal(size=s.rank), 0.2
    J = sh._jacobian_points(s, q, jaw)
    z = np.concatenate([q, [jaw]])
    for k in range(len(z)):
        dz = np.zeros_like(z)
        dz[k] = 1e-6
        fd = (sh.deform(s, *np.split(z + dz, [s.rank])) -
              sh.deform(s, *np.split(z - dz, [s.rank]))) / 2e-6
        np.testing.assert_allclose(J[:, :, k], fd.reshape(J[:, :, k].shape), atol=1e-8)


def _truth(model, rb, cam, q, jaw, pose):
    """Pixels of the patch's skin at modes ``q`` and ``jaw`` under head ``pose`` (6,), built
    with the simulator's rotation and projection."""
    y = np.asarray(rb.origin)[: model.nvert] + np.asarray(rb.basis)[: model.nvert] @ q
    origin, axis = _hinge(model)
    x = rotate_about_axis(jnp.asarray(y), origin, axis, jaw * model.mandible)
    return np.asarray(project(posed_camera(cam, pose[:3], pose[3:]), x))


def test_fit_recovers_shape_jaw_pose_and_held_out_points(patch):
    face, model, rb, cam = patch
    s = sh.shape_model(face.faces, model, rb, np.asarray(rb.origin)[: model.nvert])
    rng = np.random.default_rng(3)
    q_true, jaw_true = 1e-3 * rng.normal(size=s.rank), 0.15
    pose_true = np.array([0.05, -0.08, 0.02, 0.004, -0.003, 0.01])
    uv = _truth(model, rb, cam, q_true, jaw_true, pose_true)
    held = np.zeros(len(uv), bool)
    held[::3] = True
    start = sh.start_fit(s, cam, np.zeros(6))
    # A weak prior (large energy scale): the fit matches the points it is given exactly ...
    fit = sh.fit_shape(s, cam, uv, (~held).astype(float), start, iterations=12, energy=1e3)
    pred = sh.project(s, cam, fit)
    assert np.abs(pred[~held] - uv[~held]).max() < 1e-3  # px
    # ... and predicts the held-out third from them.
    assert np.abs(pred[held] - uv[held]).max() < 1e-2
    np.testing.assert_allclose(sh.head_pose(cam, fit), pose_true, atol=1e-4)  # rad, m
    assert abs(fit.jaw - jaw_true) < 1e-4
    assert np.linalg.norm(fit.q - q_true) < 1e-3 * np.linalg.norm(q_true)
    # A stiff prior (tiny energy scale) keeps the shape at neutral: pose and jaw only.
    stiff = sh.fit_shape(s, cam, uv, np.ones(len(uv)), start, iterations=12, energy=1e-12)
    assert np.linalg.norm(stiff.q) < 1e-3 * np.linalg.norm(q_true)


def test_too_few_points_or_a_bad_step_keep_the_fit(patch):
    face, model, rb, cam = patch
    s = sh.shape_model(face.faces, model, rb, np.asarray(rb.origin)[: model.nvert])
    start = sh.start_fit(s, cam, np.zeros(6))
    uv = sh.project(s, cam, start)
    w = np.zeros(len(uv))
    w[:5] = 1.0
    assert sh.fit_shape(s, cam, uv, w, start) is start
    bad = np.full_like(uv, np.inf)
    assert sh.fit_shape(s, cam, bad, np.ones(len(uv)), start) is start
    rp, tp = hp.head_to_pnp(cam, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(start.rvec_p, rp)
    np.testing.assert_allclose(start.tvec_p, tp)
