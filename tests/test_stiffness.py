"""The assembled reduced Hessian and control coupling against autodiff, and the explicit
implicit Jacobian of the reduced equilibrium against finite differences (level 0, float64)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.face import reduced as R
from facejax.face.controls import CONTROL_NAMES, face_controls
from facejax.face.model import bone_pose, build_face_model
from facejax.fit.observe import FIT_INDEX, NFIT, Observer, equilibrium_q, linearization
from facejax.mesh.generic import generic_face
from facejax.render.scene import framing_camera
from facejax.tissue import forces as tf

pytestmark = pytest.mark.heavy(3)


@pytest.fixture(scope="module")
def face():
    return generic_face(0)


@pytest.fixture(scope="module")
def model(face):
    return build_face_model(face, dtype=np.float64)


def _random_basis(model, rank, seed):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3 * model.nfree, rank)))
    return R.with_stiffness(model, model.rest, jnp.asarray(q.reshape(model.nfree, 3, rank)),
                            jnp.ones(rank))


def _controls(seed):
    rng = np.random.default_rng(seed)
    u = np.zeros(len(CONTROL_NAMES))
    u[:35] = rng.uniform(0, 1, 35)
    u[CONTROL_NAMES.index("jaw_open")] = 0.15
    u[CONTROL_NAMES.index("eyelid_close_l")] = 0.3
    u[CONTROL_NAMES.index("eyelid_close_r")] = 0.8
    return u


def test_assembled_hessian_and_coupling_match_autodiff(model):
    rb = _random_basis(model, 5, 0)
    c = face_controls(model, jnp.asarray(_controls(1)))
    # A large random displacement: springs in tension and compression, nodes in the bone.
    q = jnp.asarray(np.random.default_rng(2).normal(size=5)) * 0.3
    x = R.positions(model, rb, c, q)
    bone, normal = bone_pose(model, c)
    gap = tf.skull_contact_gap(x, bone, normal, model.node_vertex)
    assert np.sum(np.asarray(gap) < np.asarray(model.contact_margin)) > 10  # contact is exercised

    ref = jax.jit(jax.hessian(R.reduced_energy))(q, (model, rb, c))
    got = jax.jit(R.reduced_hessian)(model, rb, c, q)
    assert np.max(np.abs(got - ref)) < 1e-9 * np.max(np.abs(ref))

    def grad_q(vec):
        return jax.grad(R.reduced_energy)(q, (model, rb, face_controls(model, vec)))

    ref_c = jax.jit(jax.jacfwd(grad_q))(jnp.asarray(_controls(1)))[:, R.coupling_columns(model)]
    got_c = jax.jit(R.control_coupling)(model, rb, c, q)
    assert np.max(np.abs(got_c - ref_c)) < 1e-9 * np.max(np.abs(ref_c))


def test_explicit_equilibrium_jacobian_matches_finite_differences(model, face):
    rb = _random_basis(model, 6, 3)
    obs = Observer(model, rb, framing_camera(face, 64, 64), jnp.arange(4),
                   R.ReducedSolver(newton_steps=300, tol=1e-14))
    u = jnp.asarray(_controls(4)[FIT_INDEX]) * 0.5
    solve = eqx.filter_jit(equilibrium_q)
    q = solve(obs, u, None)
    hinv, dq_du = eqx.filter_jit(linearization)(obs, u, q)
    assert dq_du.shape == (rb.rank, NFIT)
    c = face_controls(model, jnp.zeros(len(CONTROL_NAMES)).at[FIT_INDEX].set(u))
    assert np.allclose(hinv @ jax.jit(R.reduced_hessian)(model, rb, c, q), np.eye(rb.rank),
                       atol=1e-8)
    h = 1e-5
    for k in (CONTROL_NAMES.index("zygomaticus_major_l"), 35, 37):  # a muscle, jaw, a lid
        e = jnp.zeros(NFIT).at[k].set(h)
        fd = (solve(obs, u + e, q) - solve(obs, u - e, q)) / (2 * h)
        assert np.max(np.abs(dq_du[:, k] - fd)) < 1e-5 * np.max(np.abs(fd)) + 1e-12


def test_block_sparse_hessians_match_autodiff(model):
    """The assembled lattice Hessians (the implicit solvers' CG operators) against autodiff's
    Hessian–vector products: of Π with muscles, jaw, lids and contact active, and of backward
    Euler's incremental potential (mass, damping with frozen directions)."""
    from facejax.face.integrate import _incremental_potential
    from facejax.face.model import FaceState
    from facejax.face.stiffness import incremental_hessian, potential_hessian
    from facejax.tissue.sparse import block_matvec

    rb = _random_basis(model, 5, 0)
    c = face_controls(model, jnp.asarray(_controls(1)))
    x = R.positions(model, rb, c, jnp.asarray(np.random.default_rng(2).normal(size=5)) * 0.3)
    rng = np.random.default_rng(3)
    p = jnp.asarray(rng.normal(size=x.shape))
    cols = model.hessian.cols

    hvp = jax.jvp(lambda z: jax.grad(R.potential_energy, 1)(model, z, c), (x,), (p,))[1]
    got = block_matvec(cols, jax.jit(potential_hessian)(model, x, c), p)
    assert np.max(np.abs(got - hvp)) < 1e-9 * np.max(np.abs(hvp))

    dt = 1 / 30
    x_start = x + 1e-4 * jnp.asarray(rng.normal(size=x.shape))
    state = FaceState.rest(model).replace(x=x_start)
    hvp = jax.jvp(lambda z: jax.grad(_incremental_potential)(z, (model, state, c), dt),
                  (x,), (p,))[1]
    got = block_matvec(cols, jax.jit(incremental_hessian, static_argnums=4)(model, x, c,
                                                                            x_start, dt), p)
    assert np.max(np.abs(got - hvp)) < 1e-9 * np.max(np.abs(hvp))


def test_hessian_pattern_slots_cover_every_element_block():
    """Every spring and prism block of a small lattice lands in its own row's slot for its
    column node, and blocks that touch a bone node go to the dump slot."""
    from facejax.tissue.sparse import hessian_pattern

    ij = np.array([[0, 1], [1, 2], [2, 3], [0, 4]])  # node 4 is bone
    prisms = np.array([[0, 1, 2, 3, 4, 1]])
    pat = hessian_pattern(ij, prisms, nfree=4)
    cols = np.asarray(pat.cols)
    width = cols.shape[1]
    dump = 4 * width

    def slot_of(r, c):
        return r * width + int(np.flatnonzero(cols[r] == c)[0])

    ss = np.asarray(pat.spring_slots)
    for s, (i, j) in enumerate(ij):
        expect = [(i, i), (j, j), (i, j), (j, i)]
        for k, (r, c) in enumerate(expect):
            assert ss[s, k] == (dump if max(r, c) >= 4 else slot_of(r, c))
    ps = np.asarray(pat.prism_slots).reshape(6, 6)
    for a in range(6):
        for b in range(6):
            r, c = prisms[0, a], prisms[0, b]
            assert ps[a, b] == (dump if max(r, c) >= 4 else slot_of(r, c))
    assert [int(d) for d in np.asarray(pat.diag)] == [slot_of(r, r) for r in range(4)]
