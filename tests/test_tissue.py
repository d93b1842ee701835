"""Tissue lattice, forces and integrators: analytic cases, invariants and gradient checks."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import REVERSE_THROUGH_SOLVES
from jax.test_util import check_grads

from facejax.errors import FacejaxError
from facejax.face.integrate import (
    EquilibriumSolver,
    ExplicitEuler,
    ImplicitEuler,
    check_time_step,
    constant_controls,
    equilibrium,
    simulate,
    stable_time_step,
)
from facejax.face.model import (
    Controls,
    FaceModel,
    FaceState,
    build_face_model,
    conservative_force,
    kinetic_energy,
    potential_energy,
    tissue_energy,
)
from facejax.muscles.facial import no_muscles
from facejax.tissue import forces as tf
from facejax.tissue.lattice import PRISM_TETS, build_lattice

pytestmark = pytest.mark.heavy(5)

GRAD_RTOL = 1e-4  # finite differences in float64 through iterative solves
TIGHT = EquilibriumSolver(newton_steps=40, tol=1e-13, cg_rtol=1e-11, cg_max_steps=4000)


@pytest.fixture
def model(patch_face):
    return build_face_model(patch_face, dtype=np.float64, with_muscles=False)


def _no_gravity(model):
    return eqx.tree_at(lambda m: m.gravity, model, jnp.zeros(3))


def _undamped(model):
    return eqx.tree_at(lambda m: (m.damping_time, m.mass_damping), model,
                       (jnp.zeros(()), jnp.zeros(())))


def test_lattice_counts_and_mass(patch_face):
    lat = build_lattice(patch_face)
    nv, nt = patch_face.nvert, patch_face.nface
    assert lat.nfree == 3 * nv and lat.nprism == 3 * nt
    assert np.all(lat.prism_volume > 0)
    # Mass: density times the tissue volume, less the half of each muscle-layer prism that is
    # lumped onto its three bone nodes.
    lumped_on_bone = 0.5 * lat.prism_volume[lat.prism_layer == 2].sum()
    np.testing.assert_allclose(lat.node_mass.sum(),
                               1100.0 * (lat.prism_volume.sum() - lumped_on_bone), rtol=1e-12)
    assert np.all(lat.spring_rest > 0) and np.all(lat.spring_k_unit >= 0)
    assert lat.fit_error < 0.5
    # The shear term's stiffness is positive semidefinite and closes part of the springs' gap.
    assert np.linalg.eigvalsh(lat.prism_shear_unit).min() > -1e-12
    assert lat.stiffness_error < lat.fit_error


def test_lattice_ignores_the_order_a_triangle_lists_its_vertices():
    """Rotating each triangle's vertex list changes nothing: the prisms' tetrahedral split and
    spring fit follow the vertex numbering only (so a mirrored face gets the mirrored lattice)."""
    import dataclasses

    from facejax.mesh import generic_face

    face = generic_face(0)
    shift = np.random.default_rng(3).integers(0, 3, face.nface)
    rolled = np.stack([np.roll(t, k) for t, k in zip(face.faces, shift, strict=True)])
    a, b = build_lattice(face), build_lattice(dataclasses.replace(face, faces=rolled))
    np.testing.assert_array_equal(a.prism_nodes, b.prism_nodes)
    np.testing.assert_array_equal(a.prism_sign, b.prism_sign)
    np.testing.assert_array_equal(a.spring_ij, b.spring_ij)
    np.testing.assert_allclose(b.rest, a.rest, rtol=0, atol=1e-15)  # normals: rounding only
    np.testing.assert_allclose(b.spring_k_unit, a.spring_k_unit, rtol=0,
                               atol=1e-9 * a.spring_k_unit.max())
    np.testing.assert_allclose(b.prism_volume, a.prism_volume, rtol=1e-12)
    assert np.all(a.prism_volume > 0) and set(np.unique(a.prism_sign)) == {-1, 1}
    # The tets are conforming: two prisms that share a side face split it the same way.
    diagonals = {}
    for nodes in a.prism_nodes:
        for tet in nodes[PRISM_TETS]:
            for u in tet:
                for w in tet:
                    if u // face.nvert < w // face.nvert and u % face.nvert != w % face.nvert:
                        face_key = (u // face.nvert, *sorted((u % face.nvert, w % face.nvert)))
                        diagonals.setdefault(face_key, set()).add((u, w))
    assert all(len(d) == 1 for d in diagonals.values())


def test_forces_are_minus_energy_gradient(model):
    """The spring force written from the biphasic law equals −∇ of the spring energy."""
    rng = np.random.default_rng(0)
    x = model.rest + 1e-3 * rng.standard_normal(model.rest.shape)
    bone = model.bone_rest
    xa = jnp.concatenate([x, bone])
    k = model.spring_k()

    def spring_only(xa):
        return tf.spring_energy(xa, model.spring_ij, model.spring_rest, k, model.biphasic_strain,
                                model.biphasic_ratio, model.biphasic_width)

    i, j = model.spring_ij[:, 0], model.spring_ij[:, 1]
    d = xa[j] - xa[i]
    length = jnp.linalg.norm(d, axis=1)
    s = length / model.spring_rest - 1
    # dψ/ds = s + (ratio − 1) softplus(s − s_t) · sigmoid((s − s_t)/w): the stiffened law.
    w = model.biphasic_width
    over = w * jax.nn.softplus((s - model.biphasic_strain) / w)
    dpsi = s + (model.biphasic_ratio - 1) * over * jax.nn.sigmoid((s - model.biphasic_strain) / w)
    tension = k * model.spring_rest * dpsi  # N, along the spring
    f = (tension / length)[:, None] * d
    expected = jax.ops.segment_sum(f, i, xa.shape[0]) - jax.ops.segment_sum(f, j, xa.shape[0])
    np.testing.assert_allclose(-jax.grad(spring_only)(xa), expected, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("mirror", [False, True])
def test_fused_tissue_forces_equal_autodiff_and_the_viscous_forces(patch_face, mirror):
    """The explicit step's fused kernel (total_force: tf.spring_forces + tf.prism_forces with
    hand-written gradients) against the reference paths: −∇Π by autodiff plus damping_force,
    on a strained (past the biphasic threshold), moving, jaw-rotated lattice, for both prism
    orientations (a mirrored face flips ``prism_sign``)."""
    import dataclasses

    from facejax.face.model import damping_force, total_force

    face = patch_face
    if mirror:
        face = dataclasses.replace(face, vertices=face.vertices * np.array([-1.0, 1.0, 1.0]),
                                   faces=face.faces[:, ::-1].copy())
    model = build_face_model(face, dtype=np.float64, with_muscles=False)
    rng = np.random.default_rng(5)
    x = model.rest * (1.0 + 0.3 * rng.uniform(-1, 1, (model.nfree, 1))) + \
        1e-3 * rng.standard_normal(model.rest.shape)
    v = 0.05 * rng.standard_normal(model.rest.shape)
    state = FaceState.rest(model).replace(x=jnp.asarray(x), v=jnp.asarray(v))
    c = Controls.zeros(model).replace(jaw=jnp.asarray(0.1),
                                      external=jnp.asarray(rng.standard_normal(x.shape)))
    expected = conservative_force(model, state.x, c) + damping_force(model, state.x, state.v, c)
    got = total_force(model, state, c)
    scale = float(jnp.abs(expected).max())
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-11 * scale)
    # The strains reach the stiffened branch, so the biphasic law is exercised.
    ij = np.asarray(model.spring_ij)
    free = (ij < model.nfree).all(1)
    d = x[ij[free, 1]] - x[ij[free, 0]]
    strain = np.linalg.norm(d, axis=1) / np.asarray(model.spring_rest)[free] - 1.0
    assert np.any(strain > 0.25) and np.any(strain < -0.1)


def test_safe_norm_has_finite_gradient_at_zero():
    g = jax.grad(lambda d: tf.safe_norm(d))(jnp.zeros(3))
    assert np.all(np.isfinite(g))
    e = jax.grad(lambda x: tf.spring_energy(x, jnp.array([[0, 1]]), jnp.array([1e-3]),
                                            jnp.array([10.0]), 0.2, 5.0, 0.02))(jnp.zeros((2, 3)))
    assert np.all(np.isfinite(e))


def test_internal_forces_are_translation_and_rotation_free(model):
    """Σ F = 0 and Σ x × F = 0 over all nodes: the tissue conserves momentum."""
    rng = np.random.default_rng(1)
    xa = jnp.concatenate([model.rest, model.bone_rest])
    xa = xa + 1e-3 * rng.standard_normal(xa.shape)
    f = -jax.grad(lambda xa: tissue_energy(model, xa[: model.nfree], xa[model.nfree:]))(xa)
    scale = jnp.abs(f).max()
    np.testing.assert_allclose(f.sum(0) / scale, 0.0, atol=1e-11)
    np.testing.assert_allclose(jnp.cross(xa, f).sum(0) / scale, 0.0, atol=1e-11)


def test_momentum_is_conserved_without_bone_or_external_forces(model):
    # Cut the muscle gap (the only coupling to bone) and the drag; keep internal damping.
    free = eqx.tree_at(lambda m: (m.layer_modulus, m.contact_k, m.mass_damping, m.gravity), model,
                       (model.layer_modulus.at[2].set(0.0), jnp.zeros_like(model.contact_k),
                        jnp.zeros(()), jnp.zeros(3)))
    rng = np.random.default_rng(2)
    v0 = 0.01 * rng.standard_normal(model.rest.shape)
    state = FaceState.rest(model).replace(v=jnp.asarray(v0))
    dt = 0.5 * stable_time_step(free)
    final, _ = simulate(free, state, constant_controls(Controls.zeros(free), 4),
                        ExplicitEuler(dt), substeps=50)
    p0 = (free.node_mass[:, None] * state.v).sum(0)
    p1 = (free.node_mass[:, None] * final.v).sum(0)
    np.testing.assert_allclose(p1, p0, atol=1e-12 * float(jnp.abs(free.node_mass).sum()))


def _point_spring(k=50.0, mass=1e-3, length=0.01) -> FaceModel:
    """One free node on a spring to one bone node, along x: the analytic oscillator."""
    f64 = jnp.float64
    return FaceModel(
        nvert=1, nfree=1, spring_ij=jnp.array([[0, 1]], jnp.int32),
        prism_nodes=jnp.zeros((0, 6), jnp.int32), prism_sign=jnp.zeros((0,), jnp.int32),
        prism_layer=jnp.zeros((0,), jnp.int32),
        node_vertex=jnp.zeros((1,), jnp.int32),
        spring_rest=jnp.array([length]), spring_k_unit=jnp.array([[k, 0.0, 0.0]]),
        layer_modulus=jnp.array([1.0, 1.0, 1.0]), biphasic_strain=jnp.array(10.0, f64),
        biphasic_ratio=jnp.array(1.0, f64), biphasic_width=jnp.array(0.02, f64),
        damping_time=jnp.array(0.0, f64), mass_damping=jnp.array(0.0, f64),
        prism_rest_volume=jnp.zeros((0,)), prism_shear_weights=jnp.zeros((0, 3, 6)),
        prism_shear_unit=jnp.zeros((0, 2, 2)), volume_modulus_ratio=jnp.array(0.0, f64),
        node_mass=jnp.array([mass]), rest=jnp.array([[length, 0.0, 0.0]]),
        bone_rest=jnp.zeros((1, 3)), bone_normal_rest=jnp.array([[1.0, 0.0, 0.0]]),
        mandible=jnp.zeros((1,)), hinge=jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]),
        contact_k=jnp.zeros((1,)), contact_margin=jnp.full((1,), 1e-3), gravity=jnp.zeros(3),
        column_stiffness=jnp.full((1, 3, 3), k) * jnp.eye(3), muscles=no_muscles(f64),
        lid_shift=jnp.zeros((2, 1, 3)), lid_k=jnp.zeros((2, 1)),
        tau_activation=jnp.array([0.015, 0.05]),
    )


def test_single_spring_oscillates_at_sqrt_k_over_m():
    k, mass, amp = 50.0, 1e-3, 1e-4
    model = _point_spring(k, mass)
    omega = np.sqrt(k / mass)
    dt = 2 * np.pi / omega / 400
    state = FaceState.rest(model).replace(x=model.rest + jnp.array([[amp, 0.0, 0.0]]))
    nframe = 1200
    _, traj = simulate(model, state, constant_controls(Controls.zeros(model), nframe),
                       ExplicitEuler(dt))
    u = np.asarray(traj.x[:, 0, 0] - model.rest[0, 0])
    t = np.asarray(traj.t)
    expected = amp * np.cos(omega * t)
    # Symplectic Euler's orbit is a slightly sheared ellipse: amplitude error ~ ω dt / 2.
    np.testing.assert_allclose(u, expected, atol=omega * dt * amp)
    # Zero crossings give the period independently of the amplitude check.
    crossings = t[:-1][np.sign(u[:-1]) != np.sign(u[1:])]
    period = 2 * np.mean(np.diff(crossings))
    assert period == pytest.approx(2 * np.pi / omega, rel=1e-3)


def test_undamped_lattice_energy_drift_under_one_percent(model):
    m = _undamped(_no_gravity(model))
    rng = np.random.default_rng(3)
    v0 = 0.02 * rng.standard_normal(m.rest.shape)
    state = FaceState.rest(m).replace(v=jnp.asarray(v0))
    c = Controls.zeros(m)
    # Symplectic Euler's energy error oscillates with amplitude ~ (ω dt)² / 4 and does not drift.
    dt = 0.2 * stable_time_step(m)
    e0 = float(kinetic_energy(m, state) + potential_energy(m, state.x, c))
    final, traj = simulate(m, state, constant_controls(c, 100), ExplicitEuler(dt), substeps=100)
    e1 = float(kinetic_energy(m, final) + potential_energy(m, final.x, c))
    assert np.all(np.isfinite(traj.x))
    assert abs(e1 - e0) / e0 < 0.01  # 10,000 steps


def test_rest_state_stays_at_rest(model):
    m = _no_gravity(model)
    c = constant_controls(Controls.zeros(m), 5)
    for integ, sub in ((ExplicitEuler(0.5 * stable_time_step(m)), 200), (ImplicitEuler(1 / 30), 1)):
        final, _ = simulate(m, FaceState.rest(m), c, integ, substeps=sub)
        assert float(jnp.abs(final.x - m.rest).max()) < 1e-9
        assert float(jnp.abs(final.v).max()) < 1e-7


def test_strong_push_never_enters_the_skull(model):
    from facejax.face.model import bone_pose
    from facejax.tissue.forces import skull_contact_gap

    m = model
    normal = m.bone_normal_rest[m.node_vertex[: m.nvert]]
    push = jnp.zeros_like(m.rest).at[: m.nvert].set(-5.0 * normal)  # 5 N per skin node, inward
    c = Controls.zeros(m).replace(external=push)
    final, traj = simulate(m, FaceState.rest(m), constant_controls(c, 10), ImplicitEuler(1 / 30))
    bone, bn = bone_pose(m, c)
    for x in traj.x:
        gap = skull_contact_gap(x, bone, bn, m.node_vertex)
        assert float(gap.min()) >= -1e-12
    # The push really did compress the tissue a lot.
    assert float(jnp.abs(final.x - m.rest).max()) > 1e-3


def test_equilibrium_agrees_with_long_damped_rollout(model):
    c = Controls.zeros(model)
    eq = equilibrium(model, c, solver=TIGHT)
    residual = conservative_force(model, eq.x, c)
    assert float(jnp.abs(residual).max()) < 1e-8
    final, _ = simulate(model, FaceState.rest(model), constant_controls(c, 90),
                        ImplicitEuler(1 / 30))
    sag = float(jnp.abs(eq.x - model.rest).max())
    assert sag > 1e-6
    assert float(jnp.abs(final.x - eq.x).max()) < 0.01 * sag


def test_implicit_step_tracks_fine_explicit_reference(model):
    """Implicit Euler at a small step reproduces a fine explicit run of a gravity drop."""
    c = constant_controls(Controls.zeros(model), 10)
    dt_e = 0.5 * stable_time_step(model)
    frame = 2e-3
    sub = int(round(frame / dt_e))
    ref, _ = simulate(model, FaceState.rest(model), c, ExplicitEuler(frame / sub), substeps=sub)
    moved = float(jnp.abs(ref.x - model.rest).max())
    errors = []
    for sub in (4, 16):  # backward Euler is first order: the error shrinks with its step
        imp, _ = simulate(model, FaceState.rest(model), c, ImplicitEuler(frame / sub), substeps=sub)
        errors.append(float(jnp.abs(imp.x - ref.x).max()))
    assert errors[1] < 0.5 * errors[0]
    assert errors[1] < 0.1 * moved


def test_stability_guard_refuses_unstable_step(model):
    limit = stable_time_step(model)
    check_time_step(model, ExplicitEuler(0.5 * limit))
    with pytest.raises(FacejaxError, match="exceeds the explicit stability limit"):
        check_time_step(model, ExplicitEuler(10 * limit))


def test_divergence_guard_reports_non_finite_state(model):
    limit = stable_time_step(model)
    c = constant_controls(Controls.zeros(model), 20)
    with pytest.raises(Exception, match="simulation diverged"):
        final, _ = simulate(model, FaceState.rest(model), c, ExplicitEuler(50 * limit),
                            substeps=200)
        final.x.block_until_ready()


# ----------------------------------------------------------------------------- gradients


def test_check_grads_explicit_step_and_rollout(model):
    m = model
    rng = np.random.default_rng(4)
    ext = jnp.asarray(1e-3 * rng.standard_normal(m.rest.shape))
    dt = 0.5 * stable_time_step(m)
    integ = ExplicitEuler(dt)

    # Differentiate with respect to dimensionless scale factors so one FD step suits every input.
    def step_skin(ext, modulus_scale):
        mm = eqx.tree_at(lambda q: q.layer_modulus, m, m.layer_modulus * modulus_scale)
        s = integ.step(mm, FaceState.rest(mm), Controls.zeros(mm).replace(external=ext))
        return s.x[:5] * 1e3

    ones3 = jnp.ones(3)
    check_grads(step_skin, (ext, ones3), order=1, modes=("fwd", "rev"), rtol=GRAD_RTOL)

    def rollout(ext, mass_scale):
        mm = eqx.tree_at(lambda q: q.node_mass, m, m.node_mass * mass_scale)
        c = constant_controls(Controls.zeros(mm).replace(external=ext), 3)
        final, _ = simulate(mm, FaceState.rest(mm), c, integ, substeps=4, checkpoint=True)
        return final.x[:5] * 1e3

    check_grads(rollout, (ext, jnp.ones(())), order=1, modes=("fwd", "rev"), rtol=GRAD_RTOL)


def test_check_grads_implicit_step(model):
    m = model
    integ = ImplicitEuler(1 / 30, newton_steps=30, tol=1e-13, cg_rtol=1e-11, cg_max_steps=4000)
    rng = np.random.default_rng(5)
    ext = jnp.asarray(1e-3 * rng.standard_normal(m.rest.shape))

    def f(ext, rest_scale):
        mm = eqx.tree_at(lambda q: q.spring_rest, m, m.spring_rest * rest_scale)
        s = integ.step(mm, FaceState.rest(mm), Controls.zeros(mm).replace(external=ext))
        return s.x[:4] * 1e3

    check_grads(f, (ext, jnp.ones(m.spring_rest.shape)), order=1, modes=REVERSE_THROUGH_SOLVES,
                rtol=GRAD_RTOL, eps=1e-6)


def test_check_grads_through_equilibrium(model):
    m = model
    rng = np.random.default_rng(6)
    ext = jnp.asarray(1e-3 * rng.standard_normal(m.rest.shape))

    def f(ext, modulus_scale, jaw):
        mm = eqx.tree_at(lambda q: q.layer_modulus, m, m.layer_modulus * modulus_scale)
        s = equilibrium(mm, Controls.zeros(mm).replace(external=ext, jaw=jaw), solver=TIGHT)
        return s.x[:4] * 1e3

    check_grads(f, (ext, jnp.ones(3), jnp.asarray(0.01)), order=1, modes=REVERSE_THROUGH_SOLVES,
                rtol=GRAD_RTOL, eps=1e-6)


@pytest.mark.slow  # builds and solves level 1 in float64: about a minute on 2 cores
def test_gravity_sag_agrees_across_levels():
    """The bundled face's equilibrium sag under gravity agrees within 10 % at Loop levels 0
    and 1: the mean over the vertices the levels share, and the peak."""
    from facejax.mesh import generic_face

    sags = []
    for level in (0, 1):
        m = build_face_model(generic_face(level), dtype=np.float64)
        eq = equilibrium(m, Controls.zeros(m))
        sags.append(np.linalg.norm(np.asarray(eq.x[: m.nvert] - m.rest[: m.nvert]), axis=1))
    coarse, fine = sags[0], sags[1][: sags[0].size]  # Loop keeps the coarse vertices first
    assert coarse.max() > 1e-5  # a real sag: a fraction of a millimetre
    assert abs(fine.mean() / coarse.mean() - 1.0) < 0.10
    assert abs(sags[1].max() / coarse.max() - 1.0) < 0.10


def _slab(thickness: float, edge: float = 0.007, size: float = 0.1):
    """A flat, irregularly triangulated square of skin in the xy plane (normal +z) with uniform
    tissue ``thickness`` over bone, m."""
    from scipy.spatial import Delaunay

    from facejax.mesh.facemesh import FaceMesh

    grid = np.arange(-size / 2, size / 2 + 1e-9, edge)
    pts = np.stack(np.meshgrid(grid, grid), -1).reshape(-1, 2)
    inner = np.all(np.abs(pts) < size / 2 - 1e-9, axis=1)
    pts[inner] += np.random.default_rng(0).uniform(-0.3 * edge, 0.3 * edge, (inner.sum(), 2))
    tri = Delaunay(pts).simplices
    v = np.c_[pts, np.zeros(len(pts))]
    area = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])[:, 2]
    tri = np.where((area < 0)[:, None], tri[:, ::-1], tri)[np.abs(area) > 0.05 * edge**2]
    nv = len(v)
    return FaceMesh(vertices=v, faces=tri, uv=np.zeros((nv, 2)), landmarks={},
                    thickness=np.full(nv, thickness), mandible=np.zeros(nv),
                    hinge=np.array([[0.05, 0.0, -0.05], [-0.05, 0.0, -0.05]]),
                    langer=np.tile([1.0, 0.0, 0.0], (nv, 1)), texture=np.zeros((2, 2, 3), np.uint8),
                    name="slab")


def test_layered_slab_sags_as_analytic_simple_shear():
    """A slab of the three tissue layers on fixed bone, loaded by gravity along its surface, is
    in simple shear: the stress at depth s is τ = ρ g s, so the surface moves by
    u = Σ_layers ∫ ρ g s / G ds with G = E / (2 (1 + ν)), ν = 1/4. The lattice matches it at two
    Loop levels, whose prisms are flat (edge 7 mm over 1.25–2 mm layers) and then near-cubic."""
    from facejax.mesh import loop_subdivide
    from facejax.tissue.lattice import TissueParams

    thickness = 0.005
    params = TissueParams(langer_anisotropy=0.0)
    depth = np.array([0.0, *params.layer_fractions, 1.0]) * thickness
    shear = 0.4 * np.asarray(params.layer_modulus)
    analytic = sum(params.density * 9.81 * (depth[k + 1] ** 2 - depth[k] ** 2) / (2 * shear[k])
                   for k in range(3))
    face = _slab(thickness)
    for _ in range(2):
        m = build_face_model(face, params, dtype=np.float64, with_muscles=False)
        eq = equilibrium(m, Controls.zeros(m))
        centre = np.linalg.norm(face.vertices[:, :2], axis=1) < 0.015  # away from the free edges
        sag = -np.asarray(eq.x[: m.nvert, 1] - m.rest[: m.nvert, 1])[centre].mean()
        assert sag == pytest.approx(analytic, rel=0.03)
        face = loop_subdivide(face)


def test_shear_term_is_rotation_invariant_and_dissipative(model):
    """The transverse-shear energy vanishes under a rigid motion of the lattice; its viscous
    force vanishes for a rigid velocity and never does positive work."""
    from scipy.spatial.transform import Rotation

    xa = jnp.concatenate([model.rest, model.bone_rest])
    nodes = model.prism_nodes
    args = (model.prism_shear_weights, model.prism_rest_volume, model.shear_stiffness())
    rot = jnp.asarray(Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix())
    moved = xa @ rot.T + jnp.array([0.01, -0.02, 0.005])
    assert float(tf.shear_energy(tf.prism_corners(xa + 1e-4, nodes), *args)) < 1e-20
    assert float(tf.shear_energy(tf.prism_corners(moved, nodes), *args)) < 1e-20

    def damping(v):
        return tf.shear_damping_force(tf.prism_corners(xa, nodes), tf.prism_corners(v, nodes),
                                      nodes, *args, model.damping_time, model.nnode)

    spin = jnp.cross(jnp.array([0.0, 2.0, -1.0]), xa) + jnp.array([0.1, 0.0, 0.3])  # rigid, m/s
    assert float(jnp.abs(damping(spin)).max()) < 1e-12
    v = jnp.asarray(np.random.default_rng(4).standard_normal(xa.shape))
    f = damping(v)
    # Linear in v and derived from the dissipation R = ½ vᵀ C v: f = −∂R/∂v.
    dissipation = 0.5 * jnp.sum(-f * v)
    np.testing.assert_allclose(-jax.grad(lambda u: 0.5 * jnp.sum(-damping(u) * u))(v), f,
                               rtol=1e-9, atol=1e-12 * float(jnp.abs(f).max()))
    assert float(dissipation) > 0.0
