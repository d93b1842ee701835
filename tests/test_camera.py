"""Camera model: OpenCV agreement, Rodrigues gradients at the identity, look-at, JSON."""

import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.errors import FacejaxError
from facejax.render.camera import (
    Camera,
    apply_pose,
    camera_from_json,
    camera_to_json,
    frontal_camera,
    head_pose_transform,
    look_at,
    orbit_camera,
    posed_camera,
    project,
    rodrigues,
    to_camera,
)

PIXEL_TOL = 1e-6  # px, float64 projections against OpenCV's
ROT_TOL = 1e-9  # float64 rotation entries against cv2.Rodrigues


def random_camera(rng) -> tuple[Camera, np.ndarray, np.ndarray, np.ndarray]:
    rvec = rng.normal(size=3)
    tvec = np.array([0.05, -0.02, 0.7]) + 0.02 * rng.normal(size=3)
    K = np.array([[900.0, 0, 300.5], [0, 880.0, 250.25], [0, 0, 1]])
    R, _ = cv2.Rodrigues(rvec)
    cam = Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], R, tvec, 640, 480)
    return cam, rvec, tvec, K


def test_project_matches_cv2_project_points():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(3):
            cam, rvec, tvec, K = random_camera(rng)
            pts = 0.1 * rng.normal(size=(50, 3))
            ref, _ = cv2.projectPoints(pts, rvec, tvec, K, np.zeros(5))
            got = np.asarray(project(cam, pts))
            np.testing.assert_allclose(got, ref[:, 0], atol=PIXEL_TOL)
            # batch shapes are kept
            assert project(cam, pts.reshape(5, 10, 3)).shape == (5, 10, 2)


def test_rodrigues_matches_cv2():
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        vecs = [rng.normal(size=3) * s for s in (1e-7, 1e-3, 0.3, 1.0, 3.0)]
        vecs.append(np.array([np.pi - 1e-6, 0, 0]))
        for r in vecs:
            ref, _ = cv2.Rodrigues(r)
            np.testing.assert_allclose(np.asarray(rodrigues(r)), ref, atol=ROT_TOL)
        batch = rng.normal(size=(4, 3))
        got = np.asarray(rodrigues(batch))
        for r, g in zip(batch, got, strict=True):
            np.testing.assert_allclose(g, cv2.Rodrigues(r)[0], atol=ROT_TOL)
        assert np.array_equal(np.asarray(rodrigues(np.zeros(3))), np.eye(3))


def test_rodrigues_float32_is_accurate_near_zero():
    for s in (1e-4, 1e-2, 0.5):
        r = np.array([s, -0.5 * s, 0.25 * s], np.float32)
        got = np.asarray(rodrigues(jnp.asarray(r)))
        np.testing.assert_allclose(got, cv2.Rodrigues(r.astype(np.float64))[0], atol=2e-7)


def test_rodrigues_gradients_finite_at_zero():
    with jax.enable_x64(True):
        f = jax.jit(rodrigues)  # eager second-order checks dispatch thousands of tiny ops
        for r0 in (np.zeros(3), np.array([1e-6, 0.0, 0.0]), np.array([0.3, -0.2, 0.9])):
            check_grads(f, (r0,), order=2, modes=("fwd", "rev"), eps=1e-4)
            g = jax.jacrev(f)(jnp.asarray(r0))
            assert np.all(np.isfinite(np.asarray(g)))
        # d R / d r at 0 is the cross-product generator: dR[:, :, k] = [e_k]x
        J = np.asarray(jax.jacfwd(rodrigues)(jnp.zeros(3)))
        generators = [
            [[0, 0, 0], [0, 0, -1], [0, 1, 0]],
            [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
            [[0, -1, 0], [1, 0, 0], [0, 0, 0]],
        ]
        for k in range(3):
            np.testing.assert_allclose(J[:, :, k], generators[k], atol=1e-12)


def test_project_gradients_wrt_camera_and_points():
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        cam, *_ = random_camera(rng)
        pts = jnp.asarray(0.05 * rng.normal(size=(6, 3)))
        check_grads(jax.jit(lambda p: project(cam, p)), (pts,), order=1, modes=("fwd", "rev"))

        def f(fx, rvec):
            c = Camera(fx, cam.fy, cam.cx, cam.cy, rodrigues(rvec), cam.t, 640, 480)
            return project(c, pts)

        check_grads(jax.jit(f), (jnp.asarray(900.0), jnp.asarray([0.1, 0.2, -0.1])), order=1)


def test_frontal_camera_orientation():
    cam = frontal_camera(512, 384)
    c = np.array([(512 - 1) / 2, (384 - 1) / 2])
    target = np.array([0.0, 0.0, 0.08])
    np.testing.assert_allclose(np.asarray(project(cam, target)), c, atol=1e-3)
    left = np.asarray(project(cam, target + [0.05, 0, 0]))  # subject's left, +x
    up = np.asarray(project(cam, target + [0, 0.05, 0]))
    assert left[0] > c[0] + 10  # appears on the image's right: we face the subject
    assert up[1] < c[1] - 10  # image v grows downward
    assert float(to_camera(cam, target)[2]) == pytest.approx(0.6, abs=1e-6)
    np.testing.assert_allclose(np.asarray(cam.center), [0, 0, 0.68], atol=1e-6)
    R = np.asarray(cam.R)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)


def test_orbit_profile_sees_the_nose_on_the_left():
    cam = orbit_camera(256, 256, azimuth_deg=90.0)  # on the subject's left
    np.testing.assert_allclose(np.asarray(cam.center), [0.6, 0, 0.08], atol=1e-6)
    nose = np.asarray(project(cam, [0.0, 0.0, 0.12]))
    back = np.asarray(project(cam, [0.0, 0.0, 0.02]))
    assert nose[0] < back[0]


def test_look_at_maps_eye_to_origin_and_target_to_axis():
    R, t = look_at([0.3, 0.2, 0.5], [0.0, 0.0, 0.1])
    R, t = np.asarray(R), np.asarray(t)
    np.testing.assert_allclose(R @ [0.3, 0.2, 0.5] + t, 0, atol=1e-6)
    pc = R @ [0.0, 0.0, 0.1] + t
    np.testing.assert_allclose(pc[:2], 0, atol=1e-6)
    assert pc[2] > 0


def test_head_pose_and_posed_camera_agree():
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        rvec, tvec = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.01
        R, t = head_pose_transform(rvec, tvec)
        np.testing.assert_allclose(np.asarray(R), cv2.Rodrigues(rvec)[0], atol=ROT_TOL)
        pts = rng.normal(size=(10, 3)) * 0.05
        moved = np.asarray(apply_pose(rvec, tvec, pts))
        np.testing.assert_allclose(moved, pts @ np.asarray(R).T + tvec, atol=1e-12)
        cam = frontal_camera(320, 240)
        np.testing.assert_allclose(
            np.asarray(project(posed_camera(cam, rvec, tvec), pts)),
            np.asarray(project(cam, moved)),
            atol=1e-9,
        )


def test_camera_json_round_trip():
    cam = orbit_camera(320, 240, azimuth_deg=20, elevation_deg=10)
    d = json.loads(json.dumps(camera_to_json(cam)))
    assert set(d) == {"K", "R", "t", "width", "height", "distortion"}
    back = camera_from_json(d)
    assert (back.width, back.height) == (320, 240)
    pts = np.random.default_rng(4).normal(size=(5, 3)) * 0.05
    np.testing.assert_allclose(
        np.asarray(project(back, pts)), np.asarray(project(cam, pts)), atol=1e-4
    )


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda d: d.pop("K"), "missing key 'K'"),
        (lambda d: d.update(R=[[1, 0], [0, 1]]), "'R' must have shape"),
        (lambda d: d.update(t=["a", 0, 0]), "'t' must be numbers"),
        (lambda d: d.update(width=0), "'width' must be a positive integer"),
        (lambda d: d.update(height=2.5), "'height' must be a positive integer"),
        (lambda d: d.update(R=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "'R' must be a rotation"),
        (lambda d: d.update(K=[[1, 0, 0], [0, 1, 0], [0, 1, 1]]), "'K' must be"),
        (lambda d: d.update(K=[[-5, 0, 1], [0, 5, 1], [0, 0, 1]]), "focal lengths"),
        (lambda d: d.update(distortion=[0.1, 0, 0, 0, 0]), "'distortion' must be all zeros"),
        (lambda d: d["t"].__setitem__(0, float("nan")), "'t' has non-finite"),
    ],
)
def test_camera_from_json_errors(change, match):
    d = camera_to_json(frontal_camera(64, 48))
    change(d)
    with pytest.raises(FacejaxError, match=match):
        camera_from_json(d, where="cam.json")
    with pytest.raises(FacejaxError, match="cam.json: expected an object"):
        camera_from_json([1, 2], where="cam.json")


def test_bad_camera_arguments():
    with pytest.raises(FacejaxError, match="fov_deg"):
        frontal_camera(64, 64, fov_deg=180)
    with pytest.raises(FacejaxError, match="distance"):
        frontal_camera(64, 64, distance=0)
    with pytest.raises(FacejaxError, match="elevation"):
        orbit_camera(64, 64, elevation_deg=90)
