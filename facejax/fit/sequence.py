"""Sequence (dynamic) fitting: a clip's excitations through the reduced rollout.

Per-frame fitting treats every frame as a static equilibrium, so activation dynamics (the
muscles' 15 ms / 50 ms activation and deactivation lag) and the tissue's viscoelastic lag turn
into errors on fast onsets. Here the whole clip is simulated and its excitation sequence fitted:

  a_k   = activation dynamics of a_{k-1} toward the excitation e_k over dt (as the full model)
  q_k   = argmin ½‖q − q_{k−1} − dt q̇_{k−1}‖²_M / dt² + ½‖q − q_{k−1}‖²_C / dt + Π(x(q), c_k)
  uv_k  = project(pose_k, points(q_k))

backward Euler in the reduced coordinates (reduced mass M = Φᵀ M Φ, Rayleigh damping
C = α M + τ K₀ with the neutral reduced stiffness K₀), each step solved by a fixed number of
chord iterations with the constant matrix ``M/dt² + C/dt + K_k``, K_k the tangent stiffness at
frame k's per-frame solution (near the rollout's state there) — a fixed map, so the
gradient of the rollout is exact for the discrete model (reverse mode through ``lax.scan``, each
step rematerialised by ``jax.checkpoint`` so memory grows with frames, not iterations). The
excitations (frames × 38, in their bounds) minimise the summed per-frame cost of
:mod:`facejax.fit.frame` plus temporal smoothness, by jaxopt L-BFGS-B, started from the
per-frame solution; head poses are held at the per-frame fit's.
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.controls import face_controls
from facejax.fit.frame import FitSettings
from facejax.fit.observe import (
    NFIT,
    Observer,
    fit_bounds,
    full_controls,
    linearized_at,
    points_3d,
    project_points,
)
from facejax.muscles import hill
from facejax.reduced import reduced_energy

CHORD_STEPS = 8
STEP_CAP = 2e-3  # m, the largest chord update


class ReducedDynamics(eqx.Module):
    """Reduced mass M_r, damping C_r (r, r) and the inverse of each step's Hessian at ``dt``:
    ``step_inv`` (r, r) for every frame, or (nframe, r, r), one per frame."""

    mass: jax.Array
    damping: jax.Array
    step_inv: jax.Array
    dt: float = eqx.field(static=True)


def reduced_dynamics(obs: Observer, dt: float, stiffness_inv=None) -> ReducedDynamics:
    """The reduced dynamics at frame step ``dt``. ``stiffness_inv`` (nframe, r, r): the
    tangent stiffness inverse near each frame's state (e.g. at the per-frame fit's solutions,
    :func:`facejax.reduced.tangent_stiffness_inv`) for the chord iterations; default the
    neutral one for every frame. (With the neutral matrix the uncapped-by-line-search chord
    map overshoots where expressions stiffen the tissue: a fast-onset clip's rollout went to
    NaN.)"""
    model, rb = obs.model, obs.basis
    m = jnp.repeat(model.node_mass[:, None], 3, 1)[..., None]  # (nfree, 3, 1)
    mass = jnp.einsum("nkr,nks->rs", rb.basis * m, rb.basis)
    k0 = jnp.linalg.inv(rb.stiffness_inv)
    damping = model.mass_damping * mass + model.damping_time * k0
    kinv = rb.stiffness_inv if stiffness_inv is None else jnp.asarray(stiffness_inv)
    step = mass / dt**2 + damping / dt + jnp.linalg.inv(kinv)
    return ReducedDynamics(mass, damping,
                           jnp.linalg.inv(0.5 * (step + jnp.swapaxes(step, -1, -2))), dt)


def _excite(model, a, e, dt):
    """Activation dynamics of the muscles (the full model's stage, on arrays)."""
    u = jnp.clip(e, 0.0, 1.0)
    tau = hill.activation_time_constant(u, a, model.tau_activation[0], model.tau_activation[1])
    return u - (u - a) * jnp.exp(-dt / tau)


def step(obs: Observer, dyn: ReducedDynamics, carry, e, step_inv):
    """One frame: (q, q̇, a) → the next, for excitation ``e`` (NFIT,), with the chord matrix
    ``step_inv`` (r, r)."""
    q, qd, a = carry
    model, dt = obs.model, dyn.dt
    nm = model.muscles.nmuscle
    a = _excite(model, a, e[:nm], dt)
    u = e.at[:nm].set(a)
    c = face_controls(model, full_controls(u))
    args = (model, obs.basis, c)
    grad = jax.grad(reduced_energy)

    def energy_grad(z):
        dz = z - q
        inertia = dyn.mass @ (dz - dt * qd) / dt**2
        return inertia + dyn.damping @ dz / dt + grad(z, args)

    def chord(z, _):
        dz = step_inv @ energy_grad(z)
        # A trust cap: far from the linearisation point a chord update can overshoot and, with
        # no back-tracking (it would make the map non-differentiable), run away.
        n = jnp.sqrt(jnp.sum(dz * dz) + 1e-30)
        return z - dz * jnp.minimum(1.0, STEP_CAP / n), None

    q_new, _ = jax.lax.scan(chord, q + dt * qd, None, length=CHORD_STEPS)
    return (q_new, (q_new - q) / dt, a), (q_new, u)


def _rollout(obs, dyn, carry0, excitations):
    n, r = excitations.shape[0], dyn.mass.shape[0]
    step_inv = jnp.broadcast_to(dyn.step_inv, (n, r, r))
    body = jax.checkpoint(lambda c, x: step(obs, dyn, c, *x))
    _, (qs, us) = jax.lax.scan(body, carry0, (excitations, step_inv))
    return qs, us


def sequence_cost(excitations, obs, dyn, carry0, s: FitSettings, target, weight, poses):
    """Σ_k (mean weighted px² of frame k) + regularisers + temporal smoothness."""
    qs, us = _rollout(obs, dyn, carry0, excitations)

    def frame_cost(u, q, pose, tgt, w):
        uv = project_points(obs, pose, points_3d(obs, u, q))
        w = w / jnp.maximum(jnp.sum(w), 1e-12)
        return jnp.sum(w[:, None] * (uv - tgt) ** 2)

    data = jnp.sum(jax.vmap(frame_cost)(us, qs, poses, target, weight))
    e = excitations
    reg = (s.l2_weight * jnp.sum(e * e)
           + s.sparsity_weight * jnp.sum(e * e / jnp.sqrt(e * e + 0.02**2)))
    smooth = s.temporal_weight * jnp.sum((e[1:] - e[:-1]) ** 2)
    return data + reg + smooth


@dataclasses.dataclass
class SequenceFit:
    excitation: np.ndarray  # (nframe, NFIT): the fitted controls (muscles: excitations)
    activation: np.ndarray  # (nframe, NFIT): what the tissue saw (muscles after dynamics)
    q: np.ndarray  # (nframe, r)
    pose: np.ndarray  # (nframe, 6)
    residual_px: np.ndarray  # (nframe,)
    iterations: int
    converged: bool
    seconds: float


def fit_sequence(obs: Observer, uv, confidence, poses, frame_fit, fps: float,
                 settings: FitSettings | None = None, max_steps: int = 60) -> SequenceFit:
    """Fit the excitation sequence of a clip from its per-frame fit ``frame_fit``
    (a :class:`~facejax.fit.frame.FrameFit`: the start and frame 0's state)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import jaxopt

    settings = FitSettings() if settings is None else settings
    dtype = obs.basis.origin.dtype
    dt = 1.0 / fps
    kinv = jnp.stack([linearized_at(obs, jnp.asarray(u, dtype), jnp.asarray(q, dtype)).basis
                      .stiffness_inv for u, q in zip(frame_fit.u, frame_fit.q, strict=True)])
    dyn = reduced_dynamics(obs, dt, kinv)
    nm = obs.model.muscles.nmuscle
    carry0 = (jnp.asarray(frame_fit.q[0], dtype), jnp.zeros(obs.basis.rank, dtype),
              jnp.asarray(frame_fit.u[0, :nm], dtype))
    lo, hi = (jnp.broadcast_to(jnp.asarray(b, dtype), (len(uv), NFIT)) for b in fit_bounds())
    args = (obs, dyn, carry0, jnp.asarray(uv, dtype), jnp.asarray(confidence, dtype),
            jnp.asarray(poses, dtype))

    def cost(e, obs, dyn, carry0, *data):  # the settings are static: closed over, not traced
        return sequence_cost(e, obs, dyn, carry0, settings, *data)

    solver = jaxopt.LBFGSB(fun=cost, maxiter=max_steps, tol=settings.tol)
    run = eqx.filter_jit(lambda e0, *a: solver.run(e0, (lo, hi), *a))
    t = time.perf_counter()
    res = run(jnp.asarray(frame_fit.u, dtype), *args)
    e = res.params
    qs, us = eqx.filter_jit(_rollout)(obs, dyn, carry0, e)
    sec = time.perf_counter() - t
    uvs = jax.vmap(lambda u, q, p: project_points(obs, p, points_3d(obs, u, q)))(
        us, qs, jnp.asarray(poses, dtype))
    err = np.linalg.norm(np.asarray(uvs) - uv, axis=-1)
    m = confidence > 0
    res_px = np.sum(np.where(m, err, 0), 1) / np.maximum(m.sum(1), 1)
    return SequenceFit(excitation=np.asarray(e, np.float64), activation=np.asarray(us, np.float64),
                       q=np.asarray(qs, np.float64), pose=np.asarray(poses, np.float64),
                       residual_px=res_px, iterations=int(res.state.iter_num),
                       converged=bool(res.state.error <= settings.tol), seconds=sec)
