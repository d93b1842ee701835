"""The transducer's input: feature displacements from the neutral face, pose removed, in face
sizes.

For a frame with head pose ``p`` and features ``uv`` (n, 2) px:

    uv0 = project(camera ∘ p, P0)                  the neutral face's features at that pose
    A_i = ∂ project(camera ∘ p, x) / ∂(x, y) at P0_i   (2, 2) px/m, the image of the face-frame
                                                   x-y plane at point i
    d_i = A_i⁻¹ (uv_i − uv0_i) / s                 (2,) face-frame displacement in face sizes

``P0`` (n, 3) m are the feature points of the neutral face (controls 0) in the face frame and
``s`` m the face size (the RMS distance of ``P0`` from its centroid in x-y), so ``d`` is, to
first order, the displacement seen from the front and divided by the face's size in pixels:
independent of the head pose, the camera and the face's scale. Depth motion is not recovered
(it projects into ``uv`` only away from frontal); the network also sees the head rotation
(3 values in rad) to learn that remainder. Points with a non-finite ``uv`` or zero confidence
get ``d = 0`` (no motion), so a lost point degrades the prediction instead of poisoning it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from facejax.fit.observe import NFIT, Observer, points_3d, project_points
from facejax.transducer.solve import equilibrium_bfgs, neutral_stiffness_inv


class Neutral(eqx.Module):
    """points (n, 3) m: the neutral face's feature points (face frame); scale () m: its size."""

    points: jax.Array
    scale: jax.Array


def neutral(obs: Observer, q: jax.Array | None = None) -> Neutral:
    """The :class:`Neutral` of ``obs``, at reduced coordinates ``q`` of the neutral equilibrium
    (default: solved by the generator's BFGS). Traceable."""
    dtype = obs.basis.origin.dtype
    u0 = jnp.zeros(NFIT, dtype)
    if q is None:
        q, _ = equilibrium_bfgs(obs, neutral_stiffness_inv(obs), u0)
    p0 = points_3d(obs, u0, q)
    xy = p0[:, :2] - jnp.mean(p0[:, :2], axis=0)
    return Neutral(points=p0, scale=jnp.sqrt(jnp.mean(jnp.sum(xy**2, axis=1))))


neutral_jit = eqx.filter_jit(neutral)  # one compiled neutral solve per observer shape


def displacements(obs: Observer, ref: Neutral, uv: jax.Array, pose: jax.Array,
                  weight: jax.Array | None = None) -> jax.Array:
    """(n, 2) pose-free displacements in face sizes of one frame's ``uv`` (n, 2) px at head
    pose ``pose`` (6,); ``weight`` (n,) confidence (0 drops a point). Traceable."""
    def proj(x):
        return project_points(obs, pose, x[None])[0]

    uv0 = project_points(obs, pose, ref.points)
    jac = jax.vmap(jax.jacfwd(proj))(ref.points)[:, :, :2]  # (n, 2, 2)
    duv = uv - uv0
    ok = jnp.all(jnp.isfinite(duv), axis=1)
    if weight is not None:
        ok = ok & (weight > 0)
    duv = jnp.where(ok[:, None], duv, 0.0)
    d = jnp.linalg.solve(jac, duv[..., None])[..., 0]
    return jnp.where(ok[:, None], d, 0.0) / ref.scale


def frame_inputs(obs: Observer, ref: Neutral, uv: jax.Array, pose: jax.Array,
                 weight: jax.Array | None = None) -> jax.Array:
    """(2n + 3,) the network input of one frame: :func:`displacements` flattened, then the head
    rotation (rad). Traceable."""
    d = displacements(obs, ref, uv, pose, weight)
    return jnp.concatenate([d.reshape(-1), pose[:3].astype(d.dtype)])


def ninput(npoint: int) -> int:
    return 2 * npoint + 3


@eqx.filter_jit
def batch_inputs(obs: Observer, ref: Neutral, uv: jax.Array, pose: jax.Array,
                 weight: jax.Array | None = None) -> jax.Array:
    """(B, 2n + 3) inputs of ``uv`` (B, n, 2), ``pose`` (B, 6), ``weight`` (B, n) or None."""
    if weight is None:
        return jax.vmap(lambda a, p: frame_inputs(obs, ref, a, p))(uv, pose)
    return jax.vmap(lambda a, p, w: frame_inputs(obs, ref, a, p, w))(uv, pose, weight)
