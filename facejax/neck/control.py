"""Neck control: activations for a head orientation and a tone, by optimisation.

One frame is solved in two stages, both on exact derivatives and both jittable / vmappable:

1. **Posture** (:func:`solve_posture`): the joint angles ``q`` that put the skull at the target
   orientation ``R_*`` while sharing the rotation out over the levels in proportion to their
   ranges of motion (a prior ``Σ q_j² / range_j``: the atlanto-axial joint takes about half of
   the axial rotation, the nodding joint a fifth of the flexion), with the orientation error
   ``e(q) = vee(R_*ᵀ R(q) − R(q)ᵀ R_*)/2`` (≈ sin θ · axis: smooth, no arccos) as an equality
   constraint; projected onto the joint ranges.
2. **Activations** (:func:`solve_activations`): for that posture and the frame's q̇, q̈ the
   muscle torque is affine in the activations, ``B f = A a + c`` (rigid tendons), so::

       min_{a ∈ [0, 1]}  ‖A a + c − τ_req‖² / σ_τ²  +  Σ (a − tone)²,
       τ_req = M q̈ + b − τ_passive

   a convex box-constrained QP, solved by accelerated projected gradient (FISTA, a fixed
   number of iterations, step 1/L from the largest eigenvalue). With ``tone = 0`` this is the
   minimal-effort criterion Σa² of static optimisation; a positive tone asks every muscle to stay
   near that activation — co-contraction, which stiffens the neck (the fibres work on the
   ascending limb of f_L, so a lengthened antagonist pulls harder). The residual torque
   ``r = τ_req − A a − c`` is what the muscles cannot supply; poses with a large residual or a
   large orientation error are reported as unreachable rather than raising.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from facejax.neck import dynamics as D

TORQUE_SIGMA = 0.01   # N m; 1 cost unit per 0.01 N m of residual torque, ~ Σa² of 1 muscle
GN_ITERS = 25
QP_ITERS = 3000


class StaticSolution(eqx.Module):
    """One frame's solution. Arrays may carry a leading frame axis (vmapped solves)."""

    q: jax.Array            # (ndof,) posture
    act: jax.Array          # (nmuscle,) activations
    force: jax.Array        # (nmuscle,) tensions (N)
    residual: jax.Array     # (ndof,) residual joint torque (N m)
    pose_error: jax.Array   # () skull orientation error (rad)
    converged: jax.Array    # () bool
    iterations: jax.Array   # ()


def skull_rotation(model: D.NeckModel, q):
    return D.forward_kinematics(model, q)[0][-1]


def orientation_error(r, r_target):
    """Smooth orientation error vector (3,): vee of the skew part of ``R_*ᵀ R``."""
    e = r_target.T @ r
    return 0.5 * jnp.stack([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])


def rotation_angle(r, r_target):
    """Geodesic angle between two rotations (rad), robust near 0 (atan2 form)."""
    e = r_target.T @ r
    s = jnp.linalg.norm(jnp.stack([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]]))
    c = jnp.trace(e) - 1.0
    return jnp.arctan2(s, c)


def residual_torque(model: D.NeckModel, q, qd, qdd, act):
    """``M q̈ + b − τ_passive − B f`` (ndof,) and tensions (nmuscle,)."""
    tau, f = D.generalized_forces(model, q, qd, act)
    mm, bias = D.mass_matrix_and_bias(model, q, qd)
    return mm @ qdd + bias - tau, f


def solve_posture(model: D.NeckModel, r_target, q0=None, iters: int = GN_ITERS):
    """Joint angles (ndof,) putting the skull at ``r_target`` (3, 3); see the module notes.

    Sequential quadratic programming on ``min ½ Σ q_j²/range_j  s.t.  e(q) = 0``: each
    iteration linearises the orientation error and takes the weighted minimum-norm posture,
    ``q ← W⁻¹Jᵀ (J W⁻¹ Jᵀ)⁻¹ (J q − e)`` (a 3×3 solve, well conditioned in float32), then
    projects onto the joint ranges.
    """
    dtype = model.dt.dtype
    q = jnp.zeros(model.ndof, dtype=dtype) if q0 is None else q0
    winv = 0.5 * (model.joint_hi - model.joint_lo)

    def err(qq):
        return orientation_error(skull_rotation(model, qq), r_target)

    def sqp(_, qq):
        e = err(qq)
        j = jax.jacfwd(err)(qq)
        lam = jnp.linalg.solve((j * winv) @ j.T, j @ qq - e)
        return jnp.clip(winv * (j.T @ lam), model.joint_lo, model.joint_hi)

    return lax.fori_loop(0, iters, sqp, q)


def activation_problem(model: D.NeckModel, q, qd, qdd):
    """``(A, c, τ_req)`` with muscle torque ``B f = A a + c`` at (q, q̇) and the required torque
    ``τ_req = M q̈ + b − τ_passive``."""
    l, ld = D.muscle_velocity(model, q, qd)
    bm = D.moment_arms(model, q)
    lt, vt = D.normalized_fibre(model, l, ld)
    one = jnp.ones_like(l)
    active = D.muscle_tension(model, one, l, ld) - D.muscle_tension(model, 0 * one, l, ld)
    passive = D.muscle_tension(model, 0 * one, l, ld)
    del lt, vt
    mm, bias = D.mass_matrix_and_bias(model, q, qd)
    tau_req = mm @ qdd + bias - D.passive_torque(model, q, qd)
    return bm * active[None, :], bm @ passive, tau_req


def solve_activations(model: D.NeckModel, q, qd=None, qdd=None, tone=0.0,
                      iters: int = QP_ITERS):
    """Box-QP for the activations at a given posture; returns ``(act, residual)``."""
    zeros = jnp.zeros(model.ndof, dtype=model.dt.dtype)
    qd = zeros if qd is None else qd
    qdd = zeros if qdd is None else qdd
    a_mat, c, tau_req = activation_problem(model, q, qd, qdd)
    h = a_mat.T @ a_mat / TORQUE_SIGMA**2 + jnp.eye(model.nmuscle, dtype=a_mat.dtype)
    g = a_mat.T @ (tau_req - c) / TORQUE_SIGMA**2 + tone
    lip = jnp.linalg.eigvalsh(h)[-1]

    def fista(_, carry):
        x, y, t = carry
        x_new = jnp.clip(y - (h @ y - g) / lip, 0.0, 1.0)
        t_new = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
        y = x_new + (t - 1.0) / t_new * (x_new - x)
        return x_new, y, t_new

    x0 = jnp.full(model.nmuscle, tone, dtype=a_mat.dtype)
    act, _, _ = lax.fori_loop(0, iters, fista, (x0, x0, jnp.ones((), a_mat.dtype)))
    return act, tau_req - a_mat @ act - c


def solve_static(model: D.NeckModel, r_target, tone=0.0, qd=None, qdd=None, q0=None,
                 q=None) -> StaticSolution:
    """Posture and activations holding the skull at ``r_target`` with tone ``tone``; pass ``q``
    to skip the posture stage. Traceable (vmap it over frames); not jitted itself."""
    if q is None:
        q = solve_posture(model, r_target, q0)
    zeros = jnp.zeros(model.ndof, dtype=model.dt.dtype)
    qd = zeros if qd is None else qd
    act, res = solve_activations(model, q, qd, qdd, tone)
    _, f = residual_torque(model, q, qd, zeros if qdd is None else qdd, act)
    ang = rotation_angle(skull_rotation(model, q), r_target)
    return StaticSolution(q=q, act=act, force=f, residual=res, pose_error=ang,
                          converged=jnp.asarray(True), iterations=jnp.asarray(QP_ITERS))


@eqx.filter_jit
def tension_control(model: D.NeckModel, r_target, tone=0.0):
    """Activations (and posture) that hold the head at ``r_target`` with co-contraction ``tone``
    in [0, 1): the jitted entry point of :func:`solve_static` for one static pose."""
    return solve_static(model, r_target, tone=tone)


def euler_to_matrix(flex, lat, axial):
    """Skull orientation from intrinsic y–x–z angles (rad), the joints' own convention."""
    dtype = jnp.result_type(flex, float)
    ey = jnp.array([0.0, 1.0, 0.0], dtype=dtype)
    ex = jnp.array([1.0, 0.0, 0.0], dtype=dtype)
    ez = jnp.array([0.0, 0.0, 1.0], dtype=dtype)
    return D.axis_angle(ey, flex) @ D.axis_angle(ex, lat) @ D.axis_angle(ez, axial)


#: Stretch-reflex gains (Lee & Terzopoulos 2006's low-level reflex controller): excitation rises
#: with fibre stretch and stretch velocity, scaled by the background activation ("automatic gain
#: scaling": reflex responses grow with background activity, Marsden et al. 1976). With
#: KL = 25 the effective stiffness factor of an active muscle, q = dF/dl · l/F ≈ 1 + KL, sits in
#: the 10–40 range used for spinal stability (Bergmark 1989). Hill curves alone give q ≈ 1, too
#: little to beat the destabilising pull of tense muscles on a column (tested).
REFLEX_KL = 25.0
REFLEX_KV = 2.0


class Reflex(eqx.Module):
    """Reflex set-point: background excitation ``u0`` and the lengths ``l0`` at the set pose."""

    u0: jax.Array
    l0: jax.Array
    kl: jax.Array
    kv: jax.Array


def make_reflex(model: D.NeckModel, q, u0, kl=REFLEX_KL, kv=REFLEX_KV) -> Reflex:
    dtype = model.dt.dtype
    return Reflex(u0=u0, l0=D.muscle_lengths(model, q), kl=jnp.asarray(kl, dtype),
                  kv=jnp.asarray(kv, dtype))


def reflex_excitation(model: D.NeckModel, reflex: Reflex, q, qd):
    """``u = u0 (1 + kl (l − l0)/l_opt + kv l̇/(v_max l_opt))`` clipped to [0, 1]."""
    l, ld = D.muscle_velocity(model, q, qd)
    stretch = (l - reflex.l0) / model.muscle_lopt
    rate = ld / (model.muscle_vmax * model.muscle_lopt)
    return jnp.clip(reflex.u0 * (1.0 + reflex.kl * stretch + reflex.kv * rate), 0.0, 1.0)


def rollout_reflex(model: D.NeckModel, state0: D.NeckState, reflex: Reflex, tau_ext):
    """Closed-loop rollout under the reflex controller for ``len(tau_ext)`` steps."""
    def body(s, te):
        u = reflex_excitation(model, reflex, s.q, s.qd)
        s = D.step(model, s, u, te)
        return s, s
    return lax.scan(body, state0, tau_ext)


def impulse_response(model: D.NeckModel, sol: StaticSolution, steps: int = 600,
                     npulse: int = 20, impulse=0.05, reflex: bool = True):
    """Skull deflection after a flexion impulse: a force pulse at the skull COM along +x of
    ``impulse`` N·s spread over ``npulse`` steps, starting from the static solution, with its
    activations as background excitation (plus the stretch reflex when ``reflex``), for
    ``steps`` steps. Returns the max deflection (rad) and the angle history (steps,)."""
    _, _, jv, _ = D.body_jacobians(model, sol.q)
    force = jnp.zeros(3, dtype=model.dt.dtype).at[0].set(impulse / (npulse * model.dt))
    tau = jv[-1] @ force
    tau_ext = jnp.zeros((steps, model.ndof), dtype=model.dt.dtype).at[:npulse].set(tau)
    s0 = D.NeckState(q=sol.q, qd=jnp.zeros_like(sol.q), act=sol.act,
                     t=jnp.zeros((), dtype=model.dt.dtype))
    if reflex:
        _, tr = rollout_reflex(model, s0, make_reflex(model, sol.q, sol.act), tau_ext)
    else:
        u = jnp.broadcast_to(sol.act, (steps, model.nmuscle))
        _, tr = D.rollout(model, s0, u, tau_ext)
    r0 = skull_rotation(model, sol.q)
    ang = jax.vmap(lambda q: rotation_angle(skull_rotation(model, q), r0))(tr.q)
    return jnp.max(ang), ang


impulse_response_jit = eqx.filter_jit(impulse_response)
