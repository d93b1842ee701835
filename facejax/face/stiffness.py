"""The face's stiffness assembled element by element: in a subspace, Jᵀ (∂²Π/∂x²) J, and in
full, as the block-sparse matrices of the implicit solvers' Newton steps.

The reduced Hessian of :func:`facejax.face.reduced.reduced_energy` by forward-over-reverse autodiff
costs r Hessian–vector products of the whole lattice (~250 ms on level 0, r = 84, 2-core CPU).
Here every energy term's small local Hessian (3×3 per spring, fibre and contact node, 18×18 per
prism for volume and transverse shear) is formed directly and scattered into the lattice's
block-sparse pattern (:mod:`facejax.tissue.sparse`): that is ∂²Π/∂x² (:func:`potential_hessian`,
~23 ms on level 0) and, with mass and damping, backward Euler's step Hessian
(:func:`incremental_hessian`, ~0.12 s on level 1). The reduced Hessian Jᵀ (∂²Π/∂x²) J in a
subspace with Jacobian J = ∂x/∂q is that matrix's product with J, a few nodes at a time
(:func:`facejax.tissue.sparse.projected_product`): ~50 ms on level 0 at r = 96, where applying
each element's Hessian to its nodes' rows of J and scattering K J onto the nodes took 125–160 ms
(the scatter of r-wide rows dominated).

The local energies are the formulas of :func:`facejax.face.model.potential_energy`'s terms,
built from the same density functions; ``tests/test_stiffness.py`` checks the assembly against
autodiff's Hessian, so the two cannot drift apart silently.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from facejax.face.model import Controls, FaceModel, all_nodes, bone_pose, muscle_anchors
from facejax.muscles.facial import force_length_integral
from facejax.tissue import forces as tf
from facejax.tissue.sparse import assemble, projected_product


def _prism_volume_local(p: jax.Array) -> jax.Array:
    """() m³: the volume of one prism from its six nodes ``p`` (6, 3) by the lattice's formula,
    taking their order as counter-clockwise (the caller applies ``prism_sign``)."""
    return tf.prism_volume(tuple(p[k][None] for k in range(6)), 1)[0]


def _volume_third_derivative(dtype) -> jax.Array:
    """(18, 18, 18): ∂³V/∂p³. The prism volume is a cubic form in the 18 node coordinates, so
    its Hessian is linear in them: ∇²V(p) = T · p."""
    flat = lambda z: _prism_volume_local(z.reshape(6, 3))  # noqa: E731
    return jax.jacfwd(jax.hessian(flat))(jnp.zeros(18, dtype))


def _spring_hessians(model: FaceModel, xa: jax.Array) -> jax.Array:
    """(nspring, 3, 3) N/m: ∂²E_s/∂d² of each spring in its end-to-end vector d."""
    k = model.spring_k()

    def energy(d, rest, kk):
        strain = tf.safe_norm(d) / rest - 1.0
        return kk * rest**2 * tf.biphasic_energy_density(
            strain, model.biphasic_strain, model.biphasic_ratio, model.biphasic_width)

    i, j = model.spring_ij[:, 0], model.spring_ij[:, 1]
    return jax.vmap(jax.hessian(energy))(xa[j] - xa[i], model.spring_rest, k)


def _prism_hessians(model: FaceModel, xa: jax.Array) -> jax.Array:
    """(nprism, 18, 18) N/m: Hessian of the prism terms, volume preservation ½ κ V₀ (V/V₀ − 1)²
    and the transverse shear, in the prism's node coordinates."""
    p = xa[model.prism_nodes].reshape(-1, 18)
    sign = model.prism_sign.astype(p.dtype)[:, None]
    hv = (sign * (p @ _volume_third_derivative(p.dtype).reshape(18, -1))).reshape(-1, 18, 18)
    g = 0.5 * jnp.einsum("pab,pb->pa", hv, p)  # ∇V: V is homogeneous of degree 3
    v = jnp.sum(g * p, -1) / 3.0
    v0 = model.prism_rest_volume
    kappa = model.volume_modulus_ratio * model.layer_modulus[model.prism_layer]
    volume = ((kappa / v0)[:, None, None] * g[:, :, None] * g[:, None, :]
              + (kappa * (v / v0 - 1.0))[:, None, None] * hv)
    return volume + _shear_hessians(model, p)


def _shear_hessians(model: FaceModel, p: jax.Array, curvature: bool = True) -> jax.Array:
    """(nprism, 18, 18) N/m: Hessian of each prism's transverse-shear term ½ V₀ γᵀ G γ,
    ``p (nprism, 18)`` its node coordinates (without ``curvature``: its Gauss–Newton part
    V₀ ∇γᵀ G ∇γ alone).

    With f_k = Σ_b w_kb x_b and γ_a = f_a · f_n, ∂γ_a/∂x_b = w_ab f_n + w_nb f_a and
    ∂²γ_a/∂x_b∂x_c = (w_ab w_nc + w_nb w_ac) I₃, so the Hessian is
    V₀ (Σ_ab G_ab ∇γ_a ∇γ_bᵀ + Σ_a (G γ)_a ∇²γ_a).
    """
    w = model.prism_shear_weights  # (nprism, 3, 6)
    f = jnp.einsum("pkb,pbi->pki", w, p.reshape(-1, 6, 3))  # (nprism, 3, 3): F t₁, F t₂, F n
    gamma = jnp.einsum("pai,pi->pa", f[:, :2], f[:, 2])
    grad = (w[:, :2, :, None] * f[:, 2, None, None, :]
            + w[:, 2, None, :, None] * f[:, :2, None, :]).reshape(-1, 2, 18)
    g = model.shear_stiffness()
    v0 = model.prism_rest_volume[:, None, None]
    stress = jnp.einsum("pab,pb->pa", g, gamma)
    gauss_newton = jnp.einsum("pai,pab,pbj->pij", grad, g, grad)
    if not curvature:
        return v0 * gauss_newton
    coupling = jnp.einsum("pa,pab,pc->pbc", stress, w[:, :2], w[:, 2])  # Σ_a σ_a w_a w_nᵀ
    bend = jnp.kron(coupling + jnp.swapaxes(coupling, 1, 2), jnp.eye(3, dtype=p.dtype))
    return v0 * (gauss_newton + bend)


def _fibre_hessians(model: FaceModel, x: jax.Array, controls: Controls) -> jax.Array:
    """(nentry, 3, 3) N/m: each muscle fibre's Hessian in its insertion node's position."""
    mu = model.muscles
    scale = (controls.activation * mu.fmax)[mu.muscle] * mu.weight * mu.rest_length

    def energy(y, anchor, metric, rest, sc):
        length = jnp.sqrt(jnp.sum(metric * (y - anchor) ** 2) + 1e-24)
        return sc * force_length_integral(length / rest)

    return jax.vmap(jax.hessian(energy))(x[mu.node], muscle_anchors(model, controls.jaw),
                                         mu.metric, mu.rest_length, scale)


def _contact_hessians(model: FaceModel, x: jax.Array, bone, normal) -> jax.Array:
    """(nfree, 3, 3) N/m: the skull-contact penalty's Hessian at each free node."""

    def energy(y, point, n, k, margin):
        gap = jnp.sum((y - point) * n)
        return 0.5 * k * tf.softplus(margin - gap, 0.25 * margin) ** 2

    v = model.node_vertex
    return jax.vmap(jax.hessian(energy))(x, bone[v], normal[v], model.contact_k,
                                         model.contact_margin)


def projected_hessian(model: FaceModel, x: jax.Array, controls: Controls,
                      jf: jax.Array) -> jax.Array:
    """(r, r) N/m: Jᵀ K(x) J, K = ∂²Π/∂x² at free-node positions ``x`` (nfree, 3) under
    ``controls`` and J = ``jf`` (nfree, 3, r) a subspace Jacobian ∂x/∂q (x affine in q).

    Exact up to rounding (the same as autodiff's Hessian of Π(x(q))); gravity and external
    loads are linear in x and contribute nothing. Traceable.
    """
    h = projected_product(model.hessian.cols, potential_hessian(model, x, controls), jf)
    return 0.5 * (h + h.T)


# ----------------------------------------------------------------------------- the full Hessian


def node_hessians(model: FaceModel, x: jax.Array, controls: Controls, bone, normal) -> jax.Array:
    """(nfree, 3, 3) N/m: the per-node terms of ∂²Π/∂x² — muscle fibres, skull contact and the
    closing lids."""
    mu = model.muscles
    h = _contact_hessians(model, x, bone, normal)
    h = h.at[mu.node].add(_fibre_hessians(model, x, controls))
    lid = jnp.einsum("e,en->n", controls.eyelid, model.lid_k)  # the lids' pull, N/m per node
    return h + lid[:, None, None] * jnp.eye(3, dtype=x.dtype)


def potential_hessian(model: FaceModel, x: jax.Array, controls: Controls) -> jax.Array:
    """(nfree, 3, 3K) N/m: ∂²Π/∂x² of :func:`facejax.face.model.potential_energy` at ``x``
    (nfree, 3), assembled in ``model.hessian``'s pattern. Exact up to rounding."""
    bone, normal = bone_pose(model, controls)
    xa = all_nodes(model, x, bone)
    return assemble(model.hessian, _spring_hessians(model, xa), _prism_hessians(model, xa),
                    node_hessians(model, x, controls, bone, normal))


def incremental_hessian(model: FaceModel, x: jax.Array, controls: Controls, x_start: jax.Array,
                        dt: float) -> jax.Array:
    """(nfree, 3, 3K) N/m: the Hessian of backward Euler's incremental potential
    (:func:`facejax.face.integrate.ImplicitEuler`) at ``x`` for a step of ``dt`` seconds from
    ``x_start``: (1/dt² + α/dt) M + ∂²Π/∂x² + the damping's dissipation (the springs'
    γ u uᵀ / dt and the prisms' τ V₀ ∇γᵀ G ∇γ / dt, directions frozen at ``x_start``)."""
    bone, normal = bone_pose(model, controls)
    xa = all_nodes(model, x, bone)
    xs = all_nodes(model, x_start, bone)
    d = xs[model.spring_ij[:, 1]] - xs[model.spring_ij[:, 0]]
    u = d / jnp.maximum(tf.safe_norm(d), 1e-12)[:, None]
    gamma = model.damping_time * model.spring_k() / dt
    springs = _spring_hessians(model, xa) + gamma[:, None, None] * u[:, :, None] * u[:, None, :]
    prisms = _prism_hessians(model, xa) + (model.damping_time / dt) * _shear_hessians(
        model, xs[model.prism_nodes].reshape(-1, 18), curvature=False)
    mass = (1.0 / dt + model.mass_damping) / dt * model.node_mass
    nodes = (node_hessians(model, x, controls, bone, normal)
             + mass[:, None, None] * jnp.eye(3, dtype=x.dtype))
    return assemble(model.hessian, springs, prisms, nodes)
