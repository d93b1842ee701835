"""The data generator's equilibrium: BFGS on the reduced energy, started from the neutral
Hessian.

Generating training samples needs an equilibrium that is cheap per sample. A dense Newton step
costs one reduced Hessian (:func:`facejax.face.reduced.reduced_hessian`, ~50 ms on level 0, 2 cores)
and an energy gradient ~4 ms, and a solve from neutral needs several. BFGS whose initial
inverse Hessian is the neutral face's reduced stiffness inverse
(``ReducedBasis.stiffness_inv``), with a step back-tracked on the energy, costs one gradient
per iteration and reaches a stationarity ‖∂Π/∂q‖ of ~1e-5 N in 20–40
iterations on level 0 (measured on mixed samples: features within 0.01 px of a 300-iteration
solve in most samples; the chord iteration with the same matrix needs several times more). The
minimised energy is :func:`facejax.face.reduced.reduced_energy`, so the samples are the equilibria
that :func:`facejax.fit.observe.observe` solves, to the solvers' tolerances.

Head pose enters only the projection, so one solve serves several views
(:func:`points_batch` then :func:`project_batch`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from facejax.face.controls import face_controls
from facejax.face.model import Controls
from facejax.face.reduced import bfgs_equilibrium, reduced_energy
from facejax.fit.observe import Observer, full_controls, points_3d, project_points


class BFGSSolver(eqx.Module):
    """At most ``iterations`` BFGS updates, stopping when an update is below ``tol`` m."""

    iterations: int = 30
    tol: float = 1e-6


DEFAULT_SOLVER = BFGSSolver()


def neutral_stiffness_inv(obs: Observer) -> jax.Array:
    """(r, r) m/N: the inverse reduced Hessian at the neutral face (the basis's own
    ``stiffness_inv`` when it carries one)."""
    kinv = getattr(obs.basis, "stiffness_inv", None)
    if kinv is not None:
        return jnp.asarray(kinv)

    q = jnp.zeros(obs.basis.rank, obs.basis.origin.dtype)
    h = jax.jit(jax.jacfwd(jax.grad(reduced_energy)))(
        q, (obs.model, obs.basis, Controls.zeros(obs.model)))
    return jnp.linalg.inv(0.5 * (h + h.T))


def _bfgs(obs: Observer, u: jax.Array, q0: jax.Array, hinv0: jax.Array, solver: BFGSSolver):
    args = (obs.model, obs.basis, face_controls(obs.model, full_controls(u)))
    return bfgs_equilibrium(args, q0, hinv0, solver.iterations, solver.tol)


def equilibrium_bfgs(obs: Observer, kinv: jax.Array, u: jax.Array,
                     solver: BFGSSolver = DEFAULT_SOLVER,
                     q0: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """``(q (r,), last update size () m)``: the reduced equilibrium of fitted controls ``u``
    by BFGS started at ``q0`` (default 0) with inverse Hessian ``kinv``. Traceable."""
    dtype = obs.basis.origin.dtype
    q0 = jnp.zeros(obs.basis.rank, dtype) if q0 is None else q0.astype(dtype)
    q, _, size, _ = _bfgs(obs, u.astype(dtype), q0, kinv, solver)
    return q, size


def observe_bfgs(obs: Observer, kinv: jax.Array, u: jax.Array, pose: jax.Array,
                 solver: BFGSSolver = DEFAULT_SOLVER) -> tuple[jax.Array, jax.Array]:
    """``(uv (n, 2) px, last update size)``: :func:`facejax.fit.observe.observe` with the
    BFGS equilibrium. Traceable."""
    q, size = equilibrium_bfgs(obs, kinv, u, solver)
    return project_points(obs, pose, points_3d(obs, u, q)), size


@eqx.filter_jit
def points_batch(obs: Observer, kinv: jax.Array, u: jax.Array,
                 solver: BFGSSolver = DEFAULT_SOLVER, vmap_width: int = 1):
    """``(points (B, n, 3) m, update sizes (B,), iterations (B,))``: the face-frame feature
    points at the equilibria of controls ``u`` (B, NFIT), each solved from the neutral face —
    the generator's one jitted solve (the head pose only enters the projection).

    ``vmap_width`` (static) samples at a time are solved together by ``vmap``, the groups one
    after the other (``lax.map(..., batch_size=vmap_width)``); 1 solves them one by one, which
    is fastest on a 2-core CPU (:func:`facejax.transducer.data.auto_vmap_width`)."""
    dtype = obs.basis.origin.dtype
    q0 = jnp.zeros(obs.basis.rank, dtype)

    def one(a):
        a = a.astype(dtype)
        q, _, size, k = _bfgs(obs, a, q0, kinv, solver)
        return points_3d(obs, a, q), size, k

    return jax.lax.map(one, u, batch_size=vmap_width if vmap_width > 1 else None)


@eqx.filter_jit
def project_batch(obs: Observer, pose: jax.Array, points: jax.Array) -> jax.Array:
    """(B, n, 2) px: face-frame ``points`` (B, n, 3) seen at head poses ``pose`` (B, 6)."""
    return jax.vmap(lambda p, x: project_points(obs, p, x))(pose, points)


def observe_clip(obs: Observer, kinv: jax.Array, u: jax.Array, pose: jax.Array,
                 solver: BFGSSolver = DEFAULT_SOLVER, warm: bool = True):
    """``(uv (T, n, 2) px, update sizes (T,), iterations (T,))`` of a clip's controls ``u``
    (T, NFIT) and poses ``pose`` (T, 6): each frame's BFGS starts from the previous frame's
    solution and inverse Hessian when ``warm`` (consecutive frames close in control space),
    from 0 and ``kinv`` otherwise. Traceable."""
    dtype = obs.basis.origin.dtype
    q0 = jnp.zeros(obs.basis.rank, dtype)
    kinv = kinv.astype(dtype)

    def frame(carry, x):
        q, hinv = carry
        a, p = x
        a = a.astype(dtype)
        q, hinv, size, k = _bfgs(obs, a, q, hinv, solver)
        uv = project_points(obs, p.astype(dtype), points_3d(obs, a, q))
        carry = (q, hinv) if warm else (q0, kinv)
        return carry, (uv, size, k)

    _, (uv, size, k) = jax.lax.scan(frame, (q0, kinv), (u, pose))
    return uv, size, k


@eqx.filter_jit
def observe_clips(obs: Observer, kinv: jax.Array, u: jax.Array, pose: jax.Array,
                  solver: BFGSSolver = DEFAULT_SOLVER, warm: bool = True):
    """:func:`observe_clip` of a batch of clips ``u`` (B, T, NFIT), ``pose`` (B, T, 6): the
    generator's one jitted batch function (clips one after the other, see
    :func:`points_batch`)."""
    return jax.lax.map(lambda ap: observe_clip(obs, kinv, ap[0], ap[1], solver, warm), (u, pose))
