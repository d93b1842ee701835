"""Pinhole cameras and rigid head poses, written in jax.numpy so gradients flow through them.

Conventions (OpenCV): a world point ``x`` goes to camera coordinates ``x_cam = R x + t``; the
camera looks along ``+z_cam``, ``+x_cam`` is image right and ``+y_cam`` image down; pixel
``(u, v) = (fx x/z + cx, fy y/z + cy)``, with pixel centres at integer ``(u, v)`` (column, row) as
in OpenCV, so the top-left pixel's centre is ``(0, 0)`` and the image centre ``((W-1)/2, (H-1)/2)``.
World here means the face frame (metres, +x subject's left, +y up, +z out of the face) unless a
head pose moves the face within it.

Every function accepts numpy or jax arrays and returns jax arrays; none of them jits internally.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from facejax.errors import FacejaxError
from facejax.jsonfile import read_json

# Below this squared angle (rad²) Rodrigues uses its Taylor series: the closed form's 0/0 would
# poison gradients at the identity, and the series is exact to ~θ⁶/5040 ≈ 2e-16 there.
_SMALL_ANGLE_SQ = 1e-4


class Camera(eqx.Module):
    """A pinhole camera: intrinsics, world→camera extrinsics and the image size.

    Attributes:
      fx, fy: () focal lengths, pixels.
      cx, cy: () principal point, pixels (the image centre is ``((width-1)/2, (height-1)/2)``).
      R: (3, 3) world→camera rotation.
      t: (3,) world→camera translation, m.
      width, height: image size in pixels (static).
    """

    fx: jnp.ndarray
    fy: jnp.ndarray
    cx: jnp.ndarray
    cy: jnp.ndarray
    R: jnp.ndarray
    t: jnp.ndarray
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def __init__(self, fx, fy, cx, cy, R, t, width: int, height: int):
        self.fx = jnp.asarray(fx, dtype=float)
        self.fy = jnp.asarray(fy, dtype=float)
        self.cx = jnp.asarray(cx, dtype=float)
        self.cy = jnp.asarray(cy, dtype=float)
        self.R = jnp.asarray(R, dtype=float).reshape(3, 3)
        self.t = jnp.asarray(t, dtype=float).reshape(3)
        self.width = int(width)
        self.height = int(height)

    @property
    def K(self) -> jnp.ndarray:
        """(3, 3) intrinsic matrix."""
        z = jnp.zeros_like(self.fx)
        o = jnp.ones_like(self.fx)
        return jnp.stack(
            [
                jnp.stack([self.fx, z, self.cx]),
                jnp.stack([z, self.fy, self.cy]),
                jnp.stack([z, z, o]),
            ]
        )

    @property
    def center(self) -> jnp.ndarray:
        """(3,) the camera's optical centre in world coordinates, m."""
        return -self.R.T @ self.t

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return self.width, self.height


def to_camera(camera: Camera, points) -> jnp.ndarray:
    """World points (..., 3) m → camera coordinates (..., 3) m (``R x + t``)."""
    points = jnp.asarray(points)
    return points @ camera.R.T + camera.t


def project(camera: Camera, points) -> jnp.ndarray:
    """World points (..., 3) m → pixel coordinates (..., 2) ``(u, v)``.

    Points at or behind the camera plane give non-finite or meaningless pixels; callers that
    can meet them should test ``to_camera(camera, p)[..., 2] > 0`` first.
    """
    pc = to_camera(camera, points)
    x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
    return jnp.stack([camera.fx * x / z + camera.cx, camera.fy * y / z + camera.cy], axis=-1)


def _skew(r: jnp.ndarray) -> jnp.ndarray:
    """(..., 3) → (..., 3, 3) cross-product matrices ``[r]×``."""
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def rodrigues(rvec) -> jnp.ndarray:
    """Axis-angle vectors (..., 3) rad → rotation matrices (..., 3, 3).

    ``R = I + a [r]× + b [r]×²`` with ``a = sin θ / θ``, ``b = (1 − cos θ) / θ²``, ``θ = |r|``.
    Near θ = 0 the Taylor series replaces the closed form behind a double ``where`` so that
    values and gradients stay finite and exact at the identity; ``b`` is written as
    ``½ (sin(θ/2) / (θ/2))²`` so float32 does not lose it to cancellation.
    """
    r = jnp.asarray(rvec)
    if not jnp.issubdtype(r.dtype, jnp.floating):
        r = r.astype(float)
    th2 = jnp.sum(r * r, axis=-1)
    small = th2 < _SMALL_ANGLE_SQ
    th = jnp.sqrt(jnp.where(small, 1.0, th2))  # the inner where: no sqrt'(0) in the dead branch
    half = 0.5 * th
    a = jnp.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, 0.5 * (jnp.sin(half) / half) ** 2)
    k = _skew(r)
    eye = jnp.eye(3, dtype=r.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def head_pose_transform(rvec, tvec) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The rigid head motion ``x_world = R(rvec) x + tvec`` as ``(R (3, 3), t (3,))``.

    Args:
      rvec: (3,) axis-angle rotation about the face-frame origin (the jaw hinge midpoint), rad.
      tvec: (3,) translation, m.
    """
    return rodrigues(rvec), jnp.asarray(tvec, dtype=float).reshape(3)


def apply_pose(rvec, tvec, points) -> jnp.ndarray:
    """Face-frame points (..., 3) m moved by the head pose ``(rvec, tvec)`` → (..., 3) m."""
    R, t = head_pose_transform(rvec, tvec)
    return jnp.asarray(points) @ R.T + t


def posed_camera(camera: Camera, rvec, tvec) -> Camera:
    """A camera that sees unposed face-frame points as ``camera`` sees them after the head pose.

    ``project(posed_camera(c, r, t), x) == project(c, apply_pose(r, t, x))``; folding the pose
    into the extrinsics saves moving every vertex.
    """
    Rh, th = head_pose_transform(rvec, tvec)
    return eqx.tree_at(lambda c: (c.R, c.t), camera, (camera.R @ Rh, camera.R @ th + camera.t))


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Extrinsics ``(R (3, 3), t (3,))`` of a camera at ``eye`` looking at ``target``.

    ``up`` (3,) is the world direction that should appear up in the image; it must not be
    parallel to the viewing direction.
    """
    eye = jnp.asarray(eye, dtype=float)
    target = jnp.asarray(target, dtype=float)
    up = jnp.asarray(up, dtype=float)
    z = target - eye
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, up)  # image right: for a camera on +z looking at -z with +y up, this is +x
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(z, x)  # image down
    R = jnp.stack([x, y, z])
    return R, -R @ eye


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> tuple[float, float, float]:
    """``(f, cx, cy)`` for square pixels and a horizontal field of view ``fov_deg`` (degrees)."""
    if not 0.0 < fov_deg < 180.0:
        raise FacejaxError(f"fov_deg must be in (0, 180) degrees, got {fov_deg}")
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    return f, (width - 1) / 2.0, (height - 1) / 2.0


# The face spans y ≈ ±0.1 m around the hinge height and its front (lips, nose) is ~8-10 cm in
# front of the hinge, so the middle of the visible face sits near (0, 0, 0.08).
FACE_TARGET = (0.0, 0.0, 0.08)


def orbit_camera(
    width: int,
    height: int,
    azimuth_deg: float = 0.0,
    elevation_deg: float = 0.0,
    distance: float = 0.6,
    fov_deg: float = 30.0,
    target=FACE_TARGET,
) -> Camera:
    """A camera ``distance`` m from ``target`` on a sphere around it, looking at it, +y up.

    Azimuth 0 is straight in front of the face (+z); +90° is on the subject's left (+x), the left
    profile. Elevation is positive above the face.
    """
    if distance <= 0:
        raise FacejaxError(f"camera distance must be positive, got {distance} m")
    if abs(elevation_deg) >= 89.9:
        raise FacejaxError(f"elevation_deg must be within ±89.9 degrees, got {elevation_deg}")
    if width < 1 or height < 1:
        raise FacejaxError(f"image size must be positive, got {width}x{height}")
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    offset = distance * np.array(
        [math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)]
    )
    eye = np.asarray(target, dtype=float) + offset
    R, t = look_at(eye, target, (0.0, 1.0, 0.0))
    f, cx, cy = intrinsics_from_fov(width, height, fov_deg)
    return Camera(f, f, cx, cy, R, t, width, height)


def frontal_camera(
    width: int, height: int, distance: float = 0.6, fov_deg: float = 30.0, target=FACE_TARGET
) -> Camera:
    """A camera on +z looking at the face: image left shows the subject's right (x < 0).

    At the defaults (0.6 m, 30° horizontal field of view) the view is ~0.32 m wide at the face,
    so a 0.2 m tall face fills about 60% of a square frame.
    """
    return orbit_camera(width, height, 0.0, 0.0, distance, fov_deg, target)


def camera_to_json(camera: Camera) -> dict:
    """A JSON-ready dict with keys ``K``, ``R``, ``t``, ``width``, ``height``, ``distortion``.

    Lists of floats and ints only, so ``json.dumps`` takes it as is.
    """
    return {
        "K": np.asarray(camera.K, dtype=float).tolist(),
        "R": np.asarray(camera.R, dtype=float).tolist(),
        "t": np.asarray(camera.t, dtype=float).tolist(),
        "width": int(camera.width),
        "height": int(camera.height),
        "distortion": [0.0, 0.0, 0.0, 0.0, 0.0],
    }


def _matrix(d: Mapping, key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    if key not in d:
        raise FacejaxError(f"{where}: missing key {key!r}")
    try:
        a = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError):
        raise FacejaxError(f"{where}: {key!r} must be numbers, got {d[key]!r}") from None
    if a.shape != shape:
        raise FacejaxError(f"{where}: {key!r} must have shape {list(shape)}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise FacejaxError(f"{where}: {key!r} has non-finite entries")
    return a


def _size(d: Mapping, key: str, where: str) -> int:
    if key not in d:
        raise FacejaxError(f"{where}: missing key {key!r}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or v != int(v) or v < 1:
        raise FacejaxError(f"{where}: {key!r} must be a positive integer, got {v!r}")
    return int(v)


def camera_from_json(d: Mapping, where: str = "camera") -> Camera:
    """Inverse of :func:`camera_to_json`, validating every key.

    ``where`` names the source (a file path, a config key) in error messages. Lens distortion is
    not modelled, so ``distortion``, when present, must be all zeros.
    """
    if not isinstance(d, Mapping):
        raise FacejaxError(f"{where}: expected an object with K, R, t, width, height")
    K = _matrix(d, "K", (3, 3), where)
    R = _matrix(d, "R", (3, 3), where)
    t = _matrix(d, "t", (3,), where)
    width = _size(d, "width", where)
    height = _size(d, "height", where)
    if K[0, 1] != 0 or K[1, 0] != 0 or np.any(K[2] != [0, 0, 1]):
        raise FacejaxError(f"{where}: 'K' must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew)")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise FacejaxError(f"{where}: 'K' focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise FacejaxError(f"{where}: 'R' must be a rotation matrix (orthonormal, det +1)")
    if "distortion" in d:
        try:
            dist = np.asarray(d["distortion"], dtype=float).ravel()
        except (TypeError, ValueError):
            raise FacejaxError(f"{where}: 'distortion' must be a list of numbers") from None
        if np.any(dist != 0):
            raise FacejaxError(
                f"{where}: 'distortion' must be all zeros (lens distortion is not modelled)"
            )
    return Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], R, t, width, height)


def camera_from_config(camera) -> Camera:
    """The camera of the ``[camera]`` section: its ``file`` (a camera.json) when set, else the
    orbit camera of its keys."""
    if camera.file is not None:
        data = read_json(camera.file)
        return camera_from_json(data, where=str(camera.file))
    return orbit_camera(camera.width, camera.height, camera.azimuth_deg, camera.elevation_deg,
                        camera.distance, camera.fov_deg, camera.target)
