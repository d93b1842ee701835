"""Articulated dynamics of the neck: ``M(q) q̈ + b(q, q̇) = τ_passive(q, q̇) + B(q) f``.

Model and state
---------------
:class:`NeckModel` holds every physical parameter as a float array (gradients can be taken with
respect to any of them) and the topology as integer arrays; names, counts and the choice of
Hill curves are static. :class:`NeckState` is ``(q, qd, act, t)``: 24 joint angles (3 hinges ×
8 bodies, ordered body by body, flex/lat/axial, see :mod:`facejax.neck.skeleton`), their rates, and
the 72 muscle activations.

Algorithms
----------
- Kinematics is one ``lax.scan`` over the bodies (fixed-size 3×3 rotations, no Python loop over
  the chain in the traced program: XLA:CPU's compile time then does not grow with chain depth).
- Mass matrix: ``M = Σ_k m_k J_vkᵀ J_vk + J_ωkᵀ I_k J_ωk`` with the body Jacobians of a serial
  chain built as fixed-size arrays (hinge axis × lever arm, masked by the ancestor table). This is
  the joint-space inertia the composite-rigid-body algorithm computes recursively; for 8 bodies
  and 24 DOF the projected form costs the same order (O(n²)), vectorises to three einsums and
  differentiates cleanly.
- Bias forces ``b = Σ_k J_vkᵀ m_k (J̇_vk q̇ − g) + J_ωkᵀ (I_k J̇_ωk q̇ + ω_k × I_k ω_k)``: the
  Newton–Euler equations of every body at q̈ = 0 projected onto the joints — what RNEA returns for
  q̈ = 0 — with ``J̇ q̇`` from one ``jax.jvp`` of the body velocities along q̇. Both are checked
  against MuJoCo's ``qM`` and ``qfrc_bias`` in the tests.
- Integrator: semi-implicit Euler with implicit joint damping, exactly MuJoCo's ``Euler``
  integrator: ``(M + h D) q̈ = τ(q, q̇) − b``, ``q̇ ← q̇ + h q̈``, ``q ← q + h q̇``, ``a ← a + h ȧ``.
  Symplectic for the conservative part (bounded energy error, tested), unconditionally stable in
  the damping, and the exported MJCF integrates the same equations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_derivatives import SymbolicZero

from facejax.errors import FacejaxError
from facejax.muscles import hill
from facejax.neck.muscles import MuscleSpec, build_muscles, path_lengths
from facejax.neck.skeleton import HINGE_AXES, Skeleton, build_skeleton


class NeckModel(eqx.Module):
    """The neck: skeleton, passive joints and muscles. Build with :func:`make_neck`."""

    body_pos: jax.Array        # (nbody, 3) joint centre in the parent frame (m)
    body_mass: jax.Array       # (nbody,) kg
    body_com: jax.Array        # (nbody, 3) COM in the body frame (m)
    body_inertia: jax.Array    # (nbody, 3) principal moments along body axes (kg m²)
    joint_axis: jax.Array      # (nbody, 3, 3) hinge axes in the body frame, in order
    joint_stiffness: jax.Array  # (nbody*3,) N m / rad
    joint_damping: jax.Array   # (nbody*3,) N m s / rad
    joint_lo: jax.Array        # (nbody*3,) rad
    joint_hi: jax.Array        # (nbody*3,) rad
    joint_limit_k: jax.Array   # () N m / rad²
    dof_ancestor: jax.Array    # (nbody, nbody*3) 1 where the dof moves the body
    gravity: jax.Array         # (3,) m/s²
    dt: jax.Array              # () s
    point_body: jax.Array      # (npoint,) int, −1 = thorax
    point_pos: jax.Array       # (npoint, 3) in the body frame (m)
    seg_a: jax.Array           # (nseg,) int
    seg_b: jax.Array
    seg_muscle: jax.Array
    muscle_fmax: jax.Array     # (nmuscle,) N
    muscle_lopt: jax.Array     # m
    muscle_slack: jax.Array    # m
    muscle_vmax: jax.Array     # l_opt / s
    muscle_tau_act: jax.Array  # s
    muscle_tau_deact: jax.Array  # s
    act_smoothing: jax.Array   # () width of the activation/deactivation blend
    curves: str = eqx.field(static=True, default="degroote")
    mj_lmin: float = eqx.field(static=True, default=hill.MJ_LMIN)
    mj_lmax: float = eqx.field(static=True, default=hill.MJ_LMAX)
    mj_fpmax: float = eqx.field(static=True, default=hill.MJ_FPMAX)
    mj_fvmax: float = eqx.field(static=True, default=hill.MJ_FVMAX)
    body_names: tuple = eqx.field(static=True, default=())
    muscle_names: tuple = eqx.field(static=True, default=())
    muscle_groups: tuple = eqx.field(static=True, default=())

    @property
    def nbody(self) -> int:
        return len(self.body_names)

    @property
    def ndof(self) -> int:
        return 3 * len(self.body_names)

    @property
    def nmuscle(self) -> int:
        return len(self.muscle_names)


class NeckState(eqx.Module):
    """Dynamic state: joint angles ``q`` (ndof,), rates ``qd`` (ndof,), activations ``act``
    (nmuscle,), time ``t`` (s)."""

    q: jax.Array
    qd: jax.Array
    act: jax.Array
    t: jax.Array


def make_neck(skel: Skeleton | None = None, muscles: MuscleSpec | None = None,
              curves: str = "degroote", act_smoothing: float = hill.MJ_TIMECONST[0] * 0 + 0.1,
              dtype=None) -> NeckModel:
    """Assemble a :class:`NeckModel` from host-side specs (defaults: the generic adult neck).

    ``curves``: ``"degroote"`` (smooth, default) or ``"mujoco"`` (MuJoCo's piecewise curves, used
    to cross-check against the exported MJCF, which can only express MuJoCo's muscle).
    """
    if curves not in hill.CURVES:
        raise FacejaxError(f"neck: unknown muscle curves {curves!r}; expected one of {hill.CURVES}")
    skel = skel or build_skeleton()
    muscles = muscles or build_muscles(skel)
    nb = skel.nbody
    dof_body = np.repeat(np.arange(nb), 3)
    anc = (dof_body[None, :] <= np.arange(nb)[:, None]).astype(float)

    def f(x):
        return jnp.asarray(np.asarray(x, dtype=float), dtype=dtype)

    def i(x):
        return jnp.asarray(np.asarray(x, dtype=np.int32))

    return NeckModel(
        body_pos=f(skel.body_pos), body_mass=f(skel.body_mass), body_com=f(skel.body_com),
        body_inertia=f(skel.body_inertia), joint_axis=f(np.broadcast_to(HINGE_AXES, (nb, 3, 3))),
        joint_stiffness=f(skel.joint_stiffness.reshape(-1)),
        joint_damping=f(skel.joint_damping.reshape(-1)),
        joint_lo=f(skel.joint_lo.reshape(-1)), joint_hi=f(skel.joint_hi.reshape(-1)),
        joint_limit_k=f(skel.joint_limit_k), dof_ancestor=f(anc), gravity=f(skel.gravity),
        dt=f(skel.dt), point_body=i(muscles.point_body), point_pos=f(muscles.point_pos),
        seg_a=i(muscles.seg_a), seg_b=i(muscles.seg_b), seg_muscle=i(muscles.seg_muscle),
        muscle_fmax=f(muscles.fmax), muscle_lopt=f(muscles.lopt), muscle_slack=f(muscles.slack),
        muscle_vmax=f(muscles.vmax), muscle_tau_act=f(muscles.tau_act),
        muscle_tau_deact=f(muscles.tau_deact), act_smoothing=f(act_smoothing),
        curves=curves, body_names=tuple(skel.body_names), muscle_names=tuple(muscles.names),
        muscle_groups=tuple(muscles.groups),
    )


def rest_state(model: NeckModel, act: float = 0.0) -> NeckState:
    """The default pose (q = 0, the MJCF's qpos0) at rest with uniform activation ``act``."""
    z = jnp.zeros(model.ndof, dtype=model.dt.dtype)
    return NeckState(q=z, qd=z, act=jnp.full(model.nmuscle, act, dtype=model.dt.dtype),
                     t=jnp.zeros((), dtype=model.dt.dtype))


# --------------------------------------------------------------------------------------------
# kinematics
# --------------------------------------------------------------------------------------------


def _skew(w):
    z = jnp.zeros_like(w[..., 0])
    return jnp.stack([
        jnp.stack([z, -w[..., 2], w[..., 1]], -1),
        jnp.stack([w[..., 2], z, -w[..., 0]], -1),
        jnp.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def axis_angle(axis, angle):
    """Rotation matrix about a unit ``axis`` by ``angle`` (Rodrigues)."""
    k = _skew(axis)
    eye = jnp.eye(3, dtype=k.dtype)
    return eye + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def _fk_scan(body_pos, joint_axis, q):
    """Reference forward kinematics: one ``lax.scan`` up the chain."""
    nb = body_pos.shape[0]
    qb = q.reshape(nb, 3).astype(body_pos.dtype)

    def up(carry, x):
        r_par, p_par = carry
        pos, qi, axes = x
        p = p_par + r_par @ pos
        r = r_par
        ws = []
        for k in range(3):  # the three hinges of one joint
            ws.append(r @ axes[k])
            r = r @ axis_angle(axes[k], qi[k])
        return (r, p), (r, p, jnp.stack(ws))

    init = (jnp.eye(3, dtype=body_pos.dtype), jnp.zeros(3, dtype=body_pos.dtype))
    _, (r, p, w) = lax.scan(up, init, (body_pos, qb, joint_axis))
    return r, p, w


@jax.custom_jvp
def _fk(body_pos, joint_axis, q):
    return _fk_scan(body_pos, joint_axis, q)


def _fk_jvp(primals, tangents):
    # Tangent along q from the geometric Jacobian of a serial chain of hinges (exact, and a
    # few fixed-size einsums instead of differentiating through the scan, which XLA:CPU runs
    # slowly when batched by jacfwd); tangents along model parameters, if any, fall back to
    # differentiating the scan itself.
    body_pos, joint_axis, q = primals
    dpos, daxis, dq = tangents
    r, p, w = _fk(body_pos, joint_axis, q)
    nb = body_pos.shape[0]
    nd = 3 * nb
    tr = jnp.zeros_like(r)
    tp = jnp.zeros_like(p)
    tw = jnp.zeros_like(w)
    if not isinstance(dq, SymbolicZero):
        dof_body = np.repeat(np.arange(nb), 3)
        before = jnp.asarray(np.tril(np.ones((nd, nd)), -1), dtype=r.dtype)        # j' < j
        upto = jnp.asarray(dof_body[None, :] <= np.arange(nb)[:, None], dtype=r.dtype)
        below = jnp.asarray(dof_body[None, :] < np.arange(nb)[:, None], dtype=r.dtype)
        wf = w.reshape(nd, 3)
        wt = wf * dq.astype(r.dtype)[:, None]
        tw = tw + jnp.cross(before @ wt, wf).reshape(nb, 3, 3)
        tr = tr + _skew(upto @ wt) @ r
        anchor = jnp.repeat(p, 3, axis=0)
        lever = p[:, None, :] - anchor[None]                                     # (nb, nd, 3)
        tp = tp + jnp.einsum("bd,bdi->bi", below, jnp.cross(wt[None], lever))
    if not (isinstance(dpos, SymbolicZero) and isinstance(daxis, SymbolicZero)):
        dpos = jnp.zeros_like(body_pos) if isinstance(dpos, SymbolicZero) else dpos
        daxis = jnp.zeros_like(joint_axis) if isinstance(daxis, SymbolicZero) else daxis
        _, (a, b, c) = jax.jvp(lambda x, y: _fk_scan(x, y, q), (body_pos, joint_axis),
                               (dpos, daxis))
        tr, tp, tw = tr + a, tp + b, tw + c
    return (r, p, w), (tr, tp, tw)


_fk.defjvp(_fk_jvp, symbolic_zeros=True)


def forward_kinematics(model: NeckModel, q):
    """Body rotations ``R`` (nbody, 3, 3), joint centres ``p`` (nbody, 3) and world hinge axes
    ``w`` (nbody, 3, 3) for joint angles ``q`` (ndof,): one ``lax.scan`` up the chain, with
    the exact geometric Jacobian as its derivative along ``q``."""
    return _fk(model.body_pos, model.joint_axis, q)


def body_jacobians(model: NeckModel, q):
    """World rotations, COMs and COM Jacobians: ``R`` (nb,3,3), ``c`` (nb,3), ``Jv``, ``Jw``
    (nb, ndof, 3): v_com = Jv q̇, ω = Jw q̇ for every body."""
    r, p, w = forward_kinematics(model, q)
    c = p + jnp.einsum("bij,bj->bi", r, model.body_com)
    wd = w.reshape(model.ndof, 3)
    anchor = jnp.repeat(p, 3, axis=0)
    mask = model.dof_ancestor[..., None]
    jw = mask * wd[None]
    jv = mask * jnp.cross(wd[None], c[:, None, :] - anchor[None])
    return r, c, jv, jw


def mass_matrix_and_bias(model: NeckModel, q, qd):
    """Joint-space inertia ``M`` (ndof, ndof) and bias ``b`` (ndof,) (Coriolis, centrifugal and
    gravity), such that ``M q̈ + b`` is the joint torque the motion needs."""

    def kin(qq):
        r, c, jv, jw = body_jacobians(model, qq)
        return (r, jv, jw), (jnp.einsum("bdi,d->bi", jv, qd), jnp.einsum("bdi,d->bi", jw, qd))

    def vel(qq):
        return kin(qq)[1]

    (r, jv, jw), (v, om) = kin(q)
    _, (acc, alpha) = jax.jvp(vel, (q,), (qd,))
    iw = jnp.einsum("bij,bj,bkj->bik", r, model.body_inertia, r)
    m = model.body_mass
    mm = jnp.einsum("b,bdi,bei->de", m, jv, jv) + jnp.einsum("bdi,bij,bej->de", jw, iw, jw)
    force = m[:, None] * (acc - model.gravity)
    lw = jnp.einsum("bij,bj->bi", iw, om)
    torque = jnp.einsum("bij,bj->bi", iw, alpha) + jnp.cross(om, lw)
    bias = jnp.einsum("bdi,bi->d", jv, force) + jnp.einsum("bdi,bi->d", jw, torque)
    return mm, bias


def body_poses(model: NeckModel, q):
    """World position of each body frame (nbody, 3) and rotation (nbody, 3, 3)."""
    r, p, _ = forward_kinematics(model, q)
    return p, r


def point_positions(model: NeckModel, q):
    """World positions of all muscle path points (npoint, 3)."""
    r, p, _ = forward_kinematics(model, q)
    r_all = jnp.concatenate([jnp.eye(3, dtype=r.dtype)[None], r])
    p_all = jnp.concatenate([jnp.zeros((1, 3), dtype=p.dtype), p])
    idx = model.point_body + 1
    return p_all[idx] + jnp.einsum("pij,pj->pi", r_all[idx], model.point_pos)


# --------------------------------------------------------------------------------------------
# forces
# --------------------------------------------------------------------------------------------


def passive_torque(model: NeckModel, q, qd):
    """Joint springs, dampers and smooth limits (ndof,), N m."""
    over = jnp.maximum(q - model.joint_hi, 0.0)
    under = jnp.maximum(model.joint_lo - q, 0.0)
    limit = -model.joint_limit_k * (over * over - under * under)
    return -model.joint_stiffness * q - model.joint_damping * qd + limit


def passive_energy(model: NeckModel, q):
    """Potential energy of the joint springs and limits (J)."""
    over = jnp.maximum(q - model.joint_hi, 0.0)
    under = jnp.maximum(model.joint_lo - q, 0.0)
    return (0.5 * jnp.sum(model.joint_stiffness * q * q)
            + model.joint_limit_k / 3.0 * jnp.sum(over**3 + under**3))


def muscle_lengths(model: NeckModel, q):
    """Muscle–tendon path lengths (nmuscle,), m."""
    x = point_positions(model, q)
    return path_lengths(x, model.seg_a, model.seg_b, model.seg_muscle, model.nmuscle)


def muscle_length_jacobian(model: NeckModel, q):
    """Lengths ``l`` (nmuscle,) and ``∂l/∂q`` (nmuscle, ndof) by forward-mode autodiff."""
    def f(qq):
        l = muscle_lengths(model, qq)
        return l, l
    jac, l = jax.jacfwd(f, has_aux=True)(q)
    return l, jac


def moment_arms(model: NeckModel, q):
    """Moment-arm matrix ``B(q) = −(∂l/∂q)ᵀ`` (ndof, nmuscle), m: joint torque = B f."""
    return -muscle_length_jacobian(model, q)[1].T


def normalized_fibre(model: NeckModel, l, ld):
    """Normalised fibre length l̃ and velocity ṽ for rigid tendons."""
    lt = (l - model.muscle_slack) / model.muscle_lopt
    vt = ld / (model.muscle_vmax * model.muscle_lopt)
    return lt, vt


def muscle_tension(model: NeckModel, act, l, ld):
    """Hill-type tension (nmuscle,), N, with the model's curves."""
    lt, vt = normalized_fibre(model, l, ld)
    if model.curves == "mujoco":
        fl = hill.mj_active_force_length(lt, model.mj_lmin, model.mj_lmax)
        fv = hill.mj_force_velocity(vt, model.mj_fvmax)
        fpe = hill.mj_passive_force_length(lt, model.mj_lmax, model.mj_fpmax)
    else:
        fl = hill.dgf_active_force_length(lt)
        fv = hill.dgf_force_velocity(vt)
        fpe = hill.dgf_passive_force_length(lt)
    return model.muscle_fmax * (act * fl * fv + fpe)


def activation_rate(model: NeckModel, u, act):
    """ȧ (nmuscle,), 1/s, for excitations ``u``."""
    return hill.activation_rate(u, act, model.muscle_tau_act, model.muscle_tau_deact,
                                model.act_smoothing)


def muscle_velocity(model: NeckModel, q, qd):
    """Lengths ``l`` and lengthening rates ``l̇ = (∂l/∂q) q̇`` (nmuscle,) by one forward-mode pass."""
    return jax.jvp(lambda z: muscle_lengths(model, z), (q,), (qd,))


def muscle_joint_torque(model: NeckModel, q, f):
    """Joint torque ``B(q) f = −(∂l/∂q)ᵀ f`` (ndof,) of tensions ``f`` by one reverse-mode pass
    (never forms the 72×24 moment-arm matrix)."""
    _, pullback = jax.vjp(lambda z: muscle_lengths(model, z), q)
    return -pullback(f.astype(q.dtype))[0]


def generalized_forces(model: NeckModel, q, qd, act):
    """Joint torque of passive joints and muscles (ndof,) and muscle tensions (nmuscle,)."""
    l, ld = muscle_velocity(model, q, qd)
    f = muscle_tension(model, act, l, ld)
    return passive_torque(model, q, qd) + muscle_joint_torque(model, q, f), f


def acceleration(model: NeckModel, q, qd, act, tau_ext=None, implicit_dt=None):
    """Joint accelerations q̈ (ndof,). With ``implicit_dt`` = h, solves (M + h D) q̈ = τ − b."""
    tau, _ = generalized_forces(model, q, qd, act)
    if tau_ext is not None:
        tau = tau + tau_ext
    mm, bias = mass_matrix_and_bias(model, q, qd)
    if implicit_dt is not None:
        mm = mm + jnp.diag(implicit_dt * model.joint_damping)
    return spd_solve(mm, tau - bias)


def spd_solve(mm, b):
    """``mm⁻¹ b`` for a symmetric positive definite ``mm`` (n, n): one Cholesky factorisation,
    differentiated implicitly (``lax.custom_linear_solve``: the cotangent is one more solve
    with the same factor and an outer product for ``mm``) instead of through the factorisation.
    Same values as ``cho_solve``; a batch of VJPs (a Jacobian by ``vmap``) then costs about one
    VJP instead of ~10 on XLA:CPU, whose batched triangular solves are slow (measured)."""
    chol = jax.scipy.linalg.cho_factor(mm)
    return lax.custom_linear_solve(lambda x: mm @ x, b,
                                   lambda _, y: jax.scipy.linalg.cho_solve(chol, y),
                                   symmetric=True)


# --------------------------------------------------------------------------------------------
# time stepping
# --------------------------------------------------------------------------------------------


def step(model: NeckModel, state: NeckState, u, tau_ext=None) -> NeckState:
    """One semi-implicit Euler step with implicit damping (MuJoCo's ``Euler``). ``u``: excitations
    (nmuscle,) in [0, 1]; ``tau_ext``: optional external joint torque (ndof,)."""
    h = model.dt
    qdd = acceleration(model, state.q, state.qd, state.act, tau_ext, implicit_dt=h)
    qd = state.qd + h * qdd
    q = state.q + h * qd
    act = state.act + h * activation_rate(model, u, state.act)
    return NeckState(q=q, qd=qd, act=act, t=state.t + h)


def rollout(model: NeckModel, state0: NeckState, excitations, tau_ext=None):
    """Integrate ``len(excitations)`` steps; returns ``(final_state, trajectory)`` where the
    trajectory is a :class:`NeckState` with a leading time axis (the state after each step).
    Not jitted: wrap it (see :func:`simulate`)."""
    if tau_ext is None:
        def body(s, u):
            s = step(model, s, u)
            return s, s
        return lax.scan(body, state0, excitations)

    def body_ext(s, x):
        u, te = x
        s = step(model, s, u, te)
        return s, s
    return lax.scan(body_ext, state0, (excitations, tau_ext))


def final_state(model: NeckModel, state0: NeckState, excitation, steps: int) -> NeckState:
    """The state after ``steps`` (static) steps of the constant ``excitation`` (nmuscle,):
    :func:`rollout` without the trajectory, whose per-step stores cost ~15 % of a gradient
    through 500 steps (measured). Not jitted."""
    def body(s, _):
        return step(model, s, excitation), None

    return lax.scan(body, state0, None, length=steps)[0]


@eqx.filter_jit
def simulate(model: NeckModel, state0: NeckState, excitations, tau_ext=None):
    """Jitted :func:`rollout`: ``excitations`` (T, nmuscle) → ``(final_state, trajectory)``."""
    return rollout(model, state0, excitations, tau_ext)


# --------------------------------------------------------------------------------------------
# diagnostics (host side)
# --------------------------------------------------------------------------------------------


def kinetic_energy(model: NeckModel, q, qd):
    mm, _ = mass_matrix_and_bias(model, q, jnp.zeros_like(qd))
    return 0.5 * qd @ mm @ qd


def gravity_energy(model: NeckModel, q):
    _, c, _, _ = body_jacobians(model, q)
    return -jnp.sum(model.body_mass * (c @ model.gravity))


def total_energy(model: NeckModel, q, qd):
    """Kinetic + gravitational + joint-spring energy (J); muscles excluded."""
    return kinetic_energy(model, q, qd) + gravity_energy(model, q) + passive_energy(model, q)


@eqx.filter_jit
def _linearised(model: NeckModel):
    q = jnp.zeros(model.ndof, dtype=model.dt.dtype)
    mm, _ = mass_matrix_and_bias(model, q, q)
    k = jax.hessian(lambda qq: passive_energy(model, qq) + gravity_energy(model, qq))(q)
    return mm, k


def stability_limit(model: NeckModel) -> float:
    """Largest stable time step of the undamped, linearised neck about q = 0 (s): 2/ω_max."""
    mm, k = _linearised(model)
    ev = np.linalg.eigvals(np.linalg.solve(np.asarray(mm, float), np.asarray(k, float)))
    omega = float(np.sqrt(np.max(np.abs(ev))))
    return 2.0 / omega


def check_stability(model: NeckModel, safety: float = 0.5) -> None:
    """Refuse a time step above ``safety`` × the stability limit with an actionable message."""
    limit = stability_limit(model)
    dt = float(model.dt)
    if dt > safety * limit:
        raise FacejaxError(
            f"neck.dt = {dt:g} s is unstable for these joint springs (limit {limit:.3g} s); "
            f"use dt <= {safety * limit:.3g} s or softer springs")


def neck_from_config(neck, dtype=None) -> NeckModel:
    """The neck of a ``[neck]`` section (:class:`facejax.config.NeckConfig`, or its dict): the
    skeleton's spring scale, the time step and the Hill curves, with the time step checked
    against the stability limit."""
    get = neck.get if isinstance(neck, dict) else lambda k: getattr(neck, k)
    skel = build_skeleton(stiffness_scale=get("stiffness_scale"), dt=get("dt"))
    model = make_neck(skel, curves=get("curves"), dtype=dtype)
    check_stability(model)
    return model
