"""Host-side build of the multilayer prism lattice under a facial surface (numpy, never traced).

After Lee, Terzopoulos & Waters (SIGGRAPH 1995): each surface triangle is extruded inward along
the bone normals (smoothed over a fixed physical width, so every level extrudes the same way) into a
stack of triangular prisms. Node surfaces, outermost first:

  0 epidermis (the surface vertices) · 1 dermis / fat boundary · 2 fascia (muscle layer) · 3 bone

The three gaps between them are the dermis, the subcutaneous fat and the muscle layer. Springs run
along the prism edges within each node surface, along the vertical edges and along both diagonals
of every quadrilateral side face. Spring constants are fitted per prism so that the prism's
small-strain stiffness matches a linear-elastic block of the layer's modulus (a non-negative
least-squares fit in the spirit of Lloyd, Székely & Harders, IEEE TVCG 2007).

Fifteen springs cannot give a flat or a tall prism its shear stiffness across the layers: the side
diagonals of a flat prism lie almost in the surface, those of a tall one almost along the column,
and either way they load the transverse shear (surface against bone) only weakly. The fit leaves
~0.6 of that stiffness at Loop level 0 (flat prisms) and again at level 2 (tall ones), ~0.85 at
level 1, so the gravity sag changed by 30–50 % from level to level. Each prism therefore also
carries a transverse-shear term: the shear strains γ_a = (F t_a)·(F n) between its surface
directions t_a and its column direction n, with the stiffness the fitted springs miss. It is
rotation invariant and convex in simple shear, and it leaves the springs' in-surface and normal
stiffness (within ~10 % of the target) alone. With it, the sag of a layered slab under gravity
matches the analytic simple-shear solution at every resolution (``tests/test_tissue.py``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import nnls

from facejax.errors import FacejaxError
from facejax.mesh.facemesh import FaceMesh

NLAYER = 3  # free node surfaces (epidermis, dermis/fat, fascia); the bone surface is the 4th
LAYER_NAMES = ("dermis", "fat", "muscle")

_MAX_THINNING = 40

# Prism-local node order: top triangle (0, 1, 2), bottom triangle (3, 4, 5) below it, each in
# ascending vertex index (so the tetrahedral split below depends only on the vertex numbering,
# not on how a triangle lists its vertices: a mirrored face gets the mirrored lattice).
_PRISM_SPRINGS = np.array(
    [(0, 1), (1, 2), (2, 0), (3, 4), (4, 5), (5, 3),  # in-surface edges, top then bottom
     (0, 3), (1, 4), (2, 5),  # vertical edges
     (0, 4), (1, 3), (1, 5), (2, 4), (2, 3), (0, 5)],  # side-face diagonals
)
# Three tetrahedra that fill a prism (for volumes). With ascending local order each side face is
# split along the diagonal from the top of its higher-numbered vertex, the same in both prisms
# that share it: the tets tile the lattice.
PRISM_TETS = np.array([(0, 1, 2, 3), (1, 2, 3, 4), (2, 3, 4, 5)])


@dataclasses.dataclass(frozen=True)
class TissueParams:
    """Physical parameters of the skin tissue (SI units). Defaults are documented estimates.

    Moduli: SCIENCE.md §1 gives 1e4–1e6 Pa for skin and subcutis at small strain. In vivo
    indentation puts the dermis near 35 kPa (Pailler-Mattei, Bec & Zahouani, Med. Eng. Phys.
    2008); the subcutaneous fat is the soft end of the range. The deepest gap (muscle layer to
    bone) stands for the SMAS over the loose areolar plane that lets the mimetic muscles glide
    over the skull; at 4 kPa (below the 1e4 floor of SCIENCE.md's skin range, as it is not skin)
    a fully activated zygomaticus major moves the mouth corner about 8 mm on the generic face,
    while 20 kPa held it to 2 mm at the same force.
    Volume preservation adds a bulk-like term κ = ratio · E on top of the ν = 1/4 spring network
    (effective ν ≈ 0.4): stiffer ratios approach incompressibility but make the implicit solves
    ill-conditioned (CG iterations grow ~3× from ratio 1 to 5, measured on the generic face).
    """

    layer_fractions: tuple[float, float] = (0.25, 0.65)  # depth of node surfaces 1, 2 / thickness
    layer_modulus: tuple[float, float, float] = (3.5e4, 1.0e4, 4.0e3)  # Pa: dermis, fat, muscle
    volume_modulus_ratio: float = 1.0  # volume-preservation modulus / layer modulus
    biphasic_strain: float = 0.2  # strain where skin stiffens (SCIENCE §1: 15–30 %)
    biphasic_ratio: float = 5.0  # stiffness past the threshold / small-strain stiffness
    biphasic_width: float = 0.02  # strain width of the smooth transition
    # Rayleigh damping C = mass_damping·M + damping_time·K: the spring term damps the stiff modes,
    # the mass term the soft jiggle of the fat layer (ζ ≈ 0.2 at its ~50 Hz column-shear mode).
    damping_time: float = 2.0e-4  # s: spring damping coefficient γ = damping_time · k
    mass_damping: float = 60.0  # 1/s: drag −mass_damping · m · v on every free node
    density: float = 1100.0  # kg/m³ (SCIENCE §1)
    langer_anisotropy: float = 0.5  # in-surface springs along Langer's lines are (1 + this) stiffer
    contact_stiffness_ratio: float = 50.0  # skull-contact penalty relative to the local column
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)  # m/s², face frame (upright head)

    @classmethod
    def from_config(cls, tissue) -> TissueParams:
        """From the ``[tissue]`` section (:class:`facejax.config.TissueConfig`): the same keys."""
        return cls(**{f.name: getattr(tissue, f.name) for f in dataclasses.fields(cls)})


@dataclasses.dataclass(frozen=True, eq=False)
class Lattice:
    """The tissue lattice as plain arrays. Node ``layer * nvert + v`` lies under surface vertex v.

    Nodes of surfaces 0..2 are free (``nfree = 3 * nvert``); surface 3 is bone (``nvert`` nodes),
    numbered after the free ones in ``rest`` and in the spring endpoint indices.

    Attributes:
      rest: (4 * nvert, 3) rest positions, m.
      spring_ij: (nspring, 2) node index pairs.
      spring_rest: (nspring,) rest lengths, m.
      spring_k_unit: (nspring, NLAYER) stiffness per unit modulus of each layer, m (N/m per Pa).
      prism_nodes: (nprism, 6) node indices (top triangle, bottom triangle), each triangle in
        ascending vertex order.
      prism_sign: (nprism,) +1 where that order runs counter-clockwise seen from outside, −1
        where it runs clockwise: the sign that makes :func:`prism_volumes` positive.
      prism_layer: (nprism,) which gap (0 dermis, 1 fat, 2 muscle) each prism fills.
      prism_volume: (nprism,) rest volumes, m³.
      prism_shear_weights: (nprism, 3, 6) 1/m: F d = Σ_b w_b x_b for the prism's rest
        directions d = t₁, t₂ (in the surface) and n (along the column), F its least-squares
        deformation gradient (exact for an affine motion of the six nodes).
      prism_shear_unit: (nprism, 2, 2) transverse-shear stiffness per unit layer modulus that
        the springs miss (positive semidefinite).
      node_mass: (nfree,) lumped masses of the free nodes, kg.
      node_vertex: (nfree,) surface vertex of each free node's column.
      node_depth: (nfree,) rest distance of each free node above the bone, m.
      bone_normal: (nvert, 3) outward unit normals of the bone surface.
      thickness: (nvert,) tissue thickness used, m (the face's, thinned where it had to be).
      thinned: how many vertices had their tissue thinned to keep prisms upright.
      fit_error: relative Frobenius error of the springs' stiffness against the target block,
        mean over prisms.
      stiffness_error: the same with the transverse-shear term added (what the lattice has).
    """

    nvert: int
    rest: np.ndarray
    spring_ij: np.ndarray
    spring_rest: np.ndarray
    spring_k_unit: np.ndarray
    prism_nodes: np.ndarray
    prism_sign: np.ndarray
    prism_layer: np.ndarray
    prism_volume: np.ndarray
    prism_shear_weights: np.ndarray
    prism_shear_unit: np.ndarray
    node_mass: np.ndarray
    node_vertex: np.ndarray
    node_depth: np.ndarray
    bone_normal: np.ndarray
    thickness: np.ndarray
    thinned: int
    fit_error: float
    stiffness_error: float

    @property
    def nfree(self) -> int:
        return NLAYER * self.nvert

    @property
    def nspring(self) -> int:
        return int(self.spring_ij.shape[0])

    @property
    def nprism(self) -> int:
        return int(self.prism_nodes.shape[0])


def prism_volumes(x: np.ndarray, prism_nodes: np.ndarray, prism_sign: np.ndarray) -> np.ndarray:
    """(nprism,) volumes of prisms (``prism_sign`` +1 where the top triangle's node order is
    counter-clockwise seen from outside, −1 where clockwise); negative for an inverted prism."""
    p = x[prism_nodes]  # (nprism, 6, 3)
    t = p[:, PRISM_TETS]  # (nprism, 3, 4, 3)
    e = t[..., 1:, :] - t[..., :1, :]
    # The bottom node lies inward of a CCW top triangle, so each tet's determinant is negative.
    return -prism_sign * np.linalg.det(e).sum(axis=1) / 6.0


def vertex_coloring(faces: np.ndarray, nvert: int) -> np.ndarray:
    """(nvert,) greedy colours such that no two vertices sharing a triangle have the same one.

    Springs and prisms only couple the tissue columns of such vertices, so one Hessian–vector
    product per colour and coordinate recovers every column's diagonal block exactly.
    """
    neighbours = [set() for _ in range(nvert)]
    for a, b, c in faces:
        neighbours[a].update((b, c))
        neighbours[b].update((a, c))
        neighbours[c].update((a, b))
    color = np.full(nvert, -1, np.int64)
    for v in np.argsort([-len(n) for n in neighbours], kind="stable"):
        used = {color[u] for u in neighbours[v]}
        color[v] = next(c for c in range(len(used) + 1) if c not in used)
    return color


def _nominal_volume(x, prism_nodes):
    """(nprism,) top-triangle area times mean column height: the volume of an upright prism."""
    p = x[prism_nodes]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    height = np.linalg.norm(p[:, 3:] - p[:, :3], axis=2).mean(axis=1)
    return area * height


def _layered_nodes(vertices, normal, thickness, depth_frac):
    """(4 * nvert, 3) node positions: each node surface at its depth fraction of the tissue."""
    return (vertices[None] - depth_frac[:, None, None] * thickness[None, :, None]
            * normal[None]).reshape(-1, 3)


def _isotropic_voigt(modulus: float = 1.0, poisson: float = 0.25) -> np.ndarray:
    """6×6 Voigt stiffness; ν = 1/4 is the value a central-force spring network can represent."""
    lam = modulus * poisson / ((1 + poisson) * (1 - 2 * poisson))
    mu = modulus / (2 * (1 + poisson))
    c = np.zeros((6, 6))
    c[:3, :3] = lam
    c[np.arange(3), np.arange(3)] += 2 * mu
    c[np.arange(3, 6), np.arange(3, 6)] = mu
    return c


def _spring_voigt(d: np.ndarray) -> np.ndarray:
    """(..., 6) vector m with spring elongation = L (m · ε_voigt) for a spring along d (unit)."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([x * x, y * y, z * z, y * z, x * z, x * y], axis=-1)


def _fit_prism_springs(p: np.ndarray, volume: np.ndarray):
    """Spring constants per unit modulus for each prism ``p (nprism, 6, 3)`` and what they miss.

    Returns ``k (nprism, 15)`` ≥ 0 minimising ‖Σ_s k_s L_s² m_s m_sᵀ − V C‖ (the springs'
    uniform-strain stiffness against a ν = 1/4 block of unit modulus), the prisms' transverse-
    shear weights (:func:`_shear_weights`), the transverse-shear stiffness the springs miss
    ``(nprism, 2, 2)``, and the relative stiffness errors without and with it.
    """
    d = p[:, _PRISM_SPRINGS[:, 1]] - p[:, _PRISM_SPRINGS[:, 0]]  # (nprism, 15, 3)
    length = np.linalg.norm(d, axis=-1)
    u = d / length[..., None]
    m = _spring_voigt(u)
    outer = length[..., None, None] ** 2 * m[..., :, None] * m[..., None, :]  # (nprism, 15, 6, 6)
    # Column s of the design matrix: the 21 upper-triangle entries of L_s² m_s m_sᵀ.
    iu = np.triu_indices(6)
    design = np.transpose(outer[:, :, iu[0], iu[1]], (0, 2, 1))  # (nprism, 21, 15)
    target = _isotropic_voigt()
    k = np.empty((p.shape[0], _PRISM_SPRINGS.shape[0]))
    for n in range(p.shape[0]):
        scale = length[n].mean() ** 2
        k[n] = nnls(design[n] / scale, volume[n] * target[iu] / scale)[0]
    springs = np.einsum("ps,psij->pij", k, outer) / volume[:, None, None]

    frame, weights = _shear_weights(p)
    # A spring along u stretches by γ (u·t_a)(u·n) under the shear γ_a: its stiffness block.
    dn = np.einsum("psi,pi->ps", u, frame[:, 2])
    lever = np.einsum("psi,pai->psa", u, frame[:, :2]) * dn[..., None]  # (nprism, 15, 2)
    block = np.einsum("ps,psa,psb->pab", k * length**2, lever, lever) / volume[:, None, None]
    w, vec = np.linalg.eigh(target[3, 3] * np.eye(2) - block)  # μ per unit modulus
    shear = np.einsum("pik,pk,pjk->pij", vec, np.clip(w, 0.0, None), vec)
    # The same term as a Voigt stiffness, for the error figure: γ_a = 2 tᵀ ε n = g_a · e.
    t, nn = frame[:, :2], frame[:, None, 2]
    g = np.concatenate([2 * t * nn, (t[..., [1, 0, 0]] * nn[..., [2, 2, 1]]
                                     + t[..., [2, 2, 1]] * nn[..., [1, 0, 0]])], axis=-1)
    added = np.einsum("pai,pab,pbj->pij", g, shear, g)
    norm = np.linalg.norm(target[iu])

    def error(c):
        return float(np.mean(np.linalg.norm((c - target)[:, iu[0], iu[1]], axis=1)) / norm)

    return k, weights, shear, error(springs), error(springs + added)


def _shear_weights(p: np.ndarray):
    """Each prism's rest frame ``(nprism, 3, 3)`` (rows t₁, t₂ in the surface, n along the
    column, outward) and weights ``(nprism, 3, 6)`` with F d_k = Σ_b w_kb x_b, where
    F = Σ_b x_b ⊗ g_b is the least-squares deformation gradient of nodes x relative to ``p``."""
    c = p - p.mean(axis=1, keepdims=True)
    g = np.einsum("pai,pij->paj", c, np.linalg.inv(np.einsum("pai,paj->pij", c, c)))
    top, bottom = p[:, :3], p[:, 3:]
    mid = 0.5 * (top + bottom)
    normal = np.cross(mid[:, 1] - mid[:, 0], mid[:, 2] - mid[:, 0])
    normal *= np.sign(np.einsum("pi,pi->p", normal, (top - bottom).sum(axis=1)))[:, None]
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    t1 = mid[:, 1] - mid[:, 0]
    t1 -= np.einsum("pi,pi->p", t1, normal)[:, None] * normal
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    frame = np.stack([t1, np.cross(normal, t1), normal], axis=1)
    return frame, np.einsum("pbj,pkj->pkb", g, frame)


def build_lattice(face: FaceMesh, params: TissueParams = TissueParams()) -> Lattice:
    """Build the multilayer lattice under ``face`` (host side, numpy).

    Raises FacejaxError when the geometry cannot carry a lattice (prisms that stay inverted after
    thinning the tissue, or non-positive thickness).
    """
    nv = face.nvert
    if not np.all(face.thickness > 0):
        raise FacejaxError(f"face '{face.name}': soft-tissue thickness must be positive everywhere")
    f1, f2 = params.layer_fractions
    if not 0.0 < f1 < f2 < 1.0:
        raise FacejaxError(f"tissue.layer_fractions: expected 0 < f1 < f2 < 1, got {(f1, f2)}")
    tri = face.faces.astype(np.int64)
    order = np.argsort(tri, axis=1)
    # A cyclic shift of a triangle keeps its orientation; the other three orders reverse it.
    cyclic = (order[:, 1] - order[:, 0]) % 3 == 1
    tri = np.take_along_axis(tri, order, axis=1)
    gaps = np.arange(NLAYER)
    top = (gaps[:, None, None] * nv + tri[None]).reshape(-1, 3)
    prism_nodes = np.concatenate([top, top + nv], axis=1)
    prism_sign = np.tile(np.where(cyclic, 1, -1), NLAYER)
    prism_layer = np.repeat(gaps, tri.shape[0])
    depth_frac = np.array([0.0, f1, f2, 1.0])
    normal = face.bone_normals
    thickness = face.thickness.astype(np.float64).copy()
    # Where the surface curves more tightly than the smoothed normals follow (spikes, folds of an
    # imported mesh), inward extrusion would invert prisms: thin the tissue there until none is.
    for _ in range(_MAX_THINNING):
        rest = _layered_nodes(face.vertices, normal, thickness, depth_frac)
        volume = prism_volumes(rest, prism_nodes, prism_sign)
        bad = volume <= 0.05 * _nominal_volume(rest, prism_nodes)
        if not bad.any():
            break
        thickness[np.unique(tri[np.nonzero(bad)[0] % tri.shape[0]])] *= 0.85
    else:
        worst = int(np.argmin(volume)) % tri.shape[0]
        raise FacejaxError(
            f"face '{face.name}': the tissue prism under triangle {worst} stays inverted even "
            "with thinned tissue; the mesh folds there (check for self-intersection or spikes)")
    thinned = int(np.sum(thickness < face.thickness - 1e-12))

    k_local, shear_weights, shear_unit, fit_error, stiffness_error = _fit_prism_springs(
        rest[prism_nodes], volume)

    # Merge the prisms' local springs into unique global springs, summing each gap's share.
    ij = prism_nodes[:, _PRISM_SPRINGS]  # (nprism, 15, 2)
    ij = np.sort(ij.reshape(-1, 2), axis=1)
    gap = np.repeat(prism_layer, _PRISM_SPRINGS.shape[0])
    bone0 = NLAYER * nv
    both_bone = (ij[:, 0] >= bone0) & (ij[:, 1] >= bone0)  # springs inside the bone do nothing
    ij, gap, k_flat = ij[~both_bone], gap[~both_bone], k_local.reshape(-1)[~both_bone]
    unique, inverse = np.unique(ij, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    k_unit = np.zeros((unique.shape[0], NLAYER))
    np.add.at(k_unit, (inverse, gap), k_flat)

    # Order springs by first endpoint for memory locality of the gathers and scatters.
    order = np.lexsort((unique[:, 1], unique[:, 0]))
    unique, k_unit = unique[order], k_unit[order]
    seg = rest[unique[:, 1]] - rest[unique[:, 0]]
    spring_rest = np.linalg.norm(seg, axis=1)
    inplane = (unique[:, 0] // nv) == (unique[:, 1] // nv)

    if params.langer_anisotropy:
        # Langer's lines: in-surface springs along the local line direction are stiffer.
        langer = face.langer[unique[:, 0] % nv]
        cos2 = (np.einsum("ij,ij->i", seg, langer) / spring_rest) ** 2
        k_unit = k_unit * np.where(inplane, 1.0 + params.langer_anisotropy * cos2, 1.0)[:, None]

    node_mass = np.zeros(4 * nv)
    np.add.at(node_mass, prism_nodes.reshape(-1),
              np.repeat(params.density * volume / 6.0, 6))
    node_vertex = np.tile(np.arange(nv), NLAYER)
    node_depth = ((1.0 - depth_frac[:NLAYER, None]) * thickness[None]).reshape(-1)
    return Lattice(
        nvert=nv, rest=rest, spring_ij=unique.astype(np.int32), spring_rest=spring_rest,
        spring_k_unit=k_unit, prism_nodes=prism_nodes.astype(np.int32), prism_sign=prism_sign,
        prism_layer=prism_layer.astype(np.int32), prism_volume=volume,
        prism_shear_weights=shear_weights, prism_shear_unit=shear_unit,
        node_mass=node_mass[:bone0], node_vertex=node_vertex.astype(np.int32),
        node_depth=node_depth, bone_normal=normal, thickness=thickness, thinned=thinned,
        fit_error=fit_error, stiffness_error=stiffness_error,
    )
