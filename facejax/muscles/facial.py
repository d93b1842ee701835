"""Facial muscles as one conservative force stage on the tissue lattice.

Every muscle acts on the nodes of the muscle layer (node surface 2) inside its insertion region.
Each such node ``n`` has its own fibre from an anchor ``A`` (the bone attachment; a far point
along parallel fibres for a sheet; the ellipse centre for a sphincter) with length
``l = √((x − A)ᵀ G (x − A))`` (``G = I`` for linear and sheet muscles; for a sphincter the metric
``diag(1, (a_x/a_y)², 0)`` whose level sets are the muscle's ellipses in the face plane). The
fibre pulls with the Hill active force ``a · Fmax · w · f_L(l / l₀)`` along ``−∂l/∂x``:
toward the attachment, along the sheet, or toward the sphincter's centre. ``l₀`` is the rest
length, the optimum of ``f_L``, so a contracting muscle loses force as it shortens.

The force is written as the gradient of an energy, ``E = Σₙ a Fmax wₙ l₀ Φ(l/l₀)`` with
``Φ(s) = ∫₁ˢ f_L``, so equilibrium remains an energy minimisation with a symmetric Hessian
(Newton–CG stays applicable). Φ is evaluated by 16-point Gauss–Legendre quadrature of the
DeGroote–Fregly curve; the force then equals ``f_L`` to ~1e-11 (relative) over the range of
facial contraction, l/l₀ ∈ [0.55, 1.4]. Force–velocity and passive fibre terms are left out:
facial muscles are slow relative to the tissue's viscous time scale, and the lattice's
muscle-layer springs already carry the passive stiffness.

Weights ``wₙ`` are a smooth cos² falloff over the region times each vertex's tributary area,
normalised per muscle: the muscle's total force is ``a · Fmax`` at any mesh resolution.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.errors import FacejaxError
from facejax.mesh.facemesh import FaceMesh
from facejax.muscles import hill
from facejax.muscles.anatomy import MUSCLE_NAMES, MuscleGeometry, place_muscles

_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)
_SPHINCTER_INNER = 0.35  # elliptical radius inside which a sphincter has no insertion
_MANDIBLE_FOLLOW = {"cranium": 0.0, "maxilla": 0.0, "mandible": 1.0}


class FacialMuscles(eqx.Module):
    """The musculature of one face (arrays over insertion entries ``e``; SI units).

    names: muscle names in :data:`~facejax.muscles.anatomy.MUSCLE_NAMES` order (static).
    node: (ne,) free-node index each entry pulls. muscle: (ne,) its muscle.
    weight: (ne,) normalised insertion weight (sums to 1 over each muscle).
    anchor: (ne, 3) m, fibre anchor at jaw closed. anchor_jaw: (ne,) how much of the jaw
      rotation the anchor follows (1 on the mandible, ½ for the lip sphincter's centre).
    metric: (ne, 3) diagonal of G. rest_length: (ne,) m. fmax: (nmuscle,) N.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    node: jax.Array
    muscle: jax.Array
    weight: jax.Array
    anchor: jax.Array
    anchor_jaw: jax.Array
    metric: jax.Array
    rest_length: jax.Array
    fmax: jax.Array

    @property
    def nmuscle(self) -> int:
        return len(self.names)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(nvert,) tributary area of each vertex (a third of its triangles' areas), m²."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    out = np.zeros(len(vertices))
    for k in range(3):
        np.add.at(out, faces[:, k], area / 3.0)
    return out


def insertion_weights(face: FaceMesh, g: MuscleGeometry) -> np.ndarray:
    """(nvert,) un-normalised smooth insertion weights of one muscle on the skin vertices."""
    v = face.vertices
    d = v - g.centre
    if g.kind == "sphincter":
        rho = np.sqrt((d[:, 0] / g.axes[0]) ** 2 + (d[:, 1] / g.axes[1]) ** 2)
        t = np.clip((rho - _SPHINCTER_INNER) / (g.radius - _SPHINCTER_INNER), 0.0, 1.0)
        w = np.sin(np.pi * t) ** 2
        w[d[:, 2] < -0.03] = 0.0  # only the front of the face, not points behind the plane
    else:
        r = np.linalg.norm(d, axis=1) / g.radius
        w = np.where(r < 1.0, np.cos(0.5 * np.pi * np.minimum(r, 1.0)) ** 2, 0.0)
    if g.side is not None:
        w = w * g.side(v, face.mandible)
    return w * vertex_areas(v, face.faces)


def build_muscles(face: FaceMesh, rest: np.ndarray, nlayer: int, dtype=np.float32,
                  fmax_scale: float = 1.0) -> FacialMuscles:
    """Insert the 35 muscles into the lattice of ``face`` (host side).

    Args:
      rest: (nfree, 3) rest positions of the free lattice nodes, node ``l * nvert + v``.
      nlayer: free node surfaces; the muscles pull the deepest one.
      fmax_scale: multiplies every muscle's maximal force.
    """
    nv = face.nvert
    layer = nlayer - 1
    cols = {k: [] for k in ("node", "muscle", "weight", "anchor", "jaw", "metric")}
    fmax = []
    for m, g in enumerate(place_muscles(face)):
        w = insertion_weights(face, g)
        idx = np.flatnonzero(w > 1e-6 * w.max()) if w.max() > 0 else np.zeros(0, np.int64)
        if len(idx) == 0:
            raise FacejaxError(f"muscle {g.name}: its insertion region holds no vertex of "
                               f"this mesh (centre {np.round(g.centre, 4).tolist()} m)")
        nodes = layer * nv + idx
        x = rest[nodes]
        if g.kind == "linear":
            anchor = np.broadcast_to(g.attachment, x.shape)
            metric = np.ones((len(idx), 3))
        elif g.kind == "sheet":
            anchor = x + (g.attachment - g.centre)
            metric = np.ones((len(idx), 3))
        else:
            anchor = np.broadcast_to(g.centre, x.shape)
            metric = np.broadcast_to([1.0, (g.axes[0] / g.axes[1]) ** 2, 0.0], x.shape)
        follow = 0.5 if g.name == "orbicularis_oris" else _MANDIBLE_FOLLOW[g.bone]
        cols["node"].append(nodes)
        cols["muscle"].append(np.full(len(idx), m))
        cols["weight"].append(w[idx] / w[idx].sum())
        cols["anchor"].append(anchor)
        cols["jaw"].append(np.full(len(idx), follow))
        cols["metric"].append(metric)
        fmax.append(g.fmax * fmax_scale)
    c = {k: np.concatenate(v) for k, v in cols.items()}
    d = rest[c["node"]] - c["anchor"]
    length = np.sqrt(np.sum(c["metric"] * d * d, axis=1))

    def f(a):
        return jnp.asarray(np.asarray(a, np.float64), dtype)

    return FacialMuscles(
        names=MUSCLE_NAMES, node=jnp.asarray(c["node"], jnp.int32),
        muscle=jnp.asarray(c["muscle"], jnp.int32), weight=f(c["weight"]), anchor=f(c["anchor"]),
        anchor_jaw=f(c["jaw"]), metric=f(c["metric"]), rest_length=f(length), fmax=f(fmax))


def no_muscles(dtype=np.float32) -> FacialMuscles:
    """An empty musculature (for tissue-only models such as test patches)."""
    f = jnp.zeros((0,), dtype)
    i = jnp.zeros((0,), jnp.int32)
    return FacialMuscles(names=(), node=i, muscle=i, weight=f, anchor=jnp.zeros((0, 3), dtype),
                         anchor_jaw=f, metric=jnp.zeros((0, 3), dtype), rest_length=f, fmax=f)


def force_length_integral(s):
    """Φ(s) = ∫₁ˢ f_L(t) dt of the DeGroote–Fregly active curve (16-point Gauss–Legendre)."""
    half = 0.5 * (s - 1.0)
    t = 1.0 + half[..., None] * (1.0 + jnp.asarray(_GL_X, s.dtype))
    return half * jnp.sum(jnp.asarray(_GL_W, s.dtype) * hill.dgf_active_force_length(t), -1)


def fibre_lengths(muscles: FacialMuscles, y: jax.Array, anchor: jax.Array) -> jax.Array:
    """(ne,) m: each entry's fibre length, its insertion node at ``y`` (ne, 3)."""
    d = y - anchor
    return jnp.sqrt(jnp.sum(muscles.metric * d * d, axis=1) + 1e-24)


def entry_energies(muscles: FacialMuscles, y: jax.Array, anchor: jax.Array) -> jax.Array:
    """(ne,) J: each entry's energy at unit activation, Fmax w l₀ Φ(l/l₀), its insertion node
    at ``y`` (ne, 3). Each depends on its own row of ``y`` only, so one reverse pass gives
    every entry's gradient."""
    s = fibre_lengths(muscles, y, anchor) / muscles.rest_length
    e = muscles.fmax[muscles.muscle] * muscles.weight * muscles.rest_length
    return e * force_length_integral(s)


def muscle_energies(muscles: FacialMuscles, x: jax.Array, anchor: jax.Array) -> jax.Array:
    """(nmuscle,) J: each muscle's energy at unit activation, Σₑ Fmax w l₀ Φ(l/l₀) over its
    entries (the muscles' term of the potential is linear in the activations); ``x``
    (nfree, 3) the free nodes."""
    return jax.ops.segment_sum(entry_energies(muscles, x[muscles.node], anchor),
                               muscles.muscle, muscles.nmuscle)


def muscle_energy(muscles: FacialMuscles, x: jax.Array, anchor: jax.Array,
                  activation: jax.Array) -> jax.Array:
    """E = Σₑ a Fmax w l₀ Φ(l/l₀), J; −∇ₓE is the muscles' force on the free nodes.

    anchor: (ne, 3) current anchors (see :func:`facejax.face.model.muscle_anchors`).
    activation: (nmuscle,) in [0, 1].
    """
    return activation @ muscle_energies(muscles, x, anchor)
