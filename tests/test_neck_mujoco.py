"""Cross-checks of the neck against C MuJoCo running the exported MJCF (float64)."""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.neck import dynamics as D
from facejax.neck import mjcf

mujoco = pytest.importorskip("mujoco")
jax.config.update("jax_enable_x64", True)  # harmless if conftest already did it

DROP_POS_TOL = 1e-3        # m, skull position after the 1 s passive drop (issue requirement)
DROP_ANGLE_TOL = 1e-3      # rad, every joint after the drop (issue requirement)
LENGTH_TOL = 1e-6          # m, muscle lengths at random poses (issue requirement)
# Muscle-driven response. Both simulators integrate the same equations (same Euler scheme with
# implicit damping, same Hill curves, same smooth activation law, same time step), so the only
# source of difference is float64 round-off (~1e-16 relative per operation) amplified by the
# dynamics over 500 steps; 1e-6 rad / 1e-6 m leaves six orders of magnitude of margin over what
# we observe (~1e-12) yet is 1000× tighter than the passive-drop requirement, so a wrong moment
# arm sign, a missing bias term or an off-by-one activation update would all fail it.
DRIVEN_ANGLE_TOL = 1e-6
DRIVEN_POS_TOL = 1e-6


def _limit_free(model):
    # MuJoCo's joint limits are soft constraints, ours a smooth penalty; both vanish inside the
    # range. The default passive neck buckles under the head's weight (a ligamentous cervical
    # spine cannot carry the head, which is why the neck needs muscle tone), reaching its
    # flexion limits within the second; so the cross-checks run both simulators without limits.
    return eqx.tree_at(lambda m: m.joint_limit_k, model, jnp.asarray(0.0))


@pytest.fixture(scope="module")
def pair():
    model = _limit_free(D.make_neck(curves="mujoco"))
    xml = mjcf.to_mjcf(model, export_limits=False)
    mj = mujoco.MjModel.from_xml_string(xml)
    return model, mj


def _mujoco_rollout(mj, ctrl, q0=None):
    d = mujoco.MjData(mj)
    if q0 is not None:
        d.qpos[:] = q0
    qs, skull = [], []
    sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "skull")
    for u in ctrl:
        d.ctrl[:] = u
        mujoco.mj_step(mj, d)
        qs.append(d.qpos.copy())
        skull.append(d.xpos[sid].copy())
    mujoco.mj_kinematics(mj, d)
    return np.array(qs), d.xpos[sid].copy(), d


def test_structure_and_names(pair):
    model, mj = pair
    names = [mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, mj.nbody)]
    assert names == ["c7", "c6", "c5", "c4", "c3", "c2", "c1", "skull"]
    assert mj.njnt == 24 and mj.nu == 72 and mj.ntendon == 72
    assert mj.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    np.testing.assert_allclose(mj.body_mass[1:], model.body_mass)
    np.testing.assert_allclose(mj.jnt_stiffness, model.joint_stiffness)
    np.testing.assert_allclose(mj.dof_damping, model.joint_damping)
    np.testing.assert_allclose(mj.qpos0, 0.0)


def test_default_export_loads_with_limits():
    model = D.make_neck()
    mj = mujoco.MjModel.from_xml_string(mjcf.to_mjcf(model))
    np.testing.assert_allclose(mj.jnt_range[:, 1], model.joint_hi)
    assert mj.jnt_limited.all()


def test_passive_drop_matches_mujoco(pair):
    model, mj = pair
    steps = int(round(1.0 / float(model.dt)))
    ctrl = np.zeros((steps, model.nmuscle))
    q_mj, skull_mj, _ = _mujoco_rollout(mj, ctrl)
    st, tr = D.simulate(model, D.rest_state(model), jnp.asarray(ctrl))
    skull = np.asarray(D.body_poses(model, st.q)[0][-1])
    assert np.linalg.norm(skull - skull_mj) < DROP_POS_TOL
    assert np.abs(np.asarray(tr.q) - q_mj).max() < DROP_ANGLE_TOL
    # the drop is a real motion, not a trivial rest state
    assert np.linalg.norm(skull - np.asarray(D.body_poses(model, jnp.zeros(24))[0][-1])) > 0.01


def test_muscle_lengths_at_random_poses(pair):
    model, mj = pair
    d = mujoco.MjData(mj)
    rng = np.random.default_rng(0)
    lengths = jax.jit(lambda q: D.muscle_lengths(model, q))
    for _ in range(20):
        q = rng.uniform(model.joint_lo, model.joint_hi)
        d.qpos[:] = q
        mujoco.mj_forward(mj, d)
        assert np.abs(d.ten_length - np.asarray(lengths(jnp.asarray(q)))).max() < LENGTH_TOL


def test_mass_matrix_bias_and_forces_match(pair):
    model, mj = pair
    d = mujoco.MjData(mj)
    rng = np.random.default_rng(1)
    f = jax.jit(lambda q, qd, a: (D.mass_matrix_and_bias(model, q, qd),
                                  D.generalized_forces(model, q, qd, a)))
    for _ in range(5):
        q, qd = rng.uniform(-0.05, 0.05, 24), rng.uniform(-1, 1, 24)
        act = rng.uniform(0, 1, 72)
        d.qpos[:], d.qvel[:], d.act[:] = q, qd, act
        mujoco.mj_forward(mj, d)
        mm = np.zeros((24, 24))
        mujoco.mj_fullM(mj, d, mm)
        (m_fj, b_fj), (tau, ten) = f(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(act))
        np.testing.assert_allclose(m_fj, mm, atol=1e-12)
        np.testing.assert_allclose(b_fj, d.qfrc_bias, atol=1e-12)
        np.testing.assert_allclose(ten, -d.actuator_force, atol=1e-9)
        np.testing.assert_allclose(tau, d.qfrc_passive + d.qfrc_actuator, atol=1e-9)


def test_muscle_driven_response_matches_mujoco(pair):
    model, mj = pair
    rng = np.random.default_rng(2)
    steps = 500
    base = rng.uniform(0.0, 0.6, model.nmuscle)
    ctrl = np.clip(base[None] + 0.3 * np.sin(np.linspace(0, 6, steps))[:, None]
                   * rng.uniform(-1, 1, model.nmuscle)[None], 0, 1)
    q_mj, skull_mj, d = _mujoco_rollout(mj, ctrl)
    st, tr = D.simulate(model, D.rest_state(model), jnp.asarray(ctrl))
    skull = np.asarray(D.body_poses(model, st.q)[0][-1])
    assert np.abs(np.asarray(tr.q) - q_mj).max() < DRIVEN_ANGLE_TOL
    assert np.linalg.norm(skull - skull_mj) < DRIVEN_POS_TOL
    np.testing.assert_allclose(np.asarray(st.act), d.act, atol=1e-9)
    assert np.abs(q_mj).max() > 0.01   # the muscles really moved the neck


REFERENCE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "reference" / \
    "myosuite_myohead.xml"


@pytest.mark.skipif(not REFERENCE.exists(), reason="reference head-neck model not present")
def test_physical_scale_against_published_model():
    # Compare masses, muscle count and strength with the published 72-muscle model (read only).
    import re
    text = REFERENCE.read_text()
    text = re.sub(r"<geom[^>]*mesh=[^>]*/>", "", text)
    text = re.sub(r"<mesh [^>]*/>", "", text)
    text = re.sub(r'\s(collision|njmax|nconmax)="[^"]*"', "", text)   # pre-3.0 attributes
    ref = mujoco.MjModel.from_xml_string(text)
    assert ref.nu == 72
    model = D.make_neck()
    names = [mujoco.mj_id2name(ref, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(ref.nbody)]
    skull_mass = ref.body_mass[names.index("skull")]
    assert 0.5 < float(model.body_mass[-1]) / skull_mass < 2.0
    # total neck muscle strength within a factor of two of the published model's
    ref_fmax = np.abs(ref.actuator_gainprm[:, 2]).sum()
    assert 0.5 < float(jnp.sum(model.muscle_fmax)) / ref_fmax < 2.0
    # head-neck height (T1 to skull joint) of the same order
    hc = np.asarray(D.body_poses(model, jnp.zeros(24))[0])
    assert 0.08 < hc[-1, 2] - hc[0, 2] < 0.2
