"""Time integration of the face: explicit and implicit Euler, rollouts, equilibrium, guards.

Integrators are small immutable objects with ``step(model, state, controls) -> state`` so that
configs pick them by name (:data:`INTEGRATORS`). ``simulate`` and ``equilibrium`` are the jitted
user-facing entry points; nothing else here is jitted.

Implicit solves are matrix-free Newton–Krylov: optimistix Newton with lineax conjugate gradients on
Jacobi-scaled unknowns, whose Jacobian (the Hessian of an energy) is symmetric positive definite
near a stable state. Gradients flow through the solves by the implicit function theorem
(``lax.custom_root`` with a CG tangent solve), not through the iterations.
"""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from facejax.errors import FacejaxError
from facejax.face import (
    Controls,
    FaceModel,
    FaceState,
    bone_pose,
    enforce_skull,
    potential_energy,
    total_force,
)
from facejax.tissue import forces as tf

_SPD = frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag})


class ExplicitEuler(eqx.Module):
    """Semi-implicit (symplectic) Euler: v ← v + dt F/m; x ← x + dt v (the seed's integrator).

    Stable only below the lattice's limit (:func:`stable_time_step`), tens of microseconds for
    physical tissue stiffness.
    """

    dt: float

    def step(self, model: FaceModel, state: FaceState, controls: Controls) -> FaceState:
        a = total_force(model, state, controls) / model.node_mass[:, None]
        v = state.v + self.dt * a
        x = state.x + self.dt * v
        return enforce_skull(model, FaceState(x=x, v=v, t=state.t + self.dt), controls)


class ImplicitEuler(eqx.Module):
    """Backward Euler, stable at frame-rate steps.

    ``x₊`` minimises the incremental potential
    ``½ (x − x̂)ᵀ M (x − x̂) / dt² + Π(x) + D(x)``, ``x̂ = x + dt v``, with D the spring damping's
    dissipation potential (directions frozen at the start of the step); its stationarity condition
    is ``M (v₊ − v) = dt (F(x₊) − C v₊)``. Solved by Newton–CG (Gast et al. 2015's optimisation
    form of implicit Euler). ``newton_steps = 1`` gives the linearly implicit step of
    Baraff & Witkin (1998).
    """

    dt: float
    newton_steps: int = 8
    tol: float = 1e-8  # m, on the scaled Newton update and residual
    cg_rtol: float = 1e-4
    cg_max_steps: int = 400

    def step(self, model: FaceModel, state: FaceState, controls: Controls) -> FaceState:
        dt = self.dt
        x_hat = state.x + dt * state.v
        diag = model.node_mass * (1.0 / dt + model.mass_damping) / dt + (
            1.0 + model.damping_time / dt
        ) * _node_stiffness(model)
        x = _minimise(
            partial(_incremental_potential, dt=dt), x_hat, diag, (model, state, controls), self
        )
        v = (x - state.x) / dt
        return enforce_skull(model, FaceState(x=x, v=v, t=state.t + dt), controls)


def _incremental_potential(x, args, dt):
    """½ ‖x − x̂‖²_M / dt² + Π(x) + D(x): the function backward Euler's step minimises, J.

    D is the Rayleigh damping's dissipation potential over the step, with spring directions
    frozen at the start of the step so that it is quadratic.
    """
    model, state, controls = args
    bone, _ = bone_pose(model, controls.jaw)
    xa = jnp.concatenate([state.x, bone])
    i, j = model.spring_ij[:, 0], model.spring_ij[:, 1]
    d = xa[j] - xa[i]
    u = d / jnp.maximum(tf.safe_norm(d), 1e-12)[:, None]
    gamma = model.damping_time * model.spring_k()
    m = model.node_mass[:, None]
    dx = jnp.concatenate([x - state.x, jnp.zeros_like(bone)])
    de = jnp.sum((dx[j] - dx[i]) * u, axis=1)
    inertia = 0.5 * jnp.sum(m * (x - state.x - dt * state.v) ** 2) / dt**2
    dissipation = (
        0.5
        * (jnp.sum(gamma * de**2) + model.mass_damping * jnp.sum(m * dx[: model.nfree] ** 2))
        / dt
    )
    return inertia + potential_energy(model, x, controls) + dissipation


INTEGRATORS = {"explicit": ExplicitEuler, "implicit": ImplicitEuler}


def _node_stiffness(model: FaceModel) -> jax.Array:
    """(nfree,) per-coordinate share of the spring stiffness at each node (the Jacobi scale)."""
    k = model.spring_k()
    s = jax.ops.segment_sum(jnp.concatenate([k, k]), model.spring_ij.T.reshape(-1), model.nnode)
    return jax.lax.stop_gradient(s[: model.nfree] / 3.0 + model.contact_k * 0.0)


def _minimise(energy, x0, diag, args, opts) -> jax.Array:
    """argmin energy(x, args) near x0 by Newton–CG on Jacobi-scaled unknowns.

    ``energy`` must read every traced value from ``args`` (it is differentiated implicitly).
    Unknown y = s ⊙ (x − x0) with s = sqrt(diag / mean(diag)), so the Jacobian of the scaled
    gradient, S⁻¹ H S⁻¹ / mean(diag), is symmetric, dimensionless and well scaled; y and the
    residual are in metres, so one tolerance (``opts.tol``) bounds both.
    """
    diag = jax.lax.stop_gradient(diag)
    mean = jnp.mean(diag)
    scale = jnp.sqrt(diag / mean)[:, None]

    def residual(y, full):
        args, x0, scale, mean = full
        return jax.grad(energy)(x0 + y / scale, args) / (scale * mean)

    y = _implicit_root(residual, (args, x0, scale, mean), jnp.zeros_like(x0), opts)
    return x0 + y / scale


def _implicit_root(residual, args, y0, opts):
    """Root of ``residual(y, args)`` by Newton–CG, differentiable by the implicit function theorem.

    The tangent (and, by transposition, the adjoint) of the solution solves one linear system
    with the symmetric Jacobian at the root, ``J dy = −∂r/∂args · dargs``, by conjugate
    gradients, instead of differentiating through the Newton iterations.
    """
    cg = lx.CG(rtol=opts.cg_rtol, atol=opts.tol, max_steps=opts.cg_max_steps)
    newton = optx.Newton(rtol=opts.tol, atol=opts.tol, linear_solver=cg)

    @jax.custom_jvp
    def root(args, y0):
        sol = optx.root_find(
            residual, newton, y0, args, max_steps=opts.newton_steps, throw=False, tags=_SPD
        )
        return sol.value

    @root.defjvp
    def root_jvp(primals, tangents):
        (args, y0), (dargs, _) = primals, tangents  # the root does not depend on the guess
        y = root(args, y0)
        _, rhs = jax.jvp(lambda a: residual(y, a), (args,), (dargs,))

        def matvec(t):
            return jax.jvp(lambda z: residual(z, args), (y,), (t,))[1]

        def cg_solve(mv, b):
            # Tangents and cotangents have any scale and may be sparse: a norm-relative tolerance
            # (lineax's CG tolerance is element-wise, unusable for a sparse right-hand side).
            return jax.scipy.sparse.linalg.cg(
                mv, b, tol=opts.cg_rtol, maxiter=4 * opts.cg_max_steps
            )[0]

        dy = jax.lax.custom_linear_solve(matvec, -rhs, cg_solve, symmetric=True)
        return y, dy

    return root(args, jax.lax.stop_gradient(y0))


class EquilibriumSolver(eqx.Module):
    """Options of the quasi-static solve (Newton–CG, see :func:`equilibrium`)."""

    newton_steps: int = 30
    tol: float = 1e-9  # m
    cg_rtol: float = 1e-5
    cg_max_steps: int = 2000


@eqx.filter_jit
def equilibrium(
    model: FaceModel,
    controls: Controls,
    x0: jax.Array | None = None,
    solver: EquilibriumSolver = EquilibriumSolver(),
) -> FaceState:
    """The quasi-static rest state for ``controls``: positions where −∇Π = 0 (zero velocity).

    Differentiable with respect to the model and controls by implicit differentiation.
    ``x0`` (nfree, 3) warm-starts the solve (the rest lattice by default).
    """
    x0 = model.rest if x0 is None else x0

    def energy(x, args):
        model, controls = args
        return potential_energy(model, x, controls)

    x = _minimise(energy, x0, _node_stiffness(model), (model, controls), solver)
    state = FaceState(x=x, v=jnp.zeros_like(x), t=jnp.zeros((), x.dtype))
    return enforce_skull(model, state, controls)


class Trajectory(eqx.Module):
    """Frames of a rollout: x (nframe, nfree, 3) m; t (nframe,) s."""

    x: jax.Array
    t: jax.Array


def _check_finite(state: FaceState) -> FaceState:
    bad = ~jnp.all(jnp.isfinite(state.x))
    x = eqx.error_if(
        state.x,
        bad,
        "simulation diverged (non-finite positions): use a smaller "
        "time step (see stable_time_step) or integrator = 'implicit'",
    )
    return FaceState(x=x, v=state.v, t=state.t)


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
      integrator: an :class:`ExplicitEuler` or :class:`ImplicitEuler` (its ``dt`` is the
        substep; the frame interval is ``substeps * dt``).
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
        return state, (state.x, state.t)

    final, (xs, ts) = jax.lax.scan(body, state0, controls)
    return final, Trajectory(x=xs, t=ts)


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
    controls = Controls.zeros(model)
    x0 = model.rest
    minv = 1.0 / model.node_mass[:, None]

    @jax.jit
    def power(v):
        def hvp(p):
            return jax.jvp(
                lambda x: jax.grad(potential_energy, 1)(model, x, controls), (x0,), (p,)
            )[1]

        def body(v, _):
            w = minv * hvp(v)
            return w / jnp.linalg.norm(w), None

        v, _ = jax.lax.scan(body, v, None, length=iterations)
        return jnp.sum(v * minv * hvp(v)) / jnp.sum(v * v)

    v0 = jax.random.normal(jax.random.PRNGKey(0), x0.shape, x0.dtype)
    lam = float(power(v0))
    omega = np.sqrt(max(lam, 1e-30))
    zeta = float(model.mass_damping) / (2 * omega) + omega * float(model.damping_time) / 2.0
    return 0.9 * 2.0 / omega * (np.sqrt(1.0 + zeta**2) - zeta)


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
