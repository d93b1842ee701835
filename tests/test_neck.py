"""Neck dynamics: structure, energy, gradients, moment arms (float64)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.errors import FacejaxError
from facejax.neck import dynamics as D
from facejax.neck.muscles import GROUP_COUNTS, LAYERS, build_muscles
from facejax.neck.skeleton import BODY_NAMES, build_skeleton

pytestmark = pytest.mark.heavy(2)

jax.config.update("jax_enable_x64", True)  # harmless if conftest already did it

ENERGY_DRIFT = 0.01      # max |E − E0| relative to the kinetic-energy scale of the swing
MOMENT_ARM_TOL = 1e-8    # m, autodiff vs central differences (h = 1e-6 rad)


@pytest.fixture(scope="module")
def neck():
    return D.make_neck()


def test_catalogue_counts_and_ranges(neck):
    spec = build_muscles(build_skeleton())
    assert spec.nmuscle == 72 == neck.nmuscle
    counts = {g: spec.groups.count(g) for g in GROUP_COUNTS}
    assert counts == GROUP_COUNTS
    layers = [LAYERS[g] for g in spec.groups]
    assert (layers.count("deep"), layers.count("intermediate"), layers.count("superficial")) == \
        (48, 12, 12)
    assert 18 <= spec.fmax.min() and spec.fmax.max() <= 528
    assert abs(spec.fmax.sum() - 6200) < 300
    assert np.all(spec.lopt >= 0.017 - 1e-12) and np.all(spec.lopt <= 0.127 + 1e-12)
    assert neck.body_names == BODY_NAMES
    skel = build_skeleton()
    assert np.all((skel.body_mass[:7] >= 0.38) & (skel.body_mass[:7] <= 0.53))
    assert skel.body_mass[-1] == 3.85
    assert np.all((skel.joint_stiffness >= 3.9) & (skel.joint_stiffness <= 28))


def test_mass_matrix_symmetric_positive(neck):
    q = jnp.asarray(np.random.default_rng(0).uniform(-0.1, 0.1, neck.ndof))
    mm, _ = D.mass_matrix_and_bias(neck, q, jnp.zeros_like(q))
    np.testing.assert_allclose(mm, mm.T, atol=1e-14)
    assert np.linalg.eigvalsh(np.asarray(mm)).min() > 0


def test_bias_is_gravity_at_rest_and_matches_lagrangian(neck):
    rng = np.random.default_rng(1)
    q = jnp.asarray(rng.uniform(-0.1, 0.1, neck.ndof))
    qd = jnp.asarray(rng.uniform(-1, 1, neck.ndof))
    _, b0 = D.mass_matrix_and_bias(neck, q, jnp.zeros_like(q))
    g = jax.jit(jax.grad(lambda z: D.gravity_energy(neck, z)))(q)
    np.testing.assert_allclose(b0, g, atol=1e-12)
    # Coriolis part from the Lagrangian: b − g = Ṁ q̇ − ∂T/∂q
    _, b = D.mass_matrix_and_bias(neck, q, qd)
    mdot = jax.jit(lambda q, qd: jax.jvp(
        lambda z: D.mass_matrix_and_bias(neck, z, jnp.zeros_like(z))[0], (q,), (qd,))[1])(q, qd)
    dt_dq = jax.jit(jax.grad(lambda z: D.kinetic_energy(neck, z, qd)))(q)
    np.testing.assert_allclose(b - b0, mdot @ qd - dt_dq, atol=1e-10)


def test_undamped_unactuated_energy_conserved(neck):
    m = eqx.tree_at(lambda x: (x.joint_damping, x.muscle_fmax),
                    neck, (jnp.zeros_like(neck.joint_damping), jnp.zeros_like(neck.muscle_fmax)))
    m = eqx.tree_at(lambda x: x.joint_limit_k, m, jnp.asarray(0.0))
    m = eqx.tree_at(lambda x: x.dt, m, jnp.asarray(2.5e-4))
    s0 = D.rest_state(m)
    s0 = eqx.tree_at(lambda s: s.q, s0, jnp.asarray(np.tile([0.02, 0.01, 0.03], 8)))
    _, tr = D.simulate(m, s0, jnp.zeros((2000, m.nmuscle)))
    e = jax.jit(jax.vmap(lambda q, qd: D.total_energy(m, q, qd)))(tr.q, tr.qd)
    ke = jax.jit(jax.vmap(lambda q, qd: D.kinetic_energy(m, q, qd)))(tr.q, tr.qd)
    e0 = D.total_energy(m, s0.q, s0.qd)
    drift = float(jnp.max(jnp.abs(e - e0)) / jnp.max(ke))
    assert float(jnp.max(ke)) > 1e-3   # it really swings
    assert drift < ENERGY_DRIFT, drift


def test_moment_arms_match_finite_differences(neck):
    q = jnp.asarray(np.random.default_rng(2).uniform(-0.08, 0.08, neck.ndof))
    b = D.moment_arms(neck, q)
    assert b.shape == (neck.ndof, neck.nmuscle)
    h = 1e-6
    eye = h * jnp.eye(neck.ndof)
    lengths = jax.jit(jax.vmap(lambda z: D.muscle_lengths(neck, z)))
    fd = -(lengths(q + eye) - lengths(q - eye)) / (2 * h)
    assert np.abs(np.asarray(b) - fd).max() < MOMENT_ARM_TOL
    # the reverse-mode torque used in the step agrees with B f
    f = jnp.asarray(np.random.default_rng(3).uniform(0, 100, neck.nmuscle))
    np.testing.assert_allclose(D.muscle_joint_torque(neck, q, f), b @ f, atol=1e-10)


def test_every_joint_actuated_both_ways(neck):
    b = np.asarray(D.moment_arms(neck, jnp.zeros(neck.ndof)))
    for j in range(neck.ndof):
        assert b[j].max() > 1e-3 and b[j].min() < -1e-3, j


def test_check_grads_dynamics(neck):
    rng = np.random.default_rng(4)
    q = jnp.asarray(rng.uniform(-0.05, 0.05, neck.ndof))
    qd = jnp.asarray(rng.uniform(-0.3, 0.3, neck.ndof))
    act = jnp.asarray(rng.uniform(0.1, 0.6, neck.nmuscle))

    def acc(q, qd, act):
        return D.acceleration(neck, q, qd, act, implicit_dt=neck.dt)

    check_grads(jax.jit(acc), (q, qd, act), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-4,
                rtol=1e-4)


def test_check_grads_rollout(neck):
    s0 = D.rest_state(neck, 0.1)
    u0 = jnp.full((15, neck.nmuscle), 0.3)

    def final_skull(u, q0):
        s = eqx.tree_at(lambda x: x.q, s0, q0)
        st, _ = D.rollout(neck, s, u)
        return D.body_poses(neck, st.q)[0][-1]

    check_grads(jax.jit(final_skull), (u0, jnp.full(neck.ndof, 0.01)), order=1,
                modes=("fwd", "rev"), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradient_wrt_model_parameters(neck):
    # the custom JVP of the kinematics falls back to the scan for model-parameter tangents
    q = jnp.full(neck.ndof, 0.03)

    def skull_x(pos):
        return D.body_poses(eqx.tree_at(lambda m: m.body_pos, neck, pos), q)[0][-1, 0]

    check_grads(jax.jit(skull_x), (neck.body_pos,), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_stability_guard(neck):
    D.check_stability(neck)
    bad = eqx.tree_at(lambda m: m.dt, neck, jnp.asarray(0.01))
    with pytest.raises(FacejaxError, match="unstable"):
        D.check_stability(bad)


def test_unknown_curves():
    with pytest.raises(FacejaxError, match="unknown muscle curves"):
        D.make_neck(curves="thelen")
