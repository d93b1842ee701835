"""The face model: a pytree of topology and parameters, its state and controls, and its forces.

``FaceModel`` holds integer topology (spring endpoints, prism nodes) and every physical
parameter as float arrays, so gradients can be taken with respect to any float leaf.
Forces are assembled from stages, each a pure function of (model, positions, velocities,
controls): tissue elasticity and volume preservation, skull contact, gravity, external loads,
damping, and the facial muscles (:mod:`facejax.muscles.facial`). The jaw and the eyelids
move bone nodes kinematically (:func:`bone_pose`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.face.eyes import eyelid_shift
from facejax.mesh.facemesh import FaceMesh
from facejax.muscles import hill
from facejax.muscles.facial import FacialMuscles, build_muscles, muscle_energy, no_muscles
from facejax.tissue import forces as tf
from facejax.tissue.lattice import (
    Lattice,
    TissueParams,
    build_lattice,
    vertex_coloring,
)
from facejax.tissue.sparse import HessianPattern, hessian_pattern

LID_STIFFNESS_RATIO = 10.0  # closing-lid pull relative to a node's spring stiffness


class FaceModel(eqx.Module):
    """Static topology + differentiable parameters of the face's tissue lattice (SI units).

    Free nodes: ``nfree = NLAYER * nvert``, outermost (skin) first; node ``l * nvert + v`` lies
    in node surface ``l`` under surface vertex ``v``. Bone nodes follow the free ones.
    """

    nvert: int = eqx.field(static=True)
    nfree: int = eqx.field(static=True)
    # topology (integer arrays)
    spring_ij: jax.Array  # (nspring, 2)
    prism_nodes: jax.Array  # (nprism, 6)
    prism_sign: jax.Array  # (nprism,) ±1, the orientation of each prism's node order
    prism_layer: jax.Array  # (nprism,)
    node_vertex: jax.Array  # (nfree,) column (surface vertex) of each free node
    # parameters (float arrays)
    spring_rest: jax.Array  # (nspring,) m
    spring_k_unit: jax.Array  # (nspring, NLAYER) N/m per Pa of each layer's modulus
    layer_modulus: jax.Array  # (NLAYER,) Pa
    biphasic_strain: jax.Array  # () threshold strain
    biphasic_ratio: jax.Array  # () stiffening ratio
    biphasic_width: jax.Array  # () transition width (strain)
    damping_time: jax.Array  # () s; spring damping γ = damping_time · k
    mass_damping: jax.Array  # () 1/s; node drag −mass_damping · m · v
    prism_rest_volume: jax.Array  # (nprism,) m³
    prism_shear_weights: jax.Array  # (nprism, 3, 6) 1/m; F t₁, F t₂, F n from the six nodes
    prism_shear_unit: jax.Array  # (nprism, 2, 2) transverse-shear stiffness per unit modulus
    volume_modulus_ratio: jax.Array  # () κ / layer modulus
    node_mass: jax.Array  # (nfree,) kg
    rest: jax.Array  # (nfree, 3) m, rest positions of the free nodes
    bone_rest: jax.Array  # (nvert, 3) m, bone surface at jaw closed
    bone_normal_rest: jax.Array  # (nvert, 3)
    mandible: jax.Array  # (nvert,) weight of each bone point on the mandible
    hinge: jax.Array  # (2, 3) m, hinge-axis ends (left, right)
    contact_k: jax.Array  # (nfree,) N/m skull-contact penalty stiffness
    contact_margin: jax.Array  # (nfree,) m, height above bone where the penalty starts
    gravity: jax.Array  # (3,) m/s²
    muscles: FacialMuscles
    lid_shift: jax.Array  # (2, nvert, 3) m, bone-node shift of each eye's lids when closed
    lid_k: jax.Array  # (2, nfree) N/m, pull of each eye's closing lid on its tissue nodes
    tau_activation: jax.Array  # (2,) s, activation / deactivation time constants
    # preconditioner data: rest Hessian blocks of each tissue column (not a physical parameter)
    column_stiffness: jax.Array  # (nvert, 3 * nlayer, 3 * nlayer) N/m
    # the sparsity pattern of the assembled Hessian (facejax.face.stiffness.potential_hessian)
    hessian: HessianPattern | None = None

    @property
    def nlayer(self) -> int:
        return self.nfree // self.nvert

    @property
    def nnode(self) -> int:
        return self.nfree + self.nvert

    def spring_k(self) -> jax.Array:
        """(nspring,) small-strain stiffness, N/m, from the layer moduli."""
        return self.spring_k_unit @ self.layer_modulus

    def shear_stiffness(self) -> jax.Array:
        """(nprism, 2, 2) Pa: the transverse-shear stiffness each prism adds to its springs'
        (see :mod:`facejax.tissue.lattice`), from the layer moduli."""
        return self.layer_modulus[self.prism_layer][:, None, None] * self.prism_shear_unit


class Controls(eqx.Module):
    """Inputs that drive the face over time (arguments, not state).

    external: (nfree, 3) N, external force on each free node.
    jaw: () rad, mandible rotation about the hinge axis (``jaw_open``, positive opens).
    activation: (nmuscle,) muscle excitations in [0, 1], in ``MUSCLE_NAMES`` order (activations
      at equilibrium; the rollout filters them through activation dynamics).
    eyelid: (2,) ``eyelid_close_l``, ``eyelid_close_r`` in [0, 1] (0 open, 1 closed).
    gaze: (2,) rad, ``gaze_yaw`` and ``gaze_pitch`` (they move only the rendered eyes).
    """

    external: jax.Array
    jaw: jax.Array
    activation: jax.Array
    eyelid: jax.Array
    gaze: jax.Array

    @staticmethod
    def zeros(model: FaceModel, dtype=None) -> Controls:
        dtype = dtype or model.rest.dtype
        return Controls(external=jnp.zeros((model.nfree, 3), dtype), jaw=jnp.zeros((), dtype),
                        activation=jnp.zeros((model.muscles.nmuscle,), dtype),
                        eyelid=jnp.zeros((2,), dtype), gaze=jnp.zeros((2,), dtype))

    def replace(self, **changes) -> Controls:
        """A copy with some fields replaced (values are converted to this dtype)."""
        fields = {k: getattr(self, k) for k in ("external", "jaw", "activation", "eyelid", "gaze")}
        for k, v in changes.items():
            fields[k] = jnp.asarray(v, self.jaw.dtype)
        return Controls(**fields)


class FaceState(eqx.Module):
    """x, v: (nfree, 3) positions (m) and velocities (m/s) of the free nodes; t: () time, s;
    a: (nmuscle,) muscle activations in [0, 1]; pose: (3,) the kinematic controls the bones
    are at (jaw rad, eyelid l, eyelid r), so a step can carry the tissue with the bone."""

    x: jax.Array
    v: jax.Array
    t: jax.Array
    a: jax.Array
    pose: jax.Array

    @staticmethod
    def rest(model: FaceModel) -> FaceState:
        dtype = model.rest.dtype
        return FaceState(x=model.rest, v=jnp.zeros_like(model.rest), t=jnp.zeros((), dtype),
                         a=jnp.zeros((model.muscles.nmuscle,), dtype), pose=jnp.zeros(3, dtype))

    def replace(self, **changes) -> FaceState:
        fields = {k: getattr(self, k) for k in ("x", "v", "t", "a", "pose")}
        fields.update(changes)
        return FaceState(**fields)


def build_face_model(face: FaceMesh, params: TissueParams = TissueParams(),
                     lattice: Lattice | None = None, dtype=np.float32,
                     with_muscles: bool = True, fmax_scale: float = 1.0,
                     tau_activation: tuple[float, float] = (0.015, 0.05)) -> FaceModel:
    """Assemble a :class:`FaceModel` from a face surface (host side, numpy → jax arrays).

    Builds the lattice (unless given), inserts the 35 muscles (maximal forces scaled by
    ``fmax_scale``; none with ``with_muscles=False``, for tissue-only models) and the
    eyelids. ``tau_activation``: activation and deactivation time constants, s (SCIENCE.md §4:
    10–15 ms and 40–60 ms).
    """
    lat = lattice if lattice is not None else build_lattice(face, params)
    nv, nfree = lat.nvert, lat.nfree
    modulus = np.asarray(params.layer_modulus, np.float64)
    k = lat.spring_k_unit @ modulus
    node_k = np.zeros(nfree + nv)
    np.add.at(node_k, lat.spring_ij.ravel(), np.repeat(k, 2))
    margin = 0.15 * lat.node_depth
    lid = eyelid_shift(face)
    mag = np.linalg.norm(lid, axis=2)
    lid_w = mag / np.maximum(mag.max(axis=1, keepdims=True), 1e-30)  # (2, nvert) in [0, 1]
    lid_k = LID_STIFFNESS_RATIO * node_k[None, :nfree] * np.tile(lid_w, (1, nfree // nv))

    def f(a):
        return jnp.asarray(np.asarray(a, np.float64), dtype)

    def i(a):
        return jnp.asarray(a, jnp.int32)

    model = FaceModel(
        nvert=nv, nfree=nfree, spring_ij=i(lat.spring_ij), prism_nodes=i(lat.prism_nodes),
        prism_layer=i(lat.prism_layer), node_vertex=i(lat.node_vertex),
        spring_rest=f(lat.spring_rest), spring_k_unit=f(lat.spring_k_unit),
        layer_modulus=f(modulus),
        biphasic_strain=f(params.biphasic_strain), biphasic_ratio=f(params.biphasic_ratio),
        biphasic_width=f(params.biphasic_width), damping_time=f(params.damping_time),
        mass_damping=f(params.mass_damping),
        prism_sign=i(lat.prism_sign), prism_rest_volume=f(lat.prism_volume),
        prism_shear_weights=f(lat.prism_shear_weights), prism_shear_unit=f(lat.prism_shear_unit),
        volume_modulus_ratio=f(params.volume_modulus_ratio),
        node_mass=f(lat.node_mass), rest=f(lat.rest[:nfree]), bone_rest=f(lat.rest[nfree:]),
        bone_normal_rest=f(lat.bone_normal), mandible=f(face.mandible), hinge=f(face.hinge),
        contact_k=f(params.contact_stiffness_ratio * node_k[:nfree]), contact_margin=f(margin),
        gravity=f(params.gravity), column_stiffness=jnp.zeros((nv, 0, 0), dtype),
        muscles=(build_muscles(face, lat.rest[:nfree], nfree // nv, dtype, fmax_scale)
                 if with_muscles else no_muscles(dtype)),
        lid_shift=f(lid), lid_k=f(lid_k), tau_activation=f(tau_activation),
        hessian=hessian_pattern(lat.spring_ij, lat.prism_nodes, nfree),
    )
    blocks = column_hessian_blocks(model, vertex_coloring(face.faces, nv))
    return eqx.tree_at(lambda m: m.column_stiffness, model, blocks)


def column_hessian_blocks(model: FaceModel, color: np.ndarray) -> jax.Array:
    """(nvert, 3L, 3L) diagonal blocks of the rest Hessian of Π, one block per tissue column.

    Exact, from one Hessian–vector product per (colour, coordinate) probe: columns of one colour
    share no spring or prism, so a probe touching all of them at once does not mix them.
    The implicit solvers use these blocks as a block-Jacobi preconditioner: the stiff
    through-thickness couplings of thin layers live inside a column.
    """
    return _column_blocks(model, jnp.asarray(color), int(color.max()) + 1)


@eqx.filter_jit
def _column_blocks(model: FaceModel, color: jax.Array, ncolor: int) -> jax.Array:
    nl, nv = model.nlayer, model.nvert
    nb = 3 * nl
    controls = Controls.zeros(model)
    grad = jax.grad(potential_energy, argnums=1)

    def probe(cd):
        c, d = cd // nb, cd % nb
        mask = (color == c).astype(model.rest.dtype)
        p = jnp.zeros((nl, nv, 3), model.rest.dtype).at[d // 3, :, d % 3].set(mask)
        hp = jax.jvp(lambda x: grad(model, x, controls), (model.rest,), (p.reshape(-1, 3),))[1]
        return hp.reshape(nl, nv, 3).transpose(1, 0, 2).reshape(nv, nb) * mask[:, None]

    cols = jax.lax.map(probe, jnp.arange(ncolor * nb))  # (ncolor * nb, nv, nb)
    blocks = cols.reshape(ncolor, nb, nv, nb).sum(0)  # (d, v, row)
    return jnp.transpose(blocks, (1, 2, 0))


# ----------------------------------------------------------------------------- stages


def rotate_about_axis(p, origin, axis, angle):
    """Rodrigues rotation of points ``p (..., 3)`` about a unit ``axis`` through ``origin``."""
    r = p - origin
    c, s = jnp.cos(angle)[..., None], jnp.sin(angle)[..., None]
    along = jnp.sum(r * axis, axis=-1, keepdims=True) * axis
    return origin + r * c + jnp.cross(axis, r) * s + along * (1.0 - c)


def _hinge(model: FaceModel):
    left, right = model.hinge[0], model.hinge[1]
    return 0.5 * (left + right), (left - right) / tf.safe_norm(left - right)


def bone_pose(model: FaceModel, controls: Controls) -> tuple[jax.Array, jax.Array]:
    """Bone points and normals (nvert, 3): lids shifted by the eyelid controls, then the mandible
    rotated by ``controls.jaw`` radians about the hinge axis."""
    origin, axis = _hinge(model)
    angle = controls.jaw * model.mandible
    rest = model.bone_rest + jnp.einsum("e,evk->vk", controls.eyelid, model.lid_shift)
    points = rotate_about_axis(rest, origin, axis, angle)
    normals = rotate_about_axis(model.bone_normal_rest, jnp.zeros(3, points.dtype), axis, angle)
    return points, normals


def _carry(model: FaceModel, x: jax.Array, dpose: jax.Array) -> jax.Array:
    """Free nodes moved rigidly with their column's bone by a change ``dpose`` of the kinematic
    controls (jaw rad, eyelid l, eyelid r)."""
    nl = model.nlayer
    origin, axis = _hinge(model)
    shift = jnp.einsum("e,evk->vk", dpose[1:], model.lid_shift)
    return rotate_about_axis(x + jnp.tile(shift, (nl, 1)), origin, axis,
                             dpose[0] * jnp.tile(model.mandible, nl))


def kinematic_pose(controls: Controls) -> jax.Array:
    """(3,) the bone-moving controls: jaw, eyelid l, eyelid r."""
    return jnp.concatenate([controls.jaw[None], controls.eyelid])


def kinematic_guess(model: FaceModel, controls: Controls, x: jax.Array | None = None) -> jax.Array:
    """(nfree, 3) m: free nodes ``x`` (jaw closed, lids open; default the rest lattice) carried
    rigidly with their column's bone by the jaw and eyelid controls: a starting point from
    which the equilibrium solve converges in a few Newton steps even for a wide-open jaw."""
    return _carry(model, model.rest if x is None else x, kinematic_pose(controls))


def carry_with_bone(model: FaceModel, state: FaceState, controls: Controls) -> jax.Array:
    """(nfree, 3) m: the state's nodes moved rigidly with their bone from the state's pose to
    the controls' (a Newton starting point for a step that moves the jaw or lids)."""
    return _carry(model, state.x, kinematic_pose(controls) - state.pose)


def muscle_anchors(model: FaceModel, jaw: jax.Array) -> jax.Array:
    """(ne, 3) m: muscle fibre anchors, those on the mandible rotated with the jaw."""
    origin, axis = _hinge(model)
    m = model.muscles
    return rotate_about_axis(m.anchor, origin, axis, jaw * m.anchor_jaw)


def all_nodes(model: FaceModel, x: jax.Array, bone: jax.Array) -> jax.Array:
    """(nnode, 3) free nodes followed by bone nodes, the index space of springs and prisms."""
    return jnp.concatenate([x, bone], axis=0)


def tissue_energy(model: FaceModel, x: jax.Array, bone: jax.Array) -> jax.Array:
    """Elastic energy of the lattice (springs, transverse shear, volume preservation), J."""
    xa = all_nodes(model, x, bone)
    e_spring = tf.spring_energy(xa, model.spring_ij, model.spring_rest, model.spring_k(),
                                model.biphasic_strain, model.biphasic_ratio, model.biphasic_width)
    kappa = model.volume_modulus_ratio * model.layer_modulus[model.prism_layer]
    corners = tf.prism_corners(xa, model.prism_nodes)
    e_volume = tf.volume_energy(corners, model.prism_sign, model.prism_rest_volume, kappa)
    e_shear = tf.shear_energy(corners, model.prism_shear_weights, model.prism_rest_volume,
                              model.shear_stiffness())
    return e_spring + e_volume + e_shear


def potential_energy(model: FaceModel, x: jax.Array, controls: Controls) -> jax.Array:
    """Total potential Π(x): tissue + muscles + skull contact + gravity + external load, J.

    Every conservative stage adds its energy here; −∇Π is the conservative force.
    """
    bone, normal = bone_pose(model, controls)
    return tissue_energy(model, x, bone) + body_energy(model, x, controls, bone, normal)


def body_energy(model: FaceModel, x: jax.Array, controls: Controls, bone: jax.Array,
                normal: jax.Array) -> jax.Array:
    """Π without the tissue's elastic energy: muscles, lids, skull contact (against ``bone``,
    ``normal`` of :func:`bone_pose`), gravity and the external load, J."""
    e = muscle_energy(model.muscles, x, muscle_anchors(model, controls.jaw), controls.activation)
    e = e + eyelid_energy(model, x, controls.eyelid)
    e = e + tf.skull_contact_energy(x, bone, normal, model.node_vertex, model.contact_k,
                                    model.contact_margin)
    e = e - jnp.sum(model.node_mass[:, None] * model.gravity * x)
    return e - jnp.sum(controls.external * x)


def eyelid_energy(model: FaceModel, x: jax.Array, eyelid: jax.Array) -> jax.Array:
    """The closing lids, J: the tarsal plate carries the lid's tissue over the globe.

    Each eye ``e`` closed by ``c = eyelid[e]`` pulls its lid nodes toward ``rest + c · shift``
    with stiffness ``c · lid_k`` (zero when open; see :mod:`facejax.face.eyes`).
    """
    nl, nv = model.nlayer, model.nvert
    xr = x.reshape(nl, nv, 3)
    rest = model.rest.reshape(nl, nv, 3)
    target = rest[None] + eyelid[:, None, None, None] * model.lid_shift[:, None]  # (2, L, nv, 3)
    k = model.lid_k.reshape(2, nl, nv)
    return 0.5 * jnp.sum(eyelid[:, None, None] * k * jnp.sum((xr[None] - target) ** 2, -1))


def conservative_force(model: FaceModel, x: jax.Array, controls: Controls) -> jax.Array:
    """(nfree, 3) N: −∇Π."""
    return -jax.grad(potential_energy, argnums=1)(model, x, controls)


def damping_force(model: FaceModel, x: jax.Array, v: jax.Array, controls: Controls) -> jax.Array:
    """(nfree, 3) N: Kelvin–Voigt damping of the springs and of the prisms' transverse shear
    (the stiffness-proportional half of Rayleigh damping) plus mass-proportional drag."""
    bone, _ = bone_pose(model, controls)
    xa = all_nodes(model, x, bone)
    va = jnp.concatenate([v, jnp.zeros_like(bone)], axis=0)
    gamma = model.damping_time * model.spring_k()
    f = tf.spring_damping_force(xa, va, model.spring_ij, gamma, model.nnode)
    f = f + tf.shear_damping_force(tf.prism_corners(xa, model.prism_nodes),
                                   tf.prism_corners(va, model.prism_nodes), model.prism_nodes,
                                   model.prism_shear_weights, model.prism_rest_volume,
                                   model.shear_stiffness(), model.damping_time, model.nnode)
    return f[: model.nfree] - model.mass_damping * model.node_mass[:, None] * v


def total_force(model: FaceModel, state: FaceState, controls: Controls) -> jax.Array:
    """(nfree, 3) N: the sum of all force stages acting on the free nodes — the conservative
    force −∇Π plus :func:`damping_force` — with the tissue's elastic and viscous parts computed
    together in one pass per element kind (:func:`facejax.tissue.forces.spring_forces`,
    :func:`~facejax.tissue.forces.prism_forces`): the explicit step's hot path."""
    bone, normal = bone_pose(model, controls)
    xa = all_nodes(model, state.x, bone)
    va = jnp.concatenate([state.v, jnp.zeros_like(bone)], axis=0)
    k = model.spring_k()
    f = tf.spring_forces(xa, va, model.spring_ij, model.spring_rest, k,
                         model.damping_time * k, model.biphasic_strain,
                         model.biphasic_ratio, model.biphasic_width, model.nnode)
    kappa = model.volume_modulus_ratio * model.layer_modulus[model.prism_layer]
    f = f + tf.prism_forces(xa, va, model.prism_nodes, model.prism_sign,
                            model.prism_rest_volume, kappa, model.prism_shear_weights,
                            model.shear_stiffness(), model.damping_time, model.nnode)
    body = -jax.grad(body_energy, argnums=1)(model, state.x, controls, bone, normal)
    return f[: model.nfree] + body - model.mass_damping * model.node_mass[:, None] * state.v


def kinetic_energy(model: FaceModel, state: FaceState) -> jax.Array:
    return 0.5 * jnp.sum(model.node_mass[:, None] * state.v**2)


def enforce_skull(model: FaceModel, state: FaceState, controls: Controls) -> FaceState:
    """Constraint stage: no tissue node ends a step inside the bone."""
    bone, normal = bone_pose(model, controls)
    x, v = tf.project_out_of_skull(state.x, state.v, bone, normal, model.node_vertex)
    return state.replace(x=x, v=v, pose=kinematic_pose(controls))


def advance_activation(model: FaceModel, state: FaceState, controls: Controls,
                       dt: float) -> tuple[FaceState, Controls]:
    """Activation-dynamics stage: ``a`` relaxes toward the excitation over ``dt`` seconds.

    ``ȧ = (u − a)/τ(u, a)`` with the smooth activation/deactivation blend of
    :func:`facejax.muscles.hill.activation_rate`, integrated exponentially at the start-of-step
    time constant (unconditionally stable at frame-rate steps). Returns the new state and the
    controls with ``activation`` replaced by the state's activation (what the forces see).
    """
    u, a = jnp.clip(controls.activation, 0.0, 1.0), state.a
    tau = hill.activation_time_constant(u, a, model.tau_activation[0], model.tau_activation[1])
    du = u - a
    a_new = u - du * jnp.exp(-dt / tau)
    state = state.replace(a=a_new)
    return state, controls.replace(activation=a_new)


def skin_positions(model: FaceModel, x: jax.Array) -> jax.Array:
    """(nvert, 3) the epidermal surface (node surface 0) from free-node positions."""
    return x[: model.nvert]

