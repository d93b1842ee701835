"""Reduced (subspace) equilibrium of the face: the fast, differentiable path for fitting.

The full quasi-static solve (:func:`facejax.face.integrate.equilibrium`) works on every lattice
coordinate (10k on level 0) by Newton–CG; its tangent with respect to 40 controls costs 40
ill-conditioned CG solves (~11 s on level 0, measured). Fitting needs that Jacobian at every
solver iteration of every frame, so it solves the same energy in a low-dimensional subspace
instead (the reduced deformable models of Barbič & James 2005):

    x(q, c) = carry(origin + Φ q, pose(c))

``origin`` (nfree, 3) is the neutral face (the rest state under gravity), ``Φ`` (3·nfree, r) an
orthonormal basis of tissue displacements, and ``carry`` moves every column rigidly with its
bone by the jaw and eyelid controls (so a basis vector learned with the jaw closed stays valid
as the jaw opens: the subspace is co-rotational with the mandible). ``q`` minimises the full
potential energy Π(x(q, c); c) — the same tissue, muscle, contact and gravity energies, only
restricted — by BFGS in r ≈ 100–160 unknowns started from an r×r inverse Hessian (the neutral
one, or :func:`tangent_stiffness_inv` at a nearby state), back-tracked on the energy, and is
differentiated by the implicit function theorem (one small CG solve per tangent).

The basis comes from full-model snapshots (:func:`build_basis`): the static response of every
control alone at full strength, each left/right muscle pair together, each pair of the
mouth's action units together, the six basic expressions, jaw and lid positions, and the
linear responses (tangents) to every control at neutral, compressed by SVD (158 modes on
level 0). It is built once per face (~2.5 minutes on level 0, 2 cores) and cached on disk
(:func:`load_or_build_basis`).
:func:`subspace_error` measures the restriction against the full solve.
"""

from __future__ import annotations

import hashlib
import itertools
import os
from functools import partial
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.atomic import load_or_build
from facejax.face.controls import CONTROL_NAMES, JAW_OPEN_MAX, face_controls
from facejax.face.expressions import BASIC_EXPRESSIONS, au_controls, expression_controls
from facejax.face.integrate import EquilibriumSolver, backtrack, equilibrium
from facejax.face.model import (
    Controls,
    FaceModel,
    _hinge,
    kinematic_guess,
    kinematic_pose,
    muscle_anchors,
    potential_energy,
    rotate_about_axis,
)
from facejax.face.stiffness import projected_hessian
from facejax.muscles.facial import entry_energies
from facejax.tissue import forces as tf

BASIS_VERSION = 5
_FIELDS = ("origin", "basis", "singular", "stiffness_inv")


class ReducedBasis(eqx.Module):
    """origin (nfree, 3) m: the neutral face; basis (nfree, 3, r): orthonormal displacement
    modes (‖Φ q‖ = ‖q‖, so q is in metres); singular (r,): the snapshot singular values kept;
    stiffness_inv (r, r) m/N: inverse of the reduced Hessian at the neutral face (the initial
    Newton matrix of the BFGS solves and the preconditioner of the tangent solves)."""

    origin: jax.Array
    basis: jax.Array
    singular: jax.Array
    stiffness_inv: jax.Array

    @property
    def rank(self) -> int:
        return self.basis.shape[-1]


def _rotate(model: FaceModel, x: jax.Array, angle: jax.Array) -> jax.Array:
    origin, axis = _hinge(model)
    return rotate_about_axis(x, origin, axis, angle * jnp.tile(model.mandible, model.nlayer))


def carry(model: FaceModel, y: jax.Array, pose: jax.Array) -> jax.Array:
    """(nfree, 3): jaw-closed, lids-open node positions ``y`` moved with their bone to ``pose``
    (jaw rad, eyelid l, eyelid r) — :func:`facejax.face.model.kinematic_guess` for any ``y``."""
    shift = jnp.einsum("e,evk->vk", pose[1:], model.lid_shift)
    return _rotate(model, y + jnp.tile(shift, (model.nlayer, 1)), pose[0])


def uncarry(model: FaceModel, x: jax.Array, pose: jax.Array) -> jax.Array:
    """The exact inverse of :func:`carry`: positions ``x`` at ``pose`` back to jaw closed."""
    shift = jnp.einsum("e,evk->vk", pose[1:], model.lid_shift)
    return _rotate(model, x, -pose[0]) - jnp.tile(shift, (model.nlayer, 1))


def positions(model: FaceModel, rb: ReducedBasis, controls: Controls, q: jax.Array) -> jax.Array:
    """(nfree, 3) m: the lattice at reduced coordinates ``q`` (r,) under ``controls``."""
    return carry(model, rb.origin + rb.basis @ q, kinematic_pose(controls))


def reduced_energy(q: jax.Array, args) -> jax.Array:
    """Π(x(q, c); c), J: the full potential energy restricted to the subspace."""
    model, rb, controls = args
    return potential_energy(model, positions(model, rb, controls, q), controls)


class ReducedSolver(eqx.Module):
    """BFGS on the reduced energy from ``rb.stiffness_inv``, back-tracked on the energy: at
    most ``newton_steps`` updates, stopping when an update is below ``tol`` metres; tangents
    solve with the Hessian at the solution by CG (``cg_steps``, relative ``cg_rtol``)
    preconditioned by ``rb.stiffness_inv``."""

    # Measured on level 0, happiness 0.8 from neutral with the neutral matrix: 40 BFGS
    # updates (~0.25 s) reach ‖∂Π/∂q‖ = 6e-6 N, float32's floor; from a nearby state with
    # its tangent stiffness, 4–5. A fixed (chord) matrix stalled at 1e-2 N after 200 steps,
    # and finite differences of the fit's cost then disagreed with its gradient.
    newton_steps: int = 100
    tol: float = 1e-9
    cg_steps: int = 30
    cg_rtol: float = 1e-5


def bfgs_equilibrium(args, q0: jax.Array, hinv0: jax.Array, max_steps: int, tol):
    """``(q, inverse Hessian estimate, last update size, updates)``: BFGS on
    :func:`reduced_energy` (``args = (model, rb, controls)``) from ``q0`` with the initial
    inverse Hessian ``hinv0`` (r, r), each step back-tracked on the energy, until an update is
    below ``tol`` m or after ``max_steps``. With ``hinv0`` exact the first step is Newton's;
    the rank-2 updates learn how the state's stiffness differs from it. Not differentiated:
    :func:`solve_reduced` differentiates the solution implicitly."""
    grad = jax.grad(reduced_energy)
    eye = jnp.eye(q0.shape[0], dtype=q0.dtype)

    def cond(c):
        return (c[3] < max_steps) & (c[4] > tol)

    def body(c):
        q, g, hinv, k, _ = c
        d = backtrack(lambda z: reduced_energy(z, args), q, hinv @ g)
        qn = q - d
        gn = grad(qn, args)
        s, y = -d, gn - g
        sy = s @ y
        ok = sy > 1e-10 * jnp.linalg.norm(s) * jnp.linalg.norm(y)  # curvature condition
        rho = jnp.where(ok, 1.0 / jnp.where(ok, sy, 1.0), 0.0)
        v = eye - rho * jnp.outer(s, y)
        hinv = jnp.where(ok, v @ hinv @ v.T + rho * jnp.outer(s, s), hinv)
        return qn, gn, hinv, k + 1, jnp.max(jnp.abs(d))

    init = (q0, grad(q0, args), hinv0.astype(q0.dtype), jnp.zeros((), jnp.int32),
            jnp.full((), jnp.inf, q0.dtype))
    q, _, hinv, k, size = jax.lax.while_loop(cond, body, init)
    return q, hinv, size, k


def _newton_solve(args, q0, solver: ReducedSolver):
    rb = args[1]
    floor = 16 * jnp.finfo(q0.dtype).eps * jnp.max(jnp.abs(rb.origin))
    tol = jnp.maximum(solver.tol, floor)
    return bfgs_equilibrium(args, q0, rb.stiffness_inv, solver.newton_steps, tol)[0]


@partial(jax.custom_jvp, nondiff_argnums=(2,))
def _root(args, q0, solver):
    return _newton_solve(args, q0, solver)


@_root.defjvp
def _root_jvp(solver, primals, tangents):
    args, q0 = primals
    q = _root(args, q0, solver)
    grad = jax.grad(reduced_energy)
    _, rhs = jax.jvp(lambda a: grad(q, a), (args,), (tangents[0],))

    def hvp(t):
        return jax.jvp(lambda z: grad(z, args), (q,), (t,))[1]

    kinv = args[1].stiffness_inv

    def solve(mv, b):
        return jax.scipy.sparse.linalg.cg(mv, b, tol=solver.cg_rtol, atol=0.0,
                                          maxiter=solver.cg_steps, M=lambda r: kinv @ r)[0]

    # custom_linear_solve makes the solve transposable (reverse mode) and solves, not
    # differentiates, in the backward pass.
    return q, jax.lax.custom_linear_solve(hvp, -rhs, solve, symmetric=True)


def solve_reduced(model: FaceModel, rb: ReducedBasis, controls: Controls,
                  q0: jax.Array | None = None,
                  solver: ReducedSolver | None = None) -> jax.Array:
    """(r,) reduced coordinates of the static equilibrium under ``controls``.

    Differentiable with respect to the model, basis and controls by the implicit function
    theorem (the Newton iterations are not differentiated). ``q0`` warm-starts (default 0: the
    neutral face carried with the jaw and lids). Traceable: call it inside your own jit.
    """
    q0 = jnp.zeros(rb.rank, rb.origin.dtype) if q0 is None else q0
    solver = ReducedSolver() if solver is None else solver
    return _root((model, rb, controls), jax.lax.stop_gradient(q0), solver)


def tangent_stiffness_inv(model: FaceModel, rb: ReducedBasis, controls: Controls,
                          q: jax.Array) -> jax.Array:
    """(r, r) m/N: the inverse reduced Hessian at ``(controls, q)``, made positive definite.

    A solve's first steps converge at the rate ‖I − K₀⁻¹K‖ of its initial matrix, so the
    neutral matrix (``rb.stiffness_inv``) is poor once expressions stiffen the biphasic
    tissue (measured on level 0: a fixed neutral matrix left happiness 0.8 at ‖∂Π/∂q‖ ≈
    1e-2 N after 200 steps), while the Hessian at a nearby state converges in 4–5 steps.
    Fitting refreshes it at each frame's warm start:
    ``eqx.tree_at(lambda b: b.stiffness_inv, rb, ...)``.
    Eigenvalues below 1e-3 of the largest are raised to it (a descent direction even where
    active muscles soften the energy). Assembled by :func:`reduced_hessian` (~50 ms on level 0).
    """
    return positive_inverse(reduced_hessian(model, rb, controls, q), 1e-3)


def positive_inverse(h: jax.Array, floor: float) -> jax.Array:
    """(r, r): the inverse of the symmetric ``h`` with eigenvalues below ``floor`` × the largest
    raised to it."""
    w, v = jnp.linalg.eigh(h)
    return (v / jnp.maximum(w, floor * w[-1])) @ v.T


def subspace_jacobian(model: FaceModel, rb: ReducedBasis, controls: Controls) -> jax.Array:
    """(nfree, 3, r): ∂x/∂q, the basis carried with the bones (x is affine in q): each node's
    modes turned with the mandible by Rodrigues' formula (the lids' shift is a translation).

    (``jax.jacfwd`` of :func:`positions` formed ``Φ I`` first: 0.5 GFLOP at r = 158 on level
    0, 24 ms, a third of a reduced Hessian's time.)"""
    _, axis = _hinge(model)
    angle = controls.jaw * jnp.tile(model.mandible, model.nlayer)
    c, s = jnp.cos(angle)[:, None, None], jnp.sin(angle)[:, None, None]
    b = rb.basis
    cross = jnp.stack([axis[1] * b[:, 2] - axis[2] * b[:, 1],
                       axis[2] * b[:, 0] - axis[0] * b[:, 2],
                       axis[0] * b[:, 1] - axis[1] * b[:, 0]], axis=1)
    along = jnp.einsum("k,nkr->nr", axis, b)[:, None, :] * axis[None, :, None]
    return b * c + cross * s + along * (1.0 - c)


def reduced_hessian(model: FaceModel, rb: ReducedBasis, controls: Controls,
                    q: jax.Array) -> jax.Array:
    """(r, r) N/m: ∂²Π/∂q² of :func:`reduced_energy` at ``(controls, q)``, assembled element
    by element (:func:`facejax.face.stiffness.projected_hessian`; ~50 ms on level 0 at r = 96, 5×
    faster than autodiff's)."""
    return projected_hessian(model, positions(model, rb, controls, q), controls,
                             subspace_jacobian(model, rb, controls))


def control_coupling(model: FaceModel, rb: ReducedBasis, controls: Controls,
                     q: jax.Array) -> jax.Array:
    """(r, nmuscle + 3) N per unit control: ∂²Π/∂q∂c for c = (activations, jaw, eyelid l, r),
    in the order of :func:`coupling_columns`.

    With it the equilibrium's implicit Jacobian is ∂q/∂c = −(∂²Π/∂q²)⁻¹ ∂²Π/∂q∂c. Π is linear
    in the activations, so their columns are the reduced gradients of each muscle's own energy
    (one reverse pass through the fibres gives every entry's gradient, summed per muscle); the
    jaw and lids move bones and anchors, so theirs are forward derivatives of the whole reduced
    gradient. ~20 ms on level 0 against ~100 ms for a forward derivative over every control.
    """
    mu = model.muscles
    x = positions(model, rb, controls, q)
    anchor = muscle_anchors(model, controls.jaw)
    ge = jax.grad(lambda y: jnp.sum(entry_energies(mu, y, anchor)))(x[mu.node])  # (ne, 3)
    per_entry = jnp.einsum("ek,ekr->er", ge, subspace_jacobian(model, rb, controls)[mu.node])
    act = jax.ops.segment_sum(per_entry, mu.muscle, mu.nmuscle).T

    def grad_at(pose):
        c = controls.replace(jaw=pose[0], eyelid=pose[1:])
        return jax.grad(reduced_energy)(q, (model, rb, c))

    return jnp.concatenate([act, jax.jacfwd(grad_at)(kinematic_pose(controls))], axis=1)


def coupling_columns(model: FaceModel) -> np.ndarray:
    """(nmuscle + 3,) the :data:`facejax.face.controls.CONTROL_NAMES` index of each column of
    :func:`control_coupling`."""
    kin = [CONTROL_NAMES.index(n) for n in ("jaw_open", "eyelid_close_l", "eyelid_close_r")]
    return np.array(list(range(model.muscles.nmuscle)) + kin)


_solve_jit = eqx.filter_jit(solve_reduced)


def coarse_space(rb: ReducedBasis) -> tuple[jax.Array, jax.Array]:
    """``(Φ, (ΦᵀK₀Φ)⁻¹)`` with K₀ the Hessian at the neutral face: the coarse space that
    :func:`facejax.face.integrate.equilibrium` can add to its CG preconditioner."""
    return rb.basis, rb.stiffness_inv


def stationarity(model: FaceModel, rb: ReducedBasis, controls: Controls, q: jax.Array):
    """‖∂Π/∂q‖ (N): the reduced residual, for convergence flags."""
    return jnp.linalg.norm(jax.grad(reduced_energy)(q, (model, rb, controls)))


# ----------------------------------------------------------------------------- basis (host)


# The lower-face action units of the lips, mouth corners and chin, and the jaw drop.
MOUTH_AUS = ("AU10", "AU12", "AU13", "AU14", "AU15", "AU16", "AU17", "AU20", "AU23", "AU26")


def _snapshot_controls(model: FaceModel) -> np.ndarray:
    """(nsnap, ncontrol) control vectors whose full equilibria span the basis."""
    n = len(CONTROL_NAMES)
    muscles = [i for i, name in enumerate(CONTROL_NAMES) if i < model.muscles.nmuscle]
    rows = []
    for i in muscles:
        u = np.zeros(n)
        u[i] = 1.0
        rows.append(u)
    # Each left/right pair together, at half and full activation: the two halves of a muscle
    # near the midline pull the same skin (the upper lip, the chin), so a bilateral response is
    # not the sum of the one-sided ones. Without these, levator labii superioris at 0.85 on
    # both sides was 1.7 mm off the full equilibrium on level 0 (0.05 mm with them), and
    # fitting came back to wrong activations even when started from the true ones.
    names = CONTROL_NAMES[: model.muscles.nmuscle]
    for i, name in enumerate(names):
        if name.endswith("_l") and name[:-2] + "_r" in names:
            for level in (0.5, 1.0):
                u = np.zeros(n)
                u[[i, names.index(name[:-2] + "_r")]] = level
                rows.append(u)
    jaw = CONTROL_NAMES.index("jaw_open")
    for f in (0.3, 0.6, 1.0):
        u = np.zeros(n)
        u[jaw] = f * JAW_OPEN_MAX
        rows.append(u)
    for name in ("eyelid_close_l", "eyelid_close_r"):
        u = np.zeros(n)
        u[CONTROL_NAMES.index(name)] = 1.0
        rows.append(u)
    for e in BASIC_EXPRESSIONS:
        if e != "neutral":
            rows.append(np.asarray(expression_controls(e, 1.0), float))
    # Every pair of the mouth's action units at full intensity: their muscles converge on the
    # lips, the mouth corners and the chin, and in the biphasic tissue two of them together do
    # not move it as the sum of each alone. Without these (2026-12-21, level 0), a fresh clip
    # of AU12 and AU26 at 0.89 was 0.11 mm (mean) off the full equilibrium at the tracked
    # points and its noise-free fit 0.060 RMSE off the truth (0.011 with them); AU17 with the
    # jaw open, 0.030 -> 0.024 and 0.047 -> 0.029.
    if model.muscles.nmuscle:
        for a, b in itertools.combinations(MOUTH_AUS, 2):
            rows.append(au_controls({a: 1.0, b: 1.0}))
    return np.stack(rows)


def build_basis(model: FaceModel, max_rank: int = 160, rtol: float = 2e-4,
                on_snapshot=None) -> ReducedBasis:
    """Snapshots of the full model (:func:`_snapshot_controls` equilibria and the tangents at
    neutral), un-carried to the jaw-closed frame, compressed by SVD: modes whose singular value
    exceeds ``rtol`` × the largest, at most ``max_rank``. ``on_snapshot()`` ticks progress.

    The tolerance, not the cap, sets the rank (158 on level 0). A cap of 96 cut modes with
    singular values down to 0.008 × the largest, and with them the chin's response to mentalis
    with the jaw open: 0.31 mm off the full equilibrium at the mentalis points, against 0.11 mm
    with the 116 the tolerance kept of the snapshots without the mouth's pairs, and noise-free
    fits of AU17 with the jaw open came back at 0.026 RMSE instead of 0.015 (0.008 with the
    pairs)."""
    dtype = model.rest.dtype
    # 60 Newton steps: with 16, the jaw's snapshots at 0.3 and 0.5 rad stopped 1.0 and 0.58 N
    # short (largest nodal force) and 0.96 and 2.29 mm from their equilibria on level 0; 60
    # reach 4e-5 N (the others stop at the tolerance long before).
    full = EquilibriumSolver(newton_steps=60, tol=1e-8, cg_rtol=1e-3, cg_max_steps=300)
    neutral = equilibrium(model, Controls.zeros(model), solver=EquilibriumSolver())
    origin = neutral.x
    nmuscle = model.muscles.nmuscle
    single = np.zeros((nmuscle, *origin.shape))  # each muscle's response at full strength
    snaps = []
    for k, u in enumerate(_snapshot_controls(model)):
        c = face_controls(model, jnp.asarray(u, dtype))
        # Started from the neutral face plus the superposed one-sided responses already
        # solved (the singles come first), a solve takes ~20 % less time on level 0 and
        # reaches the same equilibrium (to 2e-8 m).
        guess = origin + jnp.asarray(np.tensordot(u[:nmuscle], single, 1), dtype)
        y = uncarry(model, equilibrium(model, c, kinematic_guess(model, c, guess), full).x,
                    kinematic_pose(c)) - origin
        if k < nmuscle:  # muscle k alone at full strength
            single[k] = np.asarray(y)
        snaps.append(np.asarray(y).ravel())
        if on_snapshot is not None:
            on_snapshot()

    # Linear responses at neutral (per unit control), scaled to a typical displacement.
    def neutral_response(u):
        c = face_controls(model, u)
        return uncarry(model, equilibrium(model, c, x0=origin, solver=full).x, kinematic_pose(c))

    ncontrol = len(_snapshot_controls(model)[0])
    tangents = jax.jacfwd(neutral_response)(jnp.zeros(ncontrol, dtype))  # (nfree, 3, ncontrol)
    t = np.asarray(tangents).reshape(-1, ncontrol).T
    if on_snapshot is not None:
        on_snapshot()
    d = np.concatenate([np.stack(snaps), t], 0).astype(np.float64)
    d = d[np.linalg.norm(d, axis=1) > 0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)  # every snapshot counts, big or small
    _, s, vt = np.linalg.svd(d, full_matrices=False)
    r = int(min(max_rank, np.sum(s > rtol * s[0])))
    basis = jnp.asarray(vt[:r].T.reshape(model.nfree, 3, r), dtype)
    return with_stiffness(model, origin, basis, jnp.asarray(s[:r], dtype))


def with_stiffness(model: FaceModel, origin, basis, singular) -> ReducedBasis:
    """The :class:`ReducedBasis` of ``origin, basis`` with its neutral reduced Hessian's inverse."""
    rb = ReducedBasis(origin, basis, singular, jnp.zeros((basis.shape[-1],) * 2, basis.dtype))
    h = np.asarray(jax.jit(reduced_hessian)(model, rb, Controls.zeros(model),
                                            jnp.zeros(rb.rank, basis.dtype)), np.float64)
    return eqx.tree_at(lambda b: b.stiffness_inv, rb,
                       jnp.asarray(np.linalg.inv(0.5 * (h + h.T)), basis.dtype))


def snapshot_count(model: FaceModel) -> int:
    """How many times :func:`build_basis` calls ``on_snapshot``."""
    return len(_snapshot_controls(model)) + 1


def model_key(model: FaceModel) -> str:
    """A hash of every array of the model (and the basis recipe's version): the cache key."""
    h = hashlib.sha256(f"reduced-basis-v{BASIS_VERSION}".encode())
    for leaf in jax.tree_util.tree_leaves(model):
        a = np.asarray(leaf)
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:24]


def cache_dir() -> Path:
    """``$FACEJAX_CACHE`` or ``$XDG_CACHE_HOME/facejax`` (default ``~/.cache/facejax``)."""
    if os.environ.get("FACEJAX_CACHE"):
        return Path(os.environ["FACEJAX_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "facejax"


def load_or_build_basis(model: FaceModel, on_snapshot=None, cache: bool = True) -> ReducedBasis:
    """:func:`build_basis`, cached on disk by :func:`model_key` (written atomically; one build
    at a time per face, :func:`facejax.atomic.load_or_build`)."""
    if not cache:
        return build_basis(model, on_snapshot=on_snapshot)
    dtype = model.rest.dtype

    def load(path):
        try:
            with np.load(path) as z:
                return ReducedBasis(*(jnp.asarray(z[k], dtype) for k in _FIELDS))
        except (OSError, KeyError, ValueError):
            return None  # missing or damaged: (re)built

    def save(rb, fh):
        np.savez(fh, **{k: np.asarray(getattr(rb, k)) for k in _FIELDS})

    return load_or_build(cache_dir() / "reduced" / f"{model_key(model)}.npz", load,
                         lambda: build_basis(model, on_snapshot=on_snapshot), save)


def subspace_error(model: FaceModel, rb: ReducedBasis, controls: np.ndarray,
                   vertices: np.ndarray) -> np.ndarray:
    """(n,) m: the largest distance between reduced and full equilibria over ``vertices`` for
    each control vector of ``controls`` (n, ncontrol)."""
    out = []
    for u in controls:
        c = face_controls(model, jnp.asarray(u, model.rest.dtype))
        xr = positions(model, rb, c, _solve_jit(model, rb, c))
        xf = equilibrium(model, c).x
        out.append(float(jnp.max(tf.safe_norm(xr[vertices] - xf[vertices]))))
    return np.asarray(out)
