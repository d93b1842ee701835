"""Tissue energies and forces (jax, traced). Forces are −∇energy except damping, written directly;
the explicit step's fused kernels (:func:`spring_forces`, :func:`prism_forces`) spell out both.

All functions take node positions ``x (nnode, 3)`` of every node — free nodes first, then bone —
and topology/parameter arrays, and are safe at zero spring length (double-``where`` norms).
"""

from __future__ import annotations

import functools
import operator
from typing import NamedTuple

import jax
import jax.numpy as jnp

from facejax.tissue.lattice import PRISM_TETS


def safe_norm(d: jax.Array, axis: int = -1, eps: float = 1e-12) -> jax.Array:
    """‖d‖ with a finite gradient at d = 0 (the double-``where`` trick of jax-md's safe_mask)."""
    sq = jnp.sum(d * d, axis=axis)
    ok = sq > eps * eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def softplus(x: jax.Array, width: float) -> jax.Array:
    """A smooth max(x, 0) with transition ``width``: width · log(1 + exp(x / width))."""
    return width * jax.nn.softplus(x / width)


def biphasic_energy_density(strain, threshold, ratio, width):
    """Energy per (k L²) of a biphasic spring: ½ s² + ½ (ratio − 1) softplus(s − s_t)².

    The stiffness is k below the threshold strain and ``ratio · k`` beyond it in tension, with a
    smooth transition: the idealised J-shaped curve of skin (Lee, Terzopoulos & Waters 1995).
    """
    over = softplus(strain - threshold, width)
    return 0.5 * strain**2 + 0.5 * (ratio - 1.0) * over**2


def biphasic_tension(strain, threshold, ratio, width):
    """dψ/ds of :func:`biphasic_energy_density`: the tension per (k L) of a biphasic spring."""
    over = softplus(strain - threshold, width)
    return strain + (ratio - 1.0) * over * jax.nn.sigmoid((strain - threshold) / width)


def spring_energy(x, spring_ij, spring_rest, spring_k, threshold, ratio, width):
    """Σ k L² ψ(e / L) over springs; ``x (nnode, 3)``, ``spring_k (nspring,)`` N/m. Joules."""
    d = x[spring_ij[:, 1]] - x[spring_ij[:, 0]]
    strain = safe_norm(d) / spring_rest - 1.0
    psi = biphasic_energy_density(strain, threshold, ratio, width)
    return jnp.sum(spring_k * spring_rest**2 * psi)


def spring_damping_force(x, v, spring_ij, spring_gamma, nnode):
    """Viscous force γ ė along each spring (Kelvin–Voigt), scattered onto nodes. (nnode, 3) N."""
    i, j = spring_ij[:, 0], spring_ij[:, 1]
    d = x[j] - x[i]
    length = safe_norm(d)
    u = d / jnp.where(length > 0, length, 1.0)[:, None]
    rate = jnp.sum((v[j] - v[i]) * u, axis=1)  # ė, m/s
    f = (spring_gamma * rate)[:, None] * u  # pulls i toward j when the spring lengthens
    return (jax.ops.segment_sum(f, i, nnode) - jax.ops.segment_sum(f, j, nnode))


def prism_corners(x, prism_nodes):
    """The six node positions of each prism: a tuple of six (nprism, 3) arrays.

    Static unrolled gathers (a gather over the small corner axis is far slower on XLA:CPU);
    every prism term takes the same tuple, so one energy gathers, and scatters, once.
    """
    return tuple(x[prism_nodes[:, k]] for k in range(6))


def prism_volume(corners, prism_sign):
    """(nprism,) current volumes of prisms split into the tetrahedra of lattice.PRISM_TETS, m³
    (``prism_sign`` (nprism,): each node order's orientation, see ``Lattice.prism_sign``)."""
    p = corners
    total = 0.0
    for a, b, c, d in PRISM_TETS.tolist():
        e1, e2, e3 = p[b] - p[a], p[c] - p[a], p[d] - p[a]
        total = total + jnp.sum(e1 * jnp.cross(e2, e3), axis=-1)
    return -prism_sign * total / 6.0


def volume_energy(corners, prism_sign, prism_rest_volume, prism_kappa):
    """Volume preservation: Σ ½ κ V₀ (V / V₀ − 1)² over prisms (Lee et al. 1995). Joules."""
    ratio = prism_volume(corners, prism_sign) / prism_rest_volume - 1.0
    return jnp.sum(0.5 * prism_kappa * prism_rest_volume * ratio**2)


def stretched_frame(corners, shear_weights):
    """(F t₁, F t₂, F n), each (nprism, 3): each prism's rest frame carried by its deformation
    gradient (``shear_weights (nprism, 3, 6)`` 1/m, see ``Lattice.prism_shear_weights``)."""
    return tuple(sum(corners[b] * shear_weights[:, k, b, None] for b in range(6))
                 for k in range(3))


def transverse_shear(f):
    """(γ₁, γ₂), each (nprism,): engineering shear strains γ_a = (F t_a)·(F n) of the stretched
    frame ``f``, zero at rest and unchanged by rotations."""
    return jnp.sum(f[0] * f[2], -1), jnp.sum(f[1] * f[2], -1)


def transverse_shear_increment(f, df):
    """(δγ₁, δγ₂): the change of γ to first order in a change ``df`` of the stretched frame."""
    return tuple(jnp.sum(df[a] * f[2] + f[a] * df[2], -1) for a in range(2))


def shear_quadratic(g, shear_stiffness):
    """(nprism,) γᵀ G γ for ``g = (γ₁, γ₂)`` and ``shear_stiffness (nprism, 2, 2)``."""
    return (shear_stiffness[:, 0, 0] * g[0] ** 2 + 2.0 * shear_stiffness[:, 0, 1] * g[0] * g[1]
            + shear_stiffness[:, 1, 1] * g[1] ** 2)


def shear_energy(corners, shear_weights, rest_volume, shear_stiffness):
    """Σ ½ V₀ γᵀ G γ over prisms: the transverse shear the springs under-represent, with
    ``shear_stiffness (nprism, 2, 2)`` Pa. J."""
    g = transverse_shear(stretched_frame(corners, shear_weights))
    return 0.5 * jnp.sum(rest_volume * shear_quadratic(g, shear_stiffness))


def shear_damping_force(corners, velocities, prism_nodes, shear_weights, rest_volume,
                        shear_stiffness, damping_time, nnode):
    """(nnode, 3) N: Kelvin–Voigt viscosity of the transverse-shear term, the stress
    σ = τ G γ̇ (γ̇ is zero for rigid motion) on the nodes as −V₀ σ · ∂γ/∂x; ``corners`` and
    ``velocities`` from :func:`prism_corners` of positions and velocities."""
    f = stretched_frame(corners, shear_weights)
    rate = transverse_shear_increment(f, stretched_frame(velocities, shear_weights))
    g = shear_stiffness
    s0 = damping_time * rest_volume * (g[:, 0, 0] * rate[0] + g[:, 0, 1] * rate[1])
    s1 = damping_time * rest_volume * (g[:, 1, 0] * rate[0] + g[:, 1, 1] * rate[1])
    # ∂γ_a/∂x_b = w_ab F n + w_nb F t_a
    on_t = s0[:, None] * f[0] + s1[:, None] * f[1]
    w = shear_weights
    nodal = [-((s0 * w[:, 0, b] + s1 * w[:, 1, b])[:, None] * f[2] + w[:, 2, b, None] * on_t)
             for b in range(6)]
    return jax.ops.segment_sum(jnp.concatenate(nodal), prism_nodes.T.reshape(-1), nnode)


def skull_contact_gap(x_free, bone_point, bone_normal, node_vertex):
    """(nfree,) signed height of each free node above the bone plane of its column, m."""
    return jnp.sum((x_free - bone_point[node_vertex]) * bone_normal[node_vertex], axis=1)


def skull_contact_energy(x_free, bone_point, bone_normal, node_vertex, contact_k, margin):
    """Penalty ½ k softplus(margin − gap)² that keeps tissue out of the bone. Joules.

    The smooth penalty gives the implicit solver a well-defined Hessian; the exact
    non-penetration is enforced after each step by :func:`project_out_of_skull`.
    """
    gap = skull_contact_gap(x_free, bone_point, bone_normal, node_vertex)
    depth = softplus(margin - gap, 0.25 * margin)
    return jnp.sum(0.5 * contact_k * depth**2)


def project_out_of_skull(x_free, v_free, bone_point, bone_normal, node_vertex):
    """Move nodes that crossed the bone back onto it and cancel their inward velocity.

    Terzopoulos & Waters' non-interpenetration constraint, applied as a projection stage.
    """
    n = bone_normal[node_vertex]
    gap = skull_contact_gap(x_free, bone_point, bone_normal, node_vertex)
    inside = gap < 0
    x_free = x_free - jnp.where(inside, gap, 0.0)[:, None] * n
    vn = jnp.sum(v_free * n, axis=1)
    v_free = v_free - jnp.where(inside & (vn < 0), vn, 0.0)[:, None] * n
    return x_free, v_free


# ----------------------------------------------------------------------------- fused forces
#
# The explicit step needs every tissue force at every step: elastic (−∇ of the energies above)
# and viscous. Autodiff of the energies plus separate viscous forces gathers each element's
# nodes and scatters onto them twice. The two functions below compute both in one pass per
# element kind, with the gradients written out; tests/test_tissue.py checks them against
# autodiff of the energies and against the viscous forces above.


def spring_forces(x, v, spring_ij, spring_rest, spring_k, spring_gamma, threshold, ratio,
                  width, nnode):
    """(nnode, 3) N: −∇ :func:`spring_energy` plus :func:`spring_damping_force`, in one pass."""
    i, j = spring_ij[:, 0], spring_ij[:, 1]
    d = x[j] - x[i]
    length = safe_norm(d)
    u = d / jnp.where(length > 0, length, 1.0)[:, None]
    strain = length / spring_rest - 1.0
    tension = (spring_k * spring_rest * biphasic_tension(strain, threshold, ratio, width)
               + spring_gamma * jnp.sum((v[j] - v[i]) * u, axis=1))
    f = tension[:, None] * u  # on i, toward j when the spring is stretched or lengthening
    return jax.ops.segment_sum(jnp.concatenate([f, -f]), jnp.concatenate([i, j]), nnode)


def prism_forces(x, v, prism_nodes, prism_sign, rest_volume, kappa, shear_weights,
                 shear_stiffness, damping_time, nnode):
    """(nnode, 3) N: −∇ (:func:`volume_energy` + :func:`shear_energy`) plus
    :func:`shear_damping_force`, in one pass, for node positions and velocities ``x``, ``v``
    (nnode, 3).

    Written on the x, y, z components as separate (nprism,) arrays (:class:`_Vec`): XLA:CPU
    then fuses the whole kernel into a few flat, vectorised loops, where (nprism, 3) arrays
    with their cross products and row sums cost 1.6× more (5.0 against 3.1 ms per call,
    measured on level 1, 2-core CPU).
    """
    xv = jnp.concatenate([x, v], axis=1)  # one gather per corner for positions and velocities
    rows = [xv[prism_nodes[:, k]] for k in range(6)]
    p = [_Vec(r[:, 0], r[:, 1], r[:, 2]) for r in rows]
    dp = [_Vec(r[:, 3], r[:, 4], r[:, 5]) for r in rows]
    dvol = [_Vec(0.0, 0.0, 0.0)] * 6  # ∂(6 Σ tet volumes)/∂ corner
    total = 0.0
    for a, b, c, d in PRISM_TETS.tolist():
        e1, e2, e3 = p[b] - p[a], p[c] - p[a], p[d] - p[a]
        gb, gc, gd = e2.cross(e3), e3.cross(e1), e1.cross(e2)
        total = total + e1.dot(gb)
        dvol[b], dvol[c], dvol[d] = dvol[b] + gb, dvol[c] + gc, dvol[d] + gd
        dvol[a] = dvol[a] - gb - gc - gd
    volume = -prism_sign * total / 6.0
    # −∂E/∂V · ∂V/∂x with ∂V/∂x = −sign · dvol / 6
    pressure = kappa * (volume / rest_volume - 1.0) * prism_sign / 6.0
    w = [[shear_weights[:, k, b] for b in range(6)] for k in range(3)]
    f = [_Vec.sum(p[b] * w[k][b] for b in range(6)) for k in range(3)]  # F t₁, F t₂, F n
    df = [_Vec.sum(dp[b] * w[k][b] for b in range(6)) for k in range(3)]
    G = shear_stiffness
    # γ + τ γ̇ with γ_a = (F t_a)·(F n)
    e0 = f[0].dot(f[2]) + damping_time * (df[0].dot(f[2]) + f[0].dot(df[2]))
    e1_ = f[1].dot(f[2]) + damping_time * (df[1].dot(f[2]) + f[1].dot(df[2]))
    s0 = rest_volume * (G[:, 0, 0] * e0 + G[:, 0, 1] * e1_)  # V₀ G (γ + τ γ̇)
    s1 = rest_volume * (G[:, 1, 0] * e0 + G[:, 1, 1] * e1_)
    # ∂γ_a/∂x_b = w_ab F n + w_nb F t_a
    on_t = f[0] * s0 + f[1] * s1
    nodal = [(dvol[b] * pressure - f[2] * (s0 * w[0][b] + s1 * w[1][b]) - on_t * w[2][b]).stack()
             for b in range(6)]
    return jax.ops.segment_sum(jnp.concatenate(nodal), prism_nodes.T.reshape(-1), nnode)


class _Vec(NamedTuple):
    """A 3-vector field as its three component arrays (any matching shapes)."""

    x: jax.Array
    y: jax.Array
    z: jax.Array

    def __add__(self, o):
        return _Vec(self.x + o.x, self.y + o.y, self.z + o.z)

    def __sub__(self, o):
        return _Vec(self.x - o.x, self.y - o.y, self.z - o.z)

    def __mul__(self, s):
        return _Vec(self.x * s, self.y * s, self.z * s)

    def dot(self, o):
        return self.x * o.x + self.y * o.y + self.z * o.z

    def cross(self, o):
        return _Vec(self.y * o.z - self.z * o.y, self.z * o.x - self.x * o.z,
                    self.x * o.y - self.y * o.x)

    def stack(self) -> jax.Array:
        return jnp.stack([self.x, self.y, self.z], axis=-1)

    @staticmethod
    def sum(vecs):
        return functools.reduce(operator.add, vecs)
