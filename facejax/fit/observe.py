"""The observation model: controls and head pose → 2D features, differentiable end to end.

    uv = project(camera ∘ head pose, skin vertices of the face at static equilibrium(controls))

(or, for points from a template tracker, fixed window-weighted averages of the skin around
those vertices: :func:`with_window`, :mod:`facejax.fit.stencil`).

The equilibrium is the reduced one (:mod:`facejax.face.reduced`), so one observation costs a few
dense Newton steps in ~80 unknowns and its Jacobian with respect to the ~40 controls one small
solve per control. Every function here is traceable (call it inside a jit or vmap).

Fitted controls are :data:`FIT_CONTROLS`: the 35 muscles, ``jaw_open`` and both eyelids. Gaze
moves only the rendered eyes, so 2D skin features cannot see it (it is reported as 0).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.errors import FacejaxError
from facejax.face.controls import CONTROL_NAMES, control_bounds, face_controls
from facejax.face.model import FaceModel, skin_positions
from facejax.face.reduced import (
    ReducedBasis,
    ReducedSolver,
    control_coupling,
    coupling_columns,
    positions,
    positive_inverse,
    reduced_hessian,
    solve_reduced,
    tangent_stiffness_inv,
)
from facejax.fit.stencil import window_stencil
from facejax.render.camera import Camera, posed_camera, project

FIT_CONTROLS = tuple(n for n in CONTROL_NAMES if not n.startswith("gaze_"))
FIT_INDEX = np.array([CONTROL_NAMES.index(n) for n in FIT_CONTROLS])
NFIT = len(FIT_CONTROLS)


def fit_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(NFIT,) lower and upper bounds of the fitted controls."""
    lo, hi = control_bounds()
    return lo[FIT_INDEX], hi[FIT_INDEX]


def full_controls(u: jax.Array) -> jax.Array:
    """(..., NFIT) fitted controls → (..., ncontrol) control vectors (gaze 0)."""
    out = jnp.zeros((*u.shape[:-1], len(CONTROL_NAMES)), u.dtype)
    return out.at[..., FIT_INDEX].set(u)


class Observer(eqx.Module):
    """Everything the observation needs besides the controls and the pose.

    model, basis: the face and its reduced basis; camera: intrinsics and extrinsics (the head
    pose is folded in per frame); vertices (n,) int: the mesh vertex of every feature point;
    stencil: None (each point is its vertex) or ``(index (n, k), weight (n, k), offset (n, 3))``
    of :func:`facejax.fit.stencil.window_stencil`: each point is the tracker's window-weighted
    average of the skin (see :func:`with_window`). offset: None or (n, 3) m, face frame: the
    person's identity offset of each point from the generic face (:mod:`facejax.fit.neutral`).
    """

    model: FaceModel
    basis: ReducedBasis
    camera: Camera
    vertices: jax.Array
    solver: ReducedSolver = eqx.field(static=True, default=ReducedSolver())
    stencil: tuple[jax.Array, jax.Array, jax.Array] | None = None
    offset: jax.Array | None = None

    @property
    def npoint(self) -> int:
        return self.vertices.shape[0]


def make_observer(model: FaceModel, basis: ReducedBasis, camera: Camera, vertices,
                  face_nvert: int | None = None) -> Observer:
    """The one observer builder: ``model`` and its reduced ``basis`` seen through ``camera``
    (cast to the model's precision: one dtype in the fit) at the mesh ``vertices`` (n,) of the
    feature points. A vertex beyond the face (features tracked on another face) is a one-line
    error."""
    verts = np.asarray(vertices)
    nvert = model.nvert if face_nvert is None else face_nvert
    if verts.size and (verts.max() >= nvert or verts.min() < 0):
        raise FacejaxError(f"feature vertex {int(verts.max())} is beyond this face's {nvert} "
                           "vertices (features tracked on another face?)")
    dtype = model.rest.dtype
    camera = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), camera)
    return Observer(model, basis, camera, jnp.asarray(verts))


def equilibrium_q(obs: Observer, u: jax.Array, q0: jax.Array | None = None) -> jax.Array:
    """(r,) reduced coordinates of the face at static equilibrium for fitted controls ``u``."""
    c = _controls(obs, u)
    return solve_reduced(obs.model, obs.basis, c, q0, obs.solver)


def _controls(obs: Observer, u: jax.Array):
    # In the model's precision whatever the caller's (a float64 optimiser on a float32 face).
    return face_controls(obs.model, full_controls(u.astype(obs.basis.origin.dtype)))


@eqx.filter_jit
def linearized_at(obs: Observer, u: jax.Array, q: jax.Array) -> Observer:
    """``obs`` whose reduced solves use the tangent stiffness at ``(u, q)`` as their Newton
    matrix (:func:`facejax.face.reduced.tangent_stiffness_inv`): a few BFGS steps, instead of
    dozens, for states near ``(u, q)`` — each fitted frame refreshes it at its warm start.
    The solution, and so every observation, does not depend on it; only the cost does."""
    c = _controls(obs, u)
    k = tangent_stiffness_inv(obs.model, obs.basis, c, jax.lax.stop_gradient(q))
    return eqx.tree_at(lambda o: o.basis.stiffness_inv, obs, jax.lax.stop_gradient(k))


def linearization(obs: Observer, u: jax.Array, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(H⁻¹ (r, r) m/N, ∂q/∂u (r, NFIT))`` at the equilibrium ``q`` of fitted controls ``u``:
    the inverse reduced Hessian (also the Newton matrix of solves near ``(u, q)``) and the
    equilibrium's exact Jacobian by the implicit function theorem, −H⁻¹ ∂²Π/∂q∂u — one Hessian
    assembly and one coupling (~0.1 s on level 0) instead of NFIT tangent solves."""
    c = _controls(obs, u)
    hinv = positive_inverse(reduced_hessian(obs.model, obs.basis, c, q), 1e-6)
    select = (coupling_columns(obs.model)[:, None] == FIT_INDEX[None, :]).astype(np.float32)
    coupling = control_coupling(obs.model, obs.basis, c, q) @ jnp.asarray(select, hinv.dtype)
    return hinv, -hinv @ coupling


def points_3d(obs: Observer, u: jax.Array, q: jax.Array) -> jax.Array:
    """(n, 3) m: the feature points (face frame) at reduced coordinates ``q`` under ``u``."""
    return feature_points(obs, skin(obs, u, q))


def feature_points(obs: Observer, skin_x: jax.Array) -> jax.Array:
    """(n, 3) m: the feature points of skin positions ``skin_x`` (nvert, 3)."""
    if obs.stencil is None:
        p = skin_x[obs.vertices]
    else:
        index, weight, offset = obs.stencil
        p = jnp.einsum("nk,nkd->nd", weight, skin_x[index]) + offset
    return p if obs.offset is None else p + obs.offset


def with_offsets(obs: Observer, offsets) -> Observer:
    """``obs`` whose feature points carry the identity ``offsets`` (n, 3) m."""
    return eqx.tree_at(lambda o: o.offset, obs, jnp.asarray(offsets, obs.basis.origin.dtype),
                       is_leaf=lambda x: x is None)


def with_window(obs: Observer, faces, pose0, sigma_px: float) -> Observer:
    """``obs`` whose features are window averages (:func:`facejax.fit.stencil.window_stencil`)
    of a tracker with window weight ``sigma_px`` (px), laid out on the neutral face seen at
    head pose ``pose0`` (6,) (the first frame's)."""
    nv = obs.model.nvert
    neutral = np.asarray(obs.basis.origin, np.float64)[:nv]
    cam = posed_camera(obs.camera, jnp.asarray(pose0[:3], obs.basis.origin.dtype),
                       jnp.asarray(pose0[3:], obs.basis.origin.dtype))
    pixels = np.asarray(project(cam, jnp.asarray(neutral, obs.basis.origin.dtype)), np.float64)
    index, weight, offset = window_stencil(neutral, faces, np.asarray(obs.vertices), pixels,
                                           sigma_px)
    dtype = obs.basis.origin.dtype
    stencil = (jnp.asarray(index, jnp.int32), jnp.asarray(weight, dtype),
               jnp.asarray(offset, dtype))
    return eqx.tree_at(lambda o: o.stencil, obs, stencil, is_leaf=lambda x: x is None)


def project_points(obs: Observer, pose: jax.Array, p: jax.Array) -> jax.Array:
    """(n, 2) px: face-frame points ``p`` seen through the camera after head pose ``pose`` (6,)
    (axis-angle rad, translation m; x_world = R x + t)."""
    return project(posed_camera(obs.camera, pose[:3], pose[3:]), p)


def observe(obs: Observer, u: jax.Array, pose: jax.Array,
            q0: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """(uv (n, 2) px, q (r,)): the features of fitted controls ``u`` (NFIT,) and head pose
    ``pose`` (6,), with the equilibrium's reduced coordinates (warm-started from ``q0``)."""
    q = equilibrium_q(obs, u, q0)
    return project_points(obs, pose, points_3d(obs, u, q)), q


def skin(obs: Observer, u: jax.Array, q: jax.Array) -> jax.Array:
    """(nvert, 3) m: the whole skin surface at ``(u, q)`` (for resynthesis)."""
    c = _controls(obs, u)
    return skin_positions(obs.model, positions(obs.model, obs.basis, c, q))
