"""Time integration of the face: explicit and implicit Euler, rollouts, equilibrium, guards.

Integrators are small immutable objects with ``step(model, state, controls) -> state``; a
config names one (:data:`facejax.config.choices.INTEGRATORS`) and
:func:`facejax.face.simulation.make_integrator` maps the name to the object, once, outside jit.
``simulate`` and ``equilibrium`` are the jitted user-facing entry points (and
``stable_time_step``'s power iteration, on the host side).

Implicit solves are Newton–Krylov: Newton iterations whose linear systems (with the Hessian of
an energy, symmetric positive definite near a stable state) are solved by conjugate gradients,
preconditioned by each tissue column's rest Hessian block. The Hessian is assembled once per
Newton step as a block-sparse matrix (:mod:`facejax.face.stiffness`, :mod:`facejax.tissue.sparse`),
so a CG iteration costs one sparse product (~2 ms on level 1) instead of an autodiff
Hessian–vector product (~18 ms); ``hessian = "autodiff"`` keeps the matrix-free products.
Gradients flow through the solves by the implicit function theorem (a ``custom_jvp`` whose
tangent is one CG solve with the Hessian at the solution, transposable for reverse mode), not
through the iterations.

Why not ``optx.root_find(..., optx.Newton(linear_solver=lx.CG))``: measured here with
lineax 0.1.1, lineax's CG returns non-finite output after one step on the float32 face lattice
(jax.scipy's CG solves the same operator), and its element-wise tolerance never converges on the
sparse right-hand sides of reverse-mode adjoints. Optimistix is meant for the few-dozen-control
solvers of the inverse problem, as ARCHITECTURE.md plans.
"""

from __future__ import annotations

from functools import partial
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.errors import FacejaxError
from facejax.face.model import (
    Controls,
    FaceModel,
    FaceState,
    advance_activation,
    bone_pose,
    carry_with_bone,
    enforce_skull,
    kinematic_guess,
    potential_energy,
    total_force,
)
from facejax.face.stiffness import incremental_hessian, potential_hessian
from facejax.tissue import forces as tf
from facejax.tissue.sparse import block_matvec


class Integrator(eqx.Module):
    """A time stepper: ``step(model, state, controls) -> state``.

    ``min_chunk_frames``: the fewest frames worth one call of :func:`simulate` when a rollout
    is run in chunks for progress (a call has a fixed cost, ~35 ms on level 1, that only
    matters to a stepper as fast as :class:`facejax.face.reduced_dynamics.ReducedImplicitEuler`)."""

    min_chunk_frames: ClassVar[int] = 1


class ExplicitEuler(Integrator):
    """Semi-implicit (symplectic) Euler: v ← v + dt F/m; x ← x + dt v (the seed's integrator).

    Stable only below the lattice's limit (:func:`stable_time_step`), tens of microseconds for
    physical tissue stiffness.
    """

    dt: float

    def step(self, model: FaceModel, state: FaceState, controls: Controls) -> FaceState:
        state, controls = advance_activation(model, state, controls, self.dt)
        acc = total_force(model, state, controls) / model.node_mass[:, None]
        v = state.v + self.dt * acc
        x = state.x + self.dt * v
        return enforce_skull(model, state.replace(x=x, v=v, t=state.t + self.dt), controls)


class ImplicitEuler(Integrator):
    """Backward Euler, stable at frame-rate steps.

    ``x₊`` minimises the incremental potential
    ``½ (x − x̂)ᵀ M (x − x̂) / dt² + Π(x) + D(x)``, ``x̂ = x + dt v``, with D the spring damping's
    dissipation potential (directions frozen at the start of the step); its stationarity condition
    is ``M (v₊ − v) = dt (F(x₊) − C v₊)``. Solved by Newton–CG (Gast et al. 2015's optimisation
    form of implicit Euler). ``newton_steps = 1`` gives the linearly implicit step of
    Baraff & Witkin (1998).
    """

    dt: float
    newton_steps: int = 4
    tol: float = 1e-8  # m, on the Newton update
    cg_rtol: float = 1e-3
    cg_max_steps: int = 100
    hessian: str = "assembled"  # assembled (once per Newton step) | autodiff (HVP per CG step)

    def step(self, model: FaceModel, state: FaceState, controls: Controls) -> FaceState:
        dt = self.dt
        state, controls = advance_activation(model, state, controls, dt)

        def hessian(x, args):
            model, state, controls = args
            return incremental_hessian(model, x, controls, state.x, dt)

        # Hessian of the incremental potential ≈ (1/dt² + α/dt) M + (1 + τ/dt) K.
        # Start Newton from the state carried rigidly with any jaw / lid motion of this step (the
        # inertial prediction x + dt v would count that motion twice: it is already in v; measured
        # on level 1, starting there let an opening jaw run away, ~16 mm more per frame).
        start = carry_with_bone(model, state, controls)
        x = _minimise(partial(_incremental_potential, dt=dt), start,
                      (1.0 / dt + model.mass_damping) / dt, 1.0 + model.damping_time / dt,
                      (model, state, controls), self, hessian=hessian)
        v = (x - state.x) / dt
        return enforce_skull(model, state.replace(x=x, v=v, t=state.t + dt), controls)


def _incremental_potential(x, args, dt):
    """½ ‖x − x̂‖²_M / dt² + Π(x) + D(x): the function backward Euler's step minimises, J."""
    model, state, controls = args
    m = model.node_mass[:, None]
    inertia = 0.5 * jnp.sum(m * (x - state.x - dt * state.v) ** 2) / dt**2
    return (inertia + potential_energy(model, x, controls)
            + step_dissipation(model, state, controls, x - state.x) / dt)


def step_dissipation(model: FaceModel, state: FaceState, controls: Controls,
                     dx: jax.Array) -> jax.Array:
    """dt·D, J·s: the Rayleigh damping's dissipation potential for a displacement ``dx``
    (nfree, 3) m of the free nodes over a step from ``state``, quadratic in ``dx``.

    Spring directions and the prisms' stretched frames are frozen at ``state`` so that it is
    quadratic; its gradient divided by dt is the damping force ``C dx / dt``.
    """
    bone, _ = bone_pose(model, controls)
    xa = jnp.concatenate([state.x, bone])
    i, j = model.spring_ij[:, 0], model.spring_ij[:, 1]
    d = xa[j] - xa[i]
    u = d / jnp.maximum(tf.safe_norm(d), 1e-12)[:, None]
    gamma = model.damping_time * model.spring_k()
    m = model.node_mass[:, None]
    dxa = jnp.concatenate([dx, jnp.zeros_like(bone)])
    de = jnp.sum((dxa[j] - dxa[i]) * u, axis=1)
    # The prisms' transverse shear increment, their stretched frames frozen like the springs.
    w = model.prism_shear_weights
    dg = tf.transverse_shear_increment(
        tf.stretched_frame(tf.prism_corners(xa, model.prism_nodes), w),
        tf.stretched_frame(tf.prism_corners(dxa, model.prism_nodes), w))
    shear = jnp.sum(model.prism_rest_volume * tf.shear_quadratic(dg, model.shear_stiffness()))
    return 0.5 * (jnp.sum(gamma * de**2) + model.damping_time * shear
                  + model.mass_damping * jnp.sum(m * dx**2))


# The names configs choose from (facejax.face.simulation.make_integrator builds each; "reduced" is
# facejax.face.reduced_dynamics.ReducedImplicitEuler).


def _minimise(energy, x0, mass_weight, stiffness_weight, args, opts, coarse=None,
              hessian=None) -> jax.Array:
    """argmin energy(x, args) near x0 by Newton–CG, block-Jacobi preconditioned.

    ``energy`` must read every traced value from ``args`` (it is differentiated implicitly).
    The preconditioner is the inverse of each tissue column's block of
    ``mass_weight · M + stiffness_weight · K_rest`` (``FaceModel.column_stiffness``), plus the
    coarse correction of ``coarse = (Φ (nfree, 3, r), (ΦᵀHΦ)⁻¹ (r, r))`` when given.
    ``hessian(x, args)``, the energy's Hessian in the model's block-sparse pattern
    (:mod:`facejax.tissue.sparse`), is assembled once per Newton step and its products
    replace autodiff's Hessian–vector products when ``opts.hessian == "assembled"`` and the
    model has a pattern. (Once per time step, a modified Newton method, saved little and let a
    strong push into the skull diverge: the contact stiffness it meets is not in the first
    matrix.)
    """
    model = args[0]
    nl, nv = model.nlayer, model.nvert
    mass = jnp.repeat(model.node_mass.reshape(nl, nv).T, 3, axis=1)  # (nv, 3 nl)
    blocks = stiffness_weight * model.column_stiffness + mass_weight * jax.vmap(jnp.diag)(mass)
    # Below a few ulps of the coordinates a Newton update is rounding noise: stop there.
    floor = 16 * jnp.finfo(x0.dtype).eps * jnp.max(jnp.abs(x0))
    solver_data = jax.lax.stop_gradient(((jnp.linalg.inv(blocks), coarse),
                                         jnp.maximum(opts.tol, floor)))

    def merit(y, full):
        args, x0 = full
        return energy(x0 + y, args)

    operator = None
    if hessian is not None and opts.hessian == "assembled" and model.hessian is not None:
        def operator(y, full):
            args, x0 = full  # (not the enclosing ones: this runs in the tangent's trace too)
            blocks = jax.lax.stop_gradient(hessian(x0 + y, args))
            return partial(block_matvec, args[0].hessian.cols, blocks)
    elif opts.hessian not in ("assembled", "autodiff"):
        raise FacejaxError(f"hessian: expected 'assembled' or 'autodiff', got {opts.hessian!r}")

    y = _implicit_root(jax.grad(merit), (args, x0), jnp.zeros_like(x0), solver_data, opts,
                       merit=merit, operator=operator)
    return x0 + y


def _block_precondition(block_inverse, r):
    """Apply per-column inverse blocks (nv, 3L, 3L) to a residual (L·nv, 3) in node order."""
    nv, nb, _ = block_inverse.shape
    nl = nb // 3
    rc = r.reshape(nl, nv, 3).transpose(1, 0, 2).reshape(nv, nb)
    z = jnp.einsum("vij,vj->vi", block_inverse, rc)
    return z.reshape(nv, nl, 3).transpose(1, 0, 2).reshape(-1, 3)


def _two_level_precondition(precond, r):
    """Block Jacobi plus, when ``precond`` has a coarse space ``(Φ, (ΦᵀKΦ)⁻¹)``, the additive
    coarse correction ``Φ (ΦᵀKΦ)⁻¹ Φᵀ r`` (a two-level additive Schwarz preconditioner)."""
    block_inverse, coarse = precond
    z = _block_precondition(block_inverse, r)
    if coarse is not None:
        phi, kinv = coarse
        z = z + phi @ (kinv @ jnp.einsum("nkr,nk->r", phi, r))
    return z


def _cg(matvec, b, precond, rtol, maxiter):
    # Norm-relative tolerance: right-hand sides here (residuals, tangents, cotangents) have any
    # scale and may be sparse.
    return jax.scipy.sparse.linalg.cg(matvec, b, tol=rtol, atol=0.0, maxiter=maxiter,
                                      M=partial(_two_level_precondition, precond))[0]


def _implicit_root(residual, args, y0, solver_data, opts, merit=None, operator=None):
    """Root of ``residual(y, args)`` by Newton–CG, differentiable by the implicit function theorem.

    ``solver_data = (precond, tol)`` carries the preconditioner and the stopping size of
    a Newton update (m); it is not differentiated. The tangent (and, by transposition, the
    adjoint) of the root solves one linear system with the symmetric Jacobian at the root,
    ``J dy = −∂r/∂args · dargs``, by preconditioned CG, instead of differentiating through the
    Newton iterations.

    ``merit(y, args)``, when given, is the energy whose gradient ``residual`` is: each Newton
    update is then halved (up to ``_MAX_HALVINGS`` times) until it does not raise the energy, so
    large loads (a fully activated muscle from rest) converge instead of overshooting.
    ``operator(y, args)``, when given, returns the Jacobian's linear map at ``y`` (an assembled
    matrix's product) in place of autodiff's linearization of ``residual``.
    """

    def linear_map(y, args):
        if operator is None:
            return jax.linearize(lambda z: residual(z, args), y)[1]
        return operator(y, args)

    @jax.custom_jvp
    def root(args, y0, solver_data):
        precond, tol = solver_data

        def cond(carry):
            _, step, size = carry
            return (step < opts.newton_steps) & (size > tol)

        def body(carry):
            y, step, _ = carry
            r = residual(y, args)
            dy = _cg(linear_map(y, args), r, precond, opts.cg_rtol, opts.cg_max_steps)
            if merit is not None:
                dy = backtrack(lambda z: merit(z, args), y, dy)
            return y - dy, step + 1, jnp.max(jnp.abs(dy))

        init = (y0, jnp.zeros((), jnp.int32), jnp.full((), jnp.inf, y0.dtype))
        y, _, _ = jax.lax.while_loop(cond, body, init)
        return y

    @root.defjvp
    def root_jvp(primals, tangents):
        args, y0, solver_data = primals
        dargs = tangents[0]  # the root depends on neither the guess nor the solver data
        y = root(args, y0, solver_data)
        _, rhs = jax.jvp(lambda a: residual(y, a), (args,), (dargs,))

        matvec = linear_map(y, args)

        def solve(mv, b):
            return _cg(mv, b, solver_data[0], opts.cg_rtol, 4 * opts.cg_max_steps)

        dy = jax.lax.custom_linear_solve(matvec, -rhs, solve, symmetric=True)
        return y, dy

    return root(args, jax.lax.stop_gradient(y0), solver_data)


_MAX_HALVINGS = 8


def backtrack(merit, y, dy):
    """``dy`` halved until ``merit(y − dy)`` is no higher than ``merit(y)`` (to rounding)."""
    e0 = merit(y)
    slack = 64 * jnp.finfo(y.dtype).eps * jnp.abs(e0)

    def cond(c):
        d, k = c
        e = merit(y - d)
        return (k < _MAX_HALVINGS) & ~(e <= e0 + slack)

    def body(c):
        d, k = c
        return 0.5 * d, k + 1

    return jax.lax.while_loop(cond, body, (dy, jnp.zeros((), jnp.int32)))[0]


class EquilibriumSolver(eqx.Module):
    """Options of the quasi-static solve (Newton–CG, see :func:`equilibrium`)."""

    newton_steps: int = 20
    tol: float = 1e-9  # m
    cg_rtol: float = 1e-5
    cg_max_steps: int = 500
    hessian: str = "assembled"  # assembled (once per Newton step) | autodiff (HVP per CG step)

    @classmethod
    def from_config(cls, integrator) -> EquilibriumSolver:
        """From the ``[integrator]`` section's ``equilibrium_*`` keys and ``hessian``."""
        return cls(newton_steps=integrator.equilibrium_newton_steps,
                   tol=integrator.equilibrium_tol, cg_rtol=integrator.equilibrium_cg_rtol,
                   cg_max_steps=integrator.equilibrium_cg_max_steps, hessian=integrator.hessian)


DEFAULT_EQUILIBRIUM = EquilibriumSolver()


@eqx.filter_jit
def equilibrium(
    model: FaceModel,
    controls: Controls,
    x0: jax.Array | None = None,
    solver: EquilibriumSolver = DEFAULT_EQUILIBRIUM,
    coarse: tuple[jax.Array, jax.Array] | None = None,
) -> FaceState:
    """The quasi-static rest state for ``controls``: positions where −∇Π = 0 (zero velocity).

    Differentiable with respect to the model and controls by implicit differentiation.
    ``x0`` (nfree, 3) warm-starts the solve; by default the rest lattice carried with the jaw
    and lids (:func:`facejax.face.model.kinematic_guess`). Newton–CG stops after
    ``solver.newton_steps`` iterations even if not converged: start near the solution (a
    previous frame, or ``kinematic_guess``) for large control changes.

    ``coarse = (Φ (nfree, 3, r), (ΦᵀKΦ)⁻¹ (r, r))``, a few dozen displacement modes and the
    inverse of the stiffness restricted to them (:func:`facejax.face.reduced.coarse_space`), adds a
    coarse correction to the CG preconditioner: the long-wavelength modes that block Jacobi
    leaves to CG converge at once, so solves and tangents need far fewer iterations.
    """
    x0 = kinematic_guess(model, controls) if x0 is None else x0

    def energy(x, args):
        model, controls = args
        return potential_energy(model, x, controls)

    def hessian(x, args):
        model, controls = args
        return potential_hessian(model, x, controls)

    x = _minimise(energy, x0, 0.0, 1.0, (model, controls), solver, coarse, hessian=hessian)
    state = FaceState(x=x, v=jnp.zeros_like(x), t=jnp.zeros((), x.dtype),
                      a=jnp.clip(controls.activation, 0.0, 1.0), pose=jnp.zeros(3, x.dtype))
    return enforce_skull(model, state, controls)


class Trajectory(eqx.Module):
    """Frames of a rollout: x (nframe, nfree, 3) m; t (nframe,) s; a (nframe, nmuscle)."""

    x: jax.Array
    t: jax.Array
    a: jax.Array


def _check_finite(state: FaceState) -> FaceState:
    bad = ~jnp.all(jnp.isfinite(state.x))
    x = eqx.error_if(
        state.x,
        bad,
        "simulation diverged (non-finite positions): use a smaller "
        "time step (see stable_time_step) or integrator = 'implicit'",
    )
    return state.replace(x=x)


@eqx.filter_jit
def simulate(
    model: FaceModel,
    state0: FaceState,
    controls: Controls,
    integrator,
    substeps: int = 1,
    checkpoint: bool = False,
) -> tuple[FaceState, Trajectory]:
    """Roll the face forward: ``lax.scan`` over frames, ``substeps`` integrator steps per frame.

    Args:
      controls: a :class:`Controls` whose leaves carry a leading frame axis (nframe, ...),
        held constant over each frame's substeps.
      integrator: an :class:`Integrator` (:class:`ExplicitEuler`, :class:`ImplicitEuler` or
        :class:`facejax.face.reduced_dynamics.ReducedImplicitEuler`); its ``dt`` is the substep,
        the frame interval ``substeps * dt``.
      checkpoint: rematerialise each frame's substeps in the backward pass, so a gradient's
        memory grows with frames, not steps.
    Returns:
      the final state and the trajectory sampled once per frame.
    """

    def frame(state, frame_controls):
        def sub(s, _):
            return integrator.step(model, s, frame_controls), None

        state, _ = jax.lax.scan(sub, state, None, length=substeps)
        return state, None

    frame_fn = jax.checkpoint(frame) if checkpoint else frame

    def body(state, frame_controls):
        state, _ = frame_fn(state, frame_controls)
        state = _check_finite(state)
        return state, (state.x, state.t, state.a)

    final, (xs, ts, acts) = jax.lax.scan(body, state0, controls)
    return final, Trajectory(x=xs, t=ts, a=acts)


def constant_controls(controls: Controls, nframe: int) -> Controls:
    """Repeat one frame's controls ``nframe`` times along a new leading axis."""
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (nframe, *a.shape)), controls)


# ----------------------------------------------------------------------------- stability guard


def stable_time_step(model: FaceModel, iterations: int = 60) -> float:
    """Largest stable explicit step at rest, s: ``dt < 2/ω (√(1+ζ²) − ζ)``, ζ = ω τ_d / 2.

    ω² = λ_max(M⁻¹ H) by power iteration on Hessian–vector products at the rest state; the
    Rayleigh damping C = α M + τ_d K lowers the limit through ζ = α/(2ω) + ω τ_d/2 (for the
    stiffest mode, where the K term dominates). A 0.9 safety factor is applied.
    Springs stretched past the biphasic threshold are stiffer, so keep margin for large strains.
    """
    lam = float(_largest_eigenvalue(model, iterations))
    omega = np.sqrt(max(lam, 1e-30))
    zeta = float(model.mass_damping) / (2 * omega) + omega * float(model.damping_time) / 2.0
    return 0.9 * 2.0 / omega * (np.sqrt(1.0 + zeta**2) - zeta)


@eqx.filter_jit
def _largest_eigenvalue(model: FaceModel, iterations: int) -> jax.Array:
    """λ_max(M⁻¹ H) at the rest state by power iteration on Hessian–vector products."""
    controls = Controls.zeros(model)
    minv = 1.0 / model.node_mass[:, None]
    grad = jax.grad(potential_energy, 1)

    def hvp(p):
        return jax.jvp(lambda x: grad(model, x, controls), (model.rest,), (p,))[1]

    def body(v, _):
        w = minv * hvp(v)
        return w / jnp.linalg.norm(w), None

    v0 = jax.random.normal(jax.random.PRNGKey(0), model.rest.shape, model.rest.dtype)
    v, _ = jax.lax.scan(body, v0, None, length=iterations)
    return jnp.sum(v * minv * hvp(v)) / jnp.sum(v * v)


def check_time_step(model: FaceModel, integrator) -> None:
    """Refuse an explicit step above the stable limit, with a message that says what to change."""
    if isinstance(integrator, ExplicitEuler):
        limit = stable_time_step(model)
        if integrator.dt > limit:
            raise FacejaxError(
                f"time step {integrator.dt:.3g} s exceeds the explicit stability limit "
                f"{limit:.3g} s of this lattice: set dt <= {limit:.3g} or use integrator = "
                "'implicit'"
            )
