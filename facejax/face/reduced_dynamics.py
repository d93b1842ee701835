"""Backward Euler in the face's reduced subspace: frame-rate dynamics in real time.

The full implicit step (:class:`facejax.face.integrate.ImplicitEuler`) solves for every lattice
coordinate (40k on level 1) and costs ~0.3 s per 1/30 s step on two cores. Real-time
deformable simulation restricts the dynamics to a low-dimensional subspace instead
(Barbič & James 2005, "Real-time subspace integration for St. Venant–Kirchhoff deformable
models"): here the subspace of :mod:`facejax.face.reduced`, the static responses of every control,

    x(q, c) = carry(origin + Φ q, pose(c)),

so the same basis that fits video runs the face forward. Each step minimises backward Euler's
incremental potential restricted to it,

    E(q) = ½ ‖x(q) − x̂‖²_M / dt² + ½ (q − qₙ)ᵀ C_r (q − qₙ) / dt + Π(x(q); c),
    x̂ = xₙ + dt vₙ,

exactly for the inertia (``Mr = ΦᵀMΦ``, since the carry is rigid per bone) and the full
nonlinear potential Π (tissue, biphasic springs, volume, contact, muscles, gravity), with the
Rayleigh damping restricted once at the neutral face (``C_r = ΦᵀCΦ``, the reduced damping of
Barbič & James; the full step freezes C at the start of each step instead). The r ≈ 100–160
unknowns are solved by Newton iterations with a matrix interpolated in the controls from
reduced Hessians precomputed at each control's equilibria (:func:`control_stiffness`), each
update back-tracked on E, so a step with one update costs one full-lattice energy gradient
and one energy value per trial point (~8 and ~5 ms on level 1) and no sparse solve: 16–36 ms
per 1/30 s frame of a smile on level 1 (measured on this 2-core CPU on 2026-12-21, whose speed
varied twofold within the hour). A step's solution is differentiated by the implicit
function theorem (one small CG solve per tangent, preconditioned by the Newton matrix).

The time is in those two energy evaluations. Tried on level 1, measured and not used: the 84
leading modes of the 96 (no speed-up); an optimized cubature of the tissue energy (An, Kim &
James 2008), whose reduced forces were still 15 % off on its training poses with 550
elements, a smile's skin 4.1 mm off the exact step; the energies on x, y, z component arrays
(twice as slow as on (n, 3) rows); XLA:CPU's fusion emitters (~10 % faster steps, minutes of
compilation).

What the subspace cannot do: deformations outside the span of the snapshots (an arbitrary
external push) are projected away; :func:`facejax.face.reduced.subspace_error` measures the span.
"""

from __future__ import annotations

import hashlib
from functools import partial
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.atomic import load_or_build
from facejax.face.controls import NCONTROL, control_bounds, face_controls
from facejax.face.integrate import _MAX_HALVINGS, Integrator, step_dissipation
from facejax.face.model import (
    Controls,
    FaceModel,
    FaceState,
    _hinge,
    advance_activation,
    kinematic_pose,
    potential_energy,
)
from facejax.face.reduced import (
    ReducedBasis,
    ReducedSolver,
    cache_dir,
    carry,
    coupling_columns,
    model_key,
    reduced_hessian,
    snapshot_count,
    solve_reduced,
    uncarry,
)


class ReducedImplicitEuler(Integrator):
    """Backward Euler restricted to the subspace of ``rb`` (see the module docstring).

    Build it with :func:`reduced_integrator`. ``mass`` (r, r) kg and ``damping`` (r, r) N·s/m
    are the reduced mass and Rayleigh damping matrices; ``step_hessian`` (r, r) N/m the step's
    Hessian at the neutral face, and ``stiffness_slopes`` (2 nk, r²) N/m how the reduced
    stiffness changes with each bone-or-muscle control over the first and the second half of
    its range (from :func:`control_stiffness`, the Hessians at its equilibria alone at half
    and full range). Interpolated piecewise linearly in the step's controls, they give each
    step's first Newton matrix (an expression stiffens the biphasic tissue up
    to ~10x along some modes, so the neutral matrix alone overshoots; ``neutral_inverse`` (r, r)
    m/N, the neutral one's inverse, preconditions its solves). Each step runs at most
    ``iterations`` Newton updates with it (each back-tracked on E), from ``qₙ``, stopping when
    an update is below ``tol`` m; tangents solve to relative ``cg_rtol`` in at most
    ``cg_steps`` CG iterations.
    """

    min_chunk_frames: ClassVar[int] = 15

    rb: ReducedBasis
    mass: jax.Array
    damping: jax.Array
    step_hessian: jax.Array
    neutral_inverse: jax.Array
    stiffness_slopes: jax.Array
    dt: float
    iterations: int = 1
    tol: float = 1e-8
    cg_steps: int = 30
    cg_rtol: float = 1e-5

    def step(self, model: FaceModel, state: FaceState, controls: Controls) -> FaceState:
        state, controls, args = self.step_problem(model, state, controls)
        opts = (self.dt, self.iterations, self.tol, self.cg_steps, self.cg_rtol)
        # (Starting from qₙ, not an extrapolation: an inexact solve from a guess with more
        # momentum than qₙ let a smile run away on level 1.)
        matrices = jax.lax.stop_gradient((self.newton_matrix(model, controls),
                                          self.neutral_inverse))
        q = _solve_step(args, jax.lax.stop_gradient(args[6]), matrices, opts)
        x = lattice(args, q)
        return state.replace(x=x, v=(x - state.x) / self.dt, t=state.t + self.dt,
                             pose=kinematic_pose(controls))

    def step_problem(self, model: FaceModel, state: FaceState, controls: Controls):
        """``(state, controls, args)``: the state and controls with the activations advanced
        over the step, and the ``args`` of its :func:`step_energy` (``args[6]`` is qₙ)."""
        dt = self.dt
        rb = self.rb
        y_prev = uncarry(model, state.x, state.pose) - rb.origin
        state, controls = advance_activation(model, state, controls, dt)
        # x(q) = x0 + R (Φ q): the modes turn with the mandible node by node (the lids' shift
        # is a translation, in x0), so the carried modes RΦ are never formed; qₙ = Φᵀ yₙ and
        # the inertial term b = (RΦ)ᵀ M (x̂ − x0) come from one product with Φ together.
        # (Measured on level 1, alternating old and new in one process: 24–27 against
        # 29–35 ms per frame of a 30-frame smile, when forming RΦ each step.)
        x0 = carry(model, rb.origin, kinematic_pose(controls))  # x(0): no product with Φ
        turn = jax.lax.optimization_barrier(mode_turn(model, controls))
        xhat = state.x + dt * state.v
        load = rotate_modes(turn, model.node_mass[:, None] * (xhat - x0), inverse=True)
        phi = rb.basis.reshape(-1, rb.rank)
        q_prev, b = (jnp.stack([y_prev.reshape(-1), load.reshape(-1)], axis=1).T @ phi)
        return state, controls, (model, controls, x0, phi, turn, b, q_prev, self.mass,
                                 self.damping)

    def newton_matrix(self, model: FaceModel, controls: Controls) -> jax.Array:
        """(r, r) N/m: the step Hessian estimated for ``controls``."""
        u = jnp.clip(jnp.concatenate([controls.activation, kinematic_pose(controls)])
                     / _control_range(model), 0.0, 1.0)
        weights = jnp.concatenate([jnp.minimum(u, 0.5), jnp.maximum(u - 0.5, 0.0)]) * 2.0
        return self.step_hessian + (weights @ self.stiffness_slopes).reshape(
            self.step_hessian.shape)


def mode_turn(model: FaceModel, controls: Controls):
    """``(cos, sin, axis)``: each free node's rotation with the mandible under ``controls``
    ((nfree,), (nfree,), (3,)), the rotation :func:`facejax.face.reduced.carry` gives its
    displacements."""
    _, axis = _hinge(model)
    angle = controls.jaw * jnp.tile(model.mandible, model.nlayer)
    return jnp.cos(angle), jnp.sin(angle), axis


def rotate_modes(turn, v: jax.Array, inverse: bool = False) -> jax.Array:
    """(nfree, 3): displacements ``v`` (nfree, 3) turned node by node by ``turn``
    (:func:`mode_turn`; ``inverse``: turned back), by Rodrigues' formula."""
    c, s, axis = turn
    s = -s if inverse else s
    along = (v @ axis)[:, None] * axis
    return v * c[:, None] + jnp.cross(axis, v) * s[:, None] + along * (1.0 - c)[:, None]


def lattice(args, q: jax.Array) -> jax.Array:
    """(nfree, 3) m: the lattice ``x0 + R Φ q`` of a step's ``args`` (see :func:`step_energy`)
    at reduced coordinates ``q`` (r,)."""
    x0, phi, turn = args[2:5]
    return x0 + rotate_modes(turn, (phi @ q).reshape(x0.shape))


def step_energy(q: jax.Array, args, dt: float) -> jax.Array:
    """E(q), J: backward Euler's incremental potential in the subspace, up to a constant.

    ``args = (model, controls, x0, phi, turn, b, q_prev, mass, damping)``: the lattice is
    :func:`lattice` ``x0 + R Φ q`` (``x0`` (nfree, 3) m the step's pose of the neutral face,
    ``phi`` (3 nfree, r) the modes, ``turn`` their rotation with the mandible, from
    :func:`mode_turn`), ``b = (RΦ)ᵀ M (x̂ − x0)`` the inertial prediction pulled back to it.
    """
    model, controls = args[:2]
    b, q_prev, mass, damping = args[5:]
    dq = q - q_prev
    inertia = (0.5 * q @ (mass @ q) - q @ b) / dt**2
    return (inertia + 0.5 * dq @ (damping @ dq) / dt
            + potential_energy(model, lattice(args, q), controls))


def _dense_solve(matrix, precond, b):
    """``matrix⁻¹ b`` for a small SPD ``matrix`` by CG preconditioned with ``precond`` ≈ its
    inverse. (Not LAPACK: a factorisation inside the rollout's loop cost ~7 ms a step on
    level 1, against ~0.5 ms for these few dozen small products.)"""
    return jax.scipy.sparse.linalg.cg(lambda v: matrix @ v, b, tol=_DENSE_RTOL, atol=0.0,
                                      maxiter=_DENSE_STEPS, M=lambda r: precond @ r)[0]


_DENSE_RTOL = 1e-4
_DENSE_STEPS = 40


def _newton_minimise(args, q0, matrices, opts):
    """q: Newton iterations with a fixed matrix (``matrices = (newton, its preconditioner)``)
    on :func:`step_energy` from ``q0``, each update halved until E does not rise (one
    value-and-gradient per trial point; with one update, only a value)."""
    dt, iterations, tol = opts[:3]
    newton, precond = matrices
    value_and_grad = jax.value_and_grad(step_energy)

    def at_trial(z):
        """(E, ∇E) at a trial point ``z``. With a single update (the default) the gradient
        there would go unused: E alone, one of the step's two gradients saved."""
        if iterations == 1:
            return step_energy(z, args, dt), jnp.zeros_like(z)
        return value_and_grad(z, args, dt)

    floor = 16 * jnp.finfo(q0.dtype).eps * jnp.max(jnp.abs(args[2]))
    tol = jnp.maximum(tol, floor)

    def cond(c):
        return (c[3] < iterations) & (c[4] > tol)

    def body(c):
        q, e, g, k, _ = c
        slack = 64 * jnp.finfo(q.dtype).eps * jnp.abs(e)

        def rises(t):
            return (t[3] < _MAX_HALVINGS) & ~(t[1] <= e + slack)

        def halve(t):
            d = 0.5 * t[0]
            return (d, *at_trial(q - d), t[3] + 1)

        d = _dense_solve(newton, precond, g)
        # Where the interpolated matrix is not positive definite along g, the neutral inverse
        # still gives a descent direction.
        d = jnp.where(d @ g > 0, d, precond @ g)
        d, en, gn, _ = jax.lax.while_loop(rises, halve, (d, *at_trial(q - d), 0))
        # No halving lowered E (or it is not finite there): keep q, and stop.
        ok = en <= e + slack
        d = jnp.where(ok, d, 0.0)
        return q - d, jnp.where(ok, en, e), jnp.where(ok, gn, g), k + 1, jnp.max(jnp.abs(d))

    e0, g0 = value_and_grad(q0, args, dt)
    init = (q0, e0, g0, jnp.zeros((), jnp.int32), jnp.full((), jnp.inf, q0.dtype))
    return jax.lax.while_loop(cond, body, init)[0]


@partial(jax.custom_jvp, nondiff_argnums=(3,))
def _solve_step(args, q0, matrices, opts):
    return _newton_minimise(args, q0, matrices, opts)


@_solve_step.defjvp
def _solve_step_jvp(opts, primals, tangents):
    args, q0, matrices = primals
    q = _solve_step(args, q0, matrices, opts)
    dt, _, _, cg_steps, cg_rtol = opts
    grad = jax.grad(step_energy)
    _, rhs = jax.jvp(lambda a: grad(q, a, dt), (args,), (tangents[0],))

    def hvp(t):
        return jax.jvp(lambda z: grad(z, args, dt), (q,), (t,))[1]

    def solve(mv, b):
        return jax.scipy.sparse.linalg.cg(mv, b, tol=cg_rtol, atol=0.0, maxiter=cg_steps,
                                          M=lambda r: _dense_solve(*matrices, r))[0]

    return q, jax.lax.custom_linear_solve(hvp, -rhs, solve, symmetric=True)


def _control_range(model: FaceModel) -> np.ndarray:
    """(nmuscle + 3,) the upper bound of each control of :func:`control_stiffness`, in the
    order of :func:`facejax.face.reduced.coupling_columns` (the muscles, then jaw and lids)."""
    return control_bounds()[1][coupling_columns(model)]


def build_steps(model: FaceModel) -> int:
    """How many progress ticks building the basis and :func:`control_stiffness` of ``model``
    takes when nothing is cached."""
    return snapshot_count(model) + len(coupling_columns(model))


def control_stiffness(model: FaceModel, rb: ReducedBasis, on_control=None) -> np.ndarray:
    """(nmuscle + 3, 2, r, r) N/m: the reduced Hessian of Π at the equilibrium of each control
    alone (the muscles, ``jaw_open``, ``eyelid_close_l``/``_r``) at half and full range, less
    the neutral one (host side; two reduced solves and Hessians per control, ~1 s each on
    level 1). ``on_control()`` ticks progress once per control."""
    dtype = rb.origin.dtype
    hess = eqx.filter_jit(reduced_hessian)
    solve = eqx.filter_jit(solve_reduced)
    k0 = hess(model, rb, Controls.zeros(model), jnp.zeros(rb.rank, dtype))
    columns = coupling_columns(model)
    out = np.zeros((len(columns), 2, rb.rank, rb.rank), np.float32)
    for k, (column, top) in enumerate(zip(columns, _control_range(model), strict=True)):
        q = jnp.zeros(rb.rank, dtype)
        for j, level in enumerate((0.5, 1.0)):
            u = np.zeros(NCONTROL)
            u[column] = level * top
            c = face_controls(model, u)
            q = solve(model, rb, c, q, ReducedSolver())
            out[k, j] = np.asarray(hess(model, rb, c, q) - k0)
        if on_control is not None:
            on_control()
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def reduced_integrator(model: FaceModel, rb: ReducedBasis, dt: float,
                       stiffness: np.ndarray | None = None,
                       **options) -> ReducedImplicitEuler:
    """The :class:`ReducedImplicitEuler` of ``rb`` at step ``dt`` s (host side, once per face
    and step). ``stiffness``: :func:`control_stiffness` (computed when not given; cache it
    with :func:`load_or_build_control_stiffness`). ``options``: the integrator's
    ``iterations``, ``tol``, ``cg_steps``, ``cg_rtol``."""
    dtype = rb.origin.dtype
    m = np.asarray(model.node_mass, np.float64)
    phi = np.asarray(rb.basis, np.float64)
    mass = np.einsum("nkr,n,nks->rs", phi, m, phi)
    neutral = FaceState(x=rb.origin, v=jnp.zeros_like(rb.origin), t=jnp.zeros((), dtype),
                        a=jnp.zeros((model.muscles.nmuscle,), dtype), pose=jnp.zeros(3, dtype))
    zeros = Controls.zeros(model)

    def dissipation(dq):
        return step_dissipation(model, neutral, zeros, rb.basis @ dq)

    damping = np.asarray(jax.jit(jax.hessian(dissipation))(jnp.zeros(rb.rank, dtype)),
                         np.float64)
    damping = 0.5 * (damping + damping.T)
    k0 = np.linalg.inv(np.asarray(rb.stiffness_inv, np.float64))
    step_hessian = mass / dt**2 + damping / dt + 0.5 * (k0 + k0.T)
    if stiffness is None:
        stiffness = control_stiffness(model, rb)
    half, full = stiffness[:, 0], stiffness[:, 1]
    # (A flat (2 nk, r²) matrix: one matrix-vector product per step. Sliced and contracted as
    # (nk, 2, r, r) inside the rollout's loop it cost ~8 ms a step on level 1.)
    slopes = np.concatenate([half, full - half]).reshape(2 * len(half), -1)
    inverse = np.linalg.inv(step_hessian)
    return ReducedImplicitEuler(
        rb, jnp.asarray(mass, dtype), jnp.asarray(damping, dtype),
        jnp.asarray(step_hessian, dtype), jnp.asarray(0.5 * (inverse + inverse.T), dtype),
        jnp.asarray(slopes, dtype), dt, **options)


STIFFNESS_VERSION = 1


def load_or_build_control_stiffness(model: FaceModel, rb: ReducedBasis, on_control=None,
                                    cache: bool = True) -> np.ndarray:
    """:func:`control_stiffness`, cached on disk beside the basis (by the model's key, the
    basis and :data:`STIFFNESS_VERSION`; written atomically, one build at a time)."""
    if not cache:
        return control_stiffness(model, rb, on_control)
    h = hashlib.sha256(f"control-stiffness-v{STIFFNESS_VERSION}".encode())
    h.update(np.ascontiguousarray(np.asarray(rb.basis)).tobytes())

    def load(path):
        try:
            return np.load(path)
        except (OSError, ValueError):
            return None  # missing or damaged: (re)built

    path = cache_dir() / "reduced" / f"{model_key(model)}-stiffness-{h.hexdigest()[:12]}.npy"
    return load_or_build(path, load, lambda: control_stiffness(model, rb, on_control),
                         lambda out, fh: np.save(fh, out))
