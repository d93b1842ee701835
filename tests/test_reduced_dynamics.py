"""Backward Euler in the reduced subspace (facejax.face.reduced_dynamics) against the full step,
its rest state and static limit, and its gradients."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import REVERSE_THROUGH_SOLVES
from jax.test_util import check_grads
from test_fit import _load, _patch_basis

from facejax.face import reduced as R
from facejax.face.integrate import ImplicitEuler, constant_controls, simulate
from facejax.face.model import Controls, FaceState, build_face_model
from facejax.face.reduced_dynamics import reduced_integrator

pytestmark = pytest.mark.heavy(3)

FRAME = 1 / 30


@pytest.fixture(scope="module")
def patch_model():
    from conftest import _patch_face

    return build_face_model(_patch_face(6), with_muscles=False, dtype=np.float64)


def _neutral(model, rb):
    return FaceState.rest(model).replace(x=rb.origin)


def _full_basis(model, origin):
    """Every coordinate a mode: the subspace is the whole lattice."""
    eye = jnp.eye(3 * model.nfree, dtype=origin.dtype).reshape(model.nfree, 3, -1)
    return R.with_stiffness(model, origin, eye, jnp.ones(3 * model.nfree))


def test_reduced_step_in_the_whole_space_is_the_full_implicit_step(patch_model):
    rb, tight = _patch_basis(patch_model)
    whole = _full_basis(patch_model, rb.origin)
    # Half the fit tests' push: under the full push this thin patch has several equilibria.
    c = constant_controls(Controls.zeros(patch_model).replace(external=_load(patch_model, 0.5)),
                          8)
    start = _neutral(patch_model, rb)
    full = simulate(patch_model, start, c, ImplicitEuler(FRAME, newton_steps=30, tol=1e-13,
                                                           cg_rtol=1e-10, cg_max_steps=2000))[1]
    red = simulate(patch_model, start, c,
                   reduced_integrator(patch_model, whole, FRAME, iterations=300, tol=1e-13))[1]
    moved = float(jnp.max(jnp.abs(full.x[-1] - rb.origin)))
    err = float(jnp.max(jnp.abs(red.x - full.x)))
    # They differ only in the damping matrix (restricted at the neutral face here, frozen at
    # each step's start there) and the full step's skull projection: measured 1e-3 of the push.
    assert moved > 4e-4
    assert err < 1e-2 * moved


def test_reduced_rollout_rests_at_neutral_and_settles_at_the_reduced_equilibrium(patch_model):
    rb, _ = _patch_basis(patch_model)
    integ = reduced_integrator(patch_model, rb, FRAME, iterations=50, tol=1e-13)
    start = _neutral(patch_model, rb)
    rest = simulate(patch_model, start, constant_controls(Controls.zeros(patch_model), 5),
                    integ)[0]
    assert float(jnp.max(jnp.abs(rest.x - rb.origin))) < 1e-9

    c = Controls.zeros(patch_model).replace(external=_load(patch_model, 2.0))
    final = simulate(patch_model, start, constant_controls(c, 90), integ)[0]
    q = R.solve_reduced(patch_model, rb, c, solver=R.ReducedSolver(newton_steps=200, tol=1e-13))
    static = R.positions(patch_model, rb, c, q)
    moved = float(jnp.max(jnp.abs(static - rb.origin)))
    assert moved > 1e-3
    assert float(jnp.max(jnp.abs(final.x - static))) < 1e-4 * moved
    assert float(jnp.max(jnp.abs(final.v))) < 1e-6


def test_reduced_rollout_gradient_matches_finite_differences(patch_model):
    rb, _ = _patch_basis(patch_model)
    integ = reduced_integrator(patch_model, rb, FRAME, iterations=100, tol=1e-14,
                               cg_steps=100, cg_rtol=1e-13)
    start = _neutral(patch_model, rb)
    w = jnp.asarray(np.random.default_rng(3).normal(size=(patch_model.nfree, 3)))

    def objective(s):
        c = Controls.zeros(patch_model).replace(external=_load(patch_model, s))
        traj = simulate(patch_model, start, constant_controls(c, 3), integ)[1]
        return jnp.sum(w * traj.x[-1])

    check_grads(objective, (1.5,), order=1, modes=REVERSE_THROUGH_SOLVES, eps=1e-4, rtol=1e-4)


def test_reduced_step_turns_its_modes_with_the_jaw():
    """The step's lattice x0 + RΦq (the modes turned node by node, never formed as RΦ) is the
    subspace carried to the jaw's pose, and its incremental potential is backward Euler's
    ½‖x(q) − x̂‖²_M / dt² + ½ Δqᵀ C Δq / dt + Π(x(q)) up to a constant, with the jaw moving
    and the tissue in motion (so the pulled-back inertial term turns the right way)."""
    from conftest import _jaw_patch

    from facejax.face.model import potential_energy
    from facejax.face.reduced_dynamics import lattice, step_energy

    _, model, rb = _jaw_patch()
    rng = np.random.default_rng(1)
    integ = reduced_integrator(model, rb, FRAME)
    c = Controls.zeros(model).replace(jaw=jnp.asarray(0.3))
    q_start = jnp.asarray(rng.normal(size=rb.rank) * 1e-3)
    start = FaceState.rest(model).replace(
        x=R.positions(model, rb, Controls.zeros(model).replace(jaw=jnp.asarray(0.2)), q_start),
        v=jnp.asarray(rng.normal(size=(model.nfree, 3)) * 1e-2), pose=jnp.array([0.2, 0, 0]))
    _, c, args = integ.step_problem(model, start, c)
    q1, q2 = (jnp.asarray(rng.normal(size=rb.rank) * 1e-3) for _ in range(2))
    np.testing.assert_allclose(lattice(args, q1), R.positions(model, rb, c, q1), atol=1e-15)
    xhat = start.x + FRAME * start.v
    q_prev = args[6]
    np.testing.assert_allclose(q_prev, q_start, atol=1e-15)  # the state's own coordinates

    def direct(q):
        d = lattice(args, q) - xhat
        dq = q - q_prev
        return (0.5 * jnp.sum(model.node_mass[:, None] * d * d) / FRAME**2
                + 0.5 * dq @ (integ.damping @ dq) / FRAME
                + potential_energy(model, lattice(args, q), c))

    expect = direct(q1) - direct(q2)
    assert abs(float(expect)) > 1e-6
    got = step_energy(q1, args, FRAME) - step_energy(q2, args, FRAME)
    np.testing.assert_allclose(got, expect, rtol=1e-9)
