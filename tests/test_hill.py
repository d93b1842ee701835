"""Hill-type curves: SCIENCE.md §4 reference values, MuJoCo C functions, finite gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from facejax.muscles import hill

jax.config.update("jax_enable_x64", True)  # harmless if conftest already did it

TOL = 1e-6


def test_mujoco_length_curve_reference_values():
    # MuJoCo's own unit test values (lmin 0.5, lmax 1.5).
    l = jnp.array([0.75, 1.0, 1.25, 1.5, 0.4, 1.7])
    got = hill.mj_active_force_length(l, lmin=0.5, lmax=1.5)
    np.testing.assert_allclose(got, [0.5, 1.0, 0.5, 0.0, 0.0, 0.0], atol=1e-12)


def test_degroote_reference_values():
    fv = hill.dgf_force_velocity(jnp.array([-1.0, 0.0, 1.0]))
    np.testing.assert_allclose(fv[:2], [0.0, 1.0], atol=1e-6)
    assert abs(float(fv[2]) - 1.794) < 1e-3
    # SCIENCE.md §4 quotes f_PE(1) ≈ 0.018567 (OpenSim's unit test, epsilon 1e-4). With the
    # formula and constants it gives (kPE 4, e0 0.6, offset at l̃ = 0.2) the value is
    # (1 − e^(−16/3)) / (e^4 − e^(−16/3)) = 0.0182288; no offset in (0, 1) can reach 0.018567
    # (the supremum is 1/e^4 = 0.018316), so OpenSim's test muscle must use another e0.
    # We test the closed form of the documented formula.
    expected = (1 - np.exp(-16 / 3)) / (np.exp(4) - np.exp(-16 / 3))
    assert abs(float(hill.dgf_passive_force_length(1.0)) - expected) < 1e-12
    assert abs(expected - 0.0182288) < 1e-6
    assert abs(float(hill.dgf_passive_force_length(0.2))) < 1e-12
    # active force-length: close to 1 at optimal length, small far from it
    assert abs(float(hill.dgf_active_force_length(1.0)) - 1.0) < 0.01
    assert float(hill.dgf_active_force_length(0.4)) < 0.2


mujoco = pytest.importorskip("mujoco")


@pytest.mark.parametrize("lmin,lmax,fpmax,fvmax,vmax", [(0.5, 1.6, 1.3, 1.2, 1.5),
                                                        (0.6, 1.4, 0.8, 1.4, 10.0)])
def test_mujoco_curves_match_c(lmin, lmax, fpmax, fvmax, vmax):
    rng = np.random.default_rng(0)
    l0, fmax = 0.07, 150.0
    rmin, rmax = 0.75, 1.05
    lengthrange = np.array([rmin * l0, rmax * l0])
    prm = np.array([rmin, rmax, fmax, 200.0, lmin, lmax, vmax, fpmax, fvmax])
    for _ in range(200):
        ln = rng.uniform(0.3, 2.0)
        vn = rng.uniform(-1.5, 1.5)
        length, vel = ln * l0, vn * vmax * l0
        gain = mujoco.mju_muscleGain(length, vel, lengthrange, 1.0, prm)
        bias = mujoco.mju_muscleBias(length, lengthrange, 1.0, prm)
        my_gain = fmax * hill.mj_active_force_length(ln, lmin, lmax) * hill.mj_force_velocity(
            vn, fvmax)
        my_bias = fmax * hill.mj_passive_force_length(ln, lmax, fpmax)
        assert abs(-gain - float(my_gain)) < TOL * fmax
        assert abs(-bias - float(my_bias)) < TOL * fmax


def test_activation_rate_matches_mujoco_smooth_dynamics():
    rng = np.random.default_rng(1)
    for _ in range(200):
        u, a = rng.uniform(-0.1, 1.1), rng.uniform(0.0, 1.0)
        ta, td, w = rng.uniform(0.005, 0.02), rng.uniform(0.03, 0.06), rng.uniform(0.02, 0.5)
        ref = mujoco.mju_muscleDynamics(u, a, np.array([ta, td, w]))
        got = float(hill.activation_rate(u, a, ta, td, w))
        assert abs(ref - got) <= 1e-9 * max(1.0, abs(ref))


def test_hard_switch_refused():
    with pytest.raises(ValueError, match="smoothing"):
        hill.activation_rate(0.5, 0.5, smoothing=0.0)


@pytest.mark.parametrize("fn,x", [
    (hill.dgf_active_force_length, jnp.array([0.55, 0.9, 1.0, 1.3])),
    (hill.dgf_force_velocity, jnp.array([-0.9, -0.2, 0.0, 0.7])),
    (hill.dgf_passive_force_length, jnp.array([0.8, 1.0, 1.4])),
    (hill.mj_active_force_length, jnp.array([0.6, 0.9, 1.1, 1.5])),
    (hill.mj_force_velocity, jnp.array([-0.7, -0.1, 0.1])),
    (hill.mj_passive_force_length, jnp.array([1.1, 1.25, 1.5])),
])
def test_curve_gradients(fn, x):
    check_grads(fn, (x,), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_activation_rate_gradients_finite_at_switch():
    # at u == a MJX's hard switch gives NaN; ours is smooth there
    g = jax.grad(lambda u: hill.activation_rate(u, 0.3, 0.01, 0.04, 0.1))(0.3)
    assert np.isfinite(float(g)) and float(g) > 0
    check_grads(lambda u, a: hill.activation_rate(u, a, 0.01, 0.04, 0.1),
                (jnp.array([0.2, 0.31, 0.8]), jnp.array([0.3, 0.3, 0.4])), order=1,
                modes=("fwd", "rev"), eps=1e-6)


def test_muscle_force_shape_and_sign():
    f = hill.muscle_force(jnp.array([0.0, 1.0]), 1.0, 0.0, 100.0, kind="degroote")
    assert f.shape == (2,)
    assert 0 < float(f[0]) < 5 and 95 < float(f[1]) < 105
    with pytest.raises(ValueError, match="unknown muscle curves"):
        hill.curves("thelen")
