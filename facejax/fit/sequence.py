"""Sequence (dynamic) fitting: a clip's excitations through the reduced rollout.

Per-frame fitting treats every frame as a static equilibrium, so activation dynamics (the
muscles' 15 ms / 50 ms activation and deactivation lag) and the tissue's viscoelastic lag turn
into errors on fast onsets. Here the whole clip is simulated and its excitation sequence fitted:

  a_k   = activation dynamics of a_{k-1} toward the excitation e_k over dt (as the full model)
  q_k   = argmin ½‖q − q_{k−1} − dt q̇_{k−1}‖²_M / dt² + ½‖q − q_{k−1}‖²_C / dt + Π(x(q), c_k)
  uv_k  = project(pose_k, points(q_k))

backward Euler in the reduced coordinates (reduced mass M = Φᵀ M Φ, Rayleigh damping
C = α M + τ K₀ with the neutral reduced stiffness K₀), each step solved to convergence by
Newton's method with the assembled step Hessian A_k = M/dt² + C/dt + K(q_k)
(:func:`facejax.face.reduced.reduced_hessian`), back-tracked on the step's energy.

The excitations (frames × 38, in their bounds) minimise the per-frame costs of
:mod:`facejax.fit.frame` summed over the clip, plus temporal smoothness, by box-constrained
Gauss–Newton started from the per-frame solution; head poses are held at the per-frame fit's.
The rollout's Jacobian is exact and explicit, by forward sensitivities of the converged steps:

  δa_k = α_k δa_{k−1} + β_k δe_k                            (activation dynamics)
  A_k δq_k = (M/dt² + C/dt) δq_{k−1} + (M/dt) δq̇_{k−1} − ∂²Π/∂q∂u δu_k
  δq̇_k = (δq_k − δq_{k−1}) / dt

carried for every excitation at once in a ``lax.scan`` (r × frames·38 matrices: memory grows
with the clip, not with solver iterations).
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxopt
import numpy as np

from facejax.face.controls import face_controls
from facejax.face.integrate import backtrack
from facejax.face.reduced import (
    control_coupling,
    coupling_columns,
    positive_inverse,
    reduced_energy,
    reduced_hessian,
)
from facejax.fit.frame import FitSettings, activation_prior, data_residual
from facejax.fit.observe import (
    FIT_INDEX,
    NFIT,
    Observer,
    fit_bounds,
    full_controls,
    points_3d,
    project_points,
)
from facejax.muscles import hill

NEWTON_STEPS = 8  # per frame; 2–4 reach the tolerance from the predictor


class ReducedDynamics(eqx.Module):
    """Reduced mass M_r and damping C_r (r, r) at frame step ``dt`` (s)."""

    mass: jax.Array
    damping: jax.Array
    dt: float = eqx.field(static=True)


def reduced_dynamics(obs: Observer, dt: float) -> ReducedDynamics:
    """The reduced dynamics of ``obs`` at frame step ``dt``: M_r = Φᵀ M Φ and
    C_r = α M_r + τ K₀ (the full model's mass-proportional drag and spring damping, K₀ the
    neutral reduced stiffness)."""
    model, rb = obs.model, obs.basis
    m = jnp.repeat(model.node_mass[:, None], 3, 1)[..., None]  # (nfree, 3, 1)
    mass = jnp.einsum("nkr,nks->rs", rb.basis * m, rb.basis)
    k0 = jnp.linalg.inv(rb.stiffness_inv)
    return ReducedDynamics(mass, model.mass_damping * mass + model.damping_time * k0, dt)


def _excite(model, a, e, dt):
    """Activation dynamics of the muscles (the full model's stage, on arrays)."""
    u = jnp.clip(e, 0.0, 1.0)
    tau = hill.activation_time_constant(u, a, model.tau_activation[0], model.tau_activation[1])
    return u - (u - a) * jnp.exp(-dt / tau)


def _controls(obs, u):
    return face_controls(obs.model, full_controls(u.astype(obs.basis.origin.dtype)))


def step(obs: Observer, dyn: ReducedDynamics, carry, e):
    """One frame: (q, q̇, a) → the next for excitation ``e`` (NFIT,), solved to convergence.
    Returns the new carry and ``(q, u, A⁻¹)``: the state, the controls the tissue saw (muscles
    after activation dynamics) and the inverse step Hessian at the solution."""
    q, qd, a = carry
    model, dt = obs.model, dyn.dt
    nm = model.muscles.nmuscle
    a = _excite(model, a, e[:nm], dt)
    u = e.at[:nm].set(a)
    c = _controls(obs, u)
    args = (model, obs.basis, c)
    pred = q + dt * qd
    inertia = dyn.mass / dt**2 + dyn.damping / dt
    floor = 16 * jnp.finfo(q.dtype).eps * jnp.max(jnp.abs(obs.basis.origin))

    def energy(z):
        dp, dz = z - pred, z - q
        return (0.5 * dp @ dyn.mass @ dp / dt**2 + 0.5 * dz @ dyn.damping @ dz / dt
                + reduced_energy(z, args))

    def ainv_at(z):
        return positive_inverse(inertia + reduced_hessian(model, obs.basis, c, z), 1e-9)

    def cond(s):
        return (s[1] < NEWTON_STEPS) & (s[2] > jnp.maximum(obs.solver.tol, floor))

    def body(s):
        z, k, _ = s
        d = backtrack(energy, z, ainv_at(z) @ jax.grad(energy)(z))
        return z - d, k + 1, jnp.max(jnp.abs(d))

    z, _, _ = jax.lax.while_loop(cond, body, (pred, jnp.zeros((), jnp.int32),
                                             jnp.full((), jnp.inf, q.dtype)))
    return (z, (z - q) / dt, a), (z, u, ainv_at(z))


def _prior_residual(s: FitSettings, e):
    """The regularisers of the excitations (nframe, NFIT) as one residual vector."""
    parts = [p.ravel() for p in activation_prior(s, e)]
    if s.temporal_weight > 0:
        parts.append(jnp.sqrt(s.temporal_weight) * (e[1:] - e[:-1]).ravel())
    return jnp.concatenate(parts)


@eqx.filter_jit
def rollout(obs: Observer, dyn: ReducedDynamics, carry0, excitations):
    """``(qs (nframe, r), us (nframe, NFIT))``: the converged rollout of ``excitations``."""
    _, (qs, us, _) = jax.lax.scan(lambda c, e: step(obs, dyn, c, e), carry0, excitations)
    return qs, us


@eqx.filter_jit
def sequence_residual(e, obs, dyn, carry0, s: FitSettings, target, weight, poses):
    """The stacked residual of the clip: every frame's weighted px error of the rollout of
    ``e`` (nframe, NFIT), then the regularisers (its squared norm is the sequence cost)."""
    qs, us = rollout(obs, dyn, carry0, e)
    data = jax.vmap(lambda u, q, p, t, w: data_residual(obs, u, p, q, t, w, s.robust_px))(
        us, qs, poses, target, weight)
    return jnp.concatenate([data.ravel(), _prior_residual(s, e)])


@eqx.filter_jit
def sequence_jacobian(e, obs, dyn, carry0, s: FitSettings, target, weight, poses):
    """``(residual, Jacobian (m, nframe·NFIT))`` of :func:`sequence_residual` at ``e``, the
    Jacobian by forward sensitivities of the converged steps (see the module docstring)."""
    model, dt = obs.model, dyn.dt
    nframe, nm = e.shape[0], model.muscles.nmuscle
    n = nframe * NFIT
    select = jnp.asarray(coupling_columns(model)[:, None] == FIT_INDEX[None, :], e.dtype)
    inertia = dyn.mass / dt**2 + dyn.damping / dt

    def frame(carry, xs):
        state, sq, sqd, sa = carry
        k, pose, tgt, w = xs
        ek = e[k]
        new_state, (q, u, ainv) = step(obs, dyn, state, ek)
        a_prev = state[2]
        alpha = jax.jvp(lambda a: _excite(model, a, ek[:nm], dt), (a_prev,),
                        (jnp.ones_like(a_prev),))[1]
        beta = jax.jvp(lambda x: _excite(model, a_prev, x, dt), (ek[:nm],),
                       (jnp.ones_like(a_prev),))[1]
        de = jax.nn.one_hot(k * NFIT + jnp.arange(NFIT), n, dtype=e.dtype)  # (NFIT, n)
        da = alpha[:, None] * sa + beta[:, None] * de[:nm]
        du = jnp.concatenate([da, de[nm:]])
        coupling = control_coupling(model, obs.basis, _controls(obs, u), q) @ select
        dq = ainv @ (inertia @ sq + dyn.mass @ sqd / dt - coupling @ du)
        res = lambda uu, qq: data_residual(obs, uu, pose, qq, tgt, w, s.robust_px)  # noqa: E731
        jac = jax.jacfwd(res)(u, q) @ du + jax.jacfwd(res, argnums=1)(u, q) @ dq
        return (new_state, dq, (dq - sq) / dt, da), (res(u, q), jac)

    r = obs.basis.rank
    zeros = (jnp.zeros((r, n), e.dtype), jnp.zeros((r, n), e.dtype),
             jnp.zeros((nm, n), e.dtype))
    _, (data, jac) = jax.lax.scan(frame, (carry0, *zeros),
                                  (jnp.arange(nframe), poses, target, weight))
    prior = _prior_residual(s, e)
    prior_jac = jax.jacfwd(lambda x: _prior_residual(s, x))(e).reshape(-1, n)
    return (jnp.concatenate([data.ravel(), prior]),
            jnp.concatenate([jac.reshape(-1, n), prior_jac]))


@jax.jit
def _box_qp(h, g, lo, hi):
    """argmin ½ dᵀ h d + gᵀ d (the Gauss–Newton model of the cost, halved) within lo ≤ d ≤ hi."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")

    qp = jaxopt.BoxCDQP(maxiter=500, tol=1e-10)
    return qp.run(jnp.zeros_like(g), params_obj=(h, g), params_ineq=(lo, hi)).params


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
                 settings: FitSettings | None = None, max_steps: int = 8) -> SequenceFit:
    """Fit the excitation sequence of a clip from its per-frame fit ``frame_fit``
    (a :class:`~facejax.fit.frame.FrameFit`: the start and frame 0's state) by box-constrained
    Gauss–Newton on the rollout (at most ``max_steps`` steps, each one rollout with its
    sensitivities and a back-tracked line search of rollouts)."""
    settings = FitSettings() if settings is None else settings
    dtype = obs.basis.origin.dtype
    dyn = reduced_dynamics(obs, 1.0 / fps)
    nm = obs.model.muscles.nmuscle
    carry0 = (jnp.asarray(frame_fit.q[0], dtype), jnp.zeros(obs.basis.rank, dtype),
              jnp.asarray(frame_fit.u[0, :nm], dtype))
    lo, hi = (np.broadcast_to(b, (len(uv), NFIT)).ravel() for b in fit_bounds())
    args = (obs, dyn, carry0, settings, jnp.asarray(uv, dtype), jnp.asarray(confidence, dtype),
            jnp.asarray(poses, dtype))

    t = time.perf_counter()
    e = np.clip(np.asarray(frame_fit.u, np.float64), lo.reshape(-1, NFIT), hi.reshape(-1, NFIT))
    r, jac = (np.asarray(a, np.float64) for a in sequence_jacobian(jnp.asarray(e, dtype), *args))
    f = float(r @ r)
    steps, converged = 0, False
    while steps < max_steps and not converged:
        g = jac.T @ r
        h = jac.T @ jac
        h += 1e-9 * np.trace(h) / len(h) * np.eye(len(h))
        d = np.asarray(_box_qp(h, g, lo - e.ravel(), hi - e.ravel()), np.float64)
        predicted = -(2 * g @ d + d @ h @ d)
        if predicted <= settings.tol * f:
            converged = True
            break
        t_step, accepted = 1.0, False
        while t_step > 1e-3:
            e_try = e + t_step * d.reshape(e.shape)
            r_try = np.asarray(sequence_residual(jnp.asarray(e_try, dtype), *args), np.float64)
            f_try = float(r_try @ r_try)
            if f_try <= f + 1e-4 * t_step * 2 * (g @ d):
                accepted = True
                break
            t_step *= 0.5
        steps += 1
        if not accepted:
            break
        converged = f - f_try <= settings.tol * f
        e = e_try
        if converged or steps >= max_steps:  # the last step's Jacobian would go unused
            break
        r, jac = (np.asarray(a, np.float64)
                  for a in sequence_jacobian(jnp.asarray(e, dtype), *args))
        f = float(r @ r)
    qs, us = rollout(obs, dyn, carry0, jnp.asarray(e, dtype))
    sec = time.perf_counter() - t
    uvs = jax.vmap(lambda u, q, p: project_points(obs, p, points_3d(obs, u, q)))(
        us, qs, jnp.asarray(poses, dtype))
    err = np.linalg.norm(np.asarray(uvs) - uv, axis=-1)
    m = confidence > 0
    res_px = np.sum(np.where(m, err, 0), 1) / np.maximum(m.sum(1), 1)
    return SequenceFit(excitation=e, activation=np.asarray(us, np.float64),
                       q=np.asarray(qs, np.float64), pose=np.asarray(poses, np.float64),
                       residual_px=res_px, iterations=steps, converged=converged, seconds=sec)
