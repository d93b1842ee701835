"""Per-frame (quasi-static) fitting: controls and head pose from one frame's 2D features.

For frame k the fit minimises

    C(u, p) = Σ_i c_i ρ(‖uv_i(u, p) − f_i‖²) / Σ_i c_i                (px², confidence-weighted)
            + λ_2 Σ u² + λ_s Σ |u|_ε + λ_sym Σ_pairs (u_l − u_r)² + λ_t Σ (u − u_{k−1})²

over the fitted controls ``u`` within their bounds (activations in [0, 1], ``jaw_open`` in its
range) and, with ``pose = "joint"``, the head pose ``p`` — through the reduced equilibrium with
implicit differentiation (:mod:`facejax.fit.observe`). ``|u|_ε = u² / √(u² + ε²)`` is a smooth
L1; ρ(e²) = 2 δ² (√(1 + e²/δ²) − 1) is the pseudo-Huber cost of scale δ = ``robust_px``
(e² itself when 0), so a point the tracker lost pulls linearly, not quadratically. Every term
is a sum of squares, so least-squares solvers see the residual vector.

Solvers (``FitSettings.solver``): ``box_gauss_newton`` (the default: Gauss–Newton steps on
the exact, explicit Jacobian, solved within the bounds by jaxopt's box-constrained QP);
optimistix ``levenberg_marquardt``, ``gauss_newton`` and ``bfgs``, with the bounds by the smooth
reparameterisation ``u = lo + (hi − lo) σ(z)``; jaxopt ``lbfgsb`` and ``projected_gradient``
with native box bounds. Each frame is warm-started from the previous one (controls, pose and
the equilibrium's reduced coordinates). Box Gauss–Newton also starts from the previous frame's
linearization (:func:`facejax.fit.observe.linearization`); the other solvers' reduced solves
use the tangent stiffness at the previous frame's solution
(:func:`facejax.fit.observe.linearized_at`). ``batch_frames`` > 1 solves that many frames at
once, all started from the previous batch's last, with ``vmap`` sharded over the devices
(:func:`facejax.parallel.sharded_vmap`: one slice of the batch per GPU, or per CPU device).

Measured on level 0 (2-core CPU): box Gauss–Newton fits a noise-free smile in 2–4 steps per
frame, ~0.4 s per frame, to activation RMSE 1e-5. Levenberg–Marquardt with 10 steps left onset
frames at 0.3–0.5 px, its sigmoid flat for muscles started at 0; L-BFGS-B needed 100
iterations and up to 2 min on onset frames.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from facejax.config.choices import FIT_SOLVERS
from facejax.errors import FacejaxError
from facejax.fit.observe import (
    FIT_CONTROLS,
    NFIT,
    Observer,
    equilibrium_q,
    fit_bounds,
    linearization,
    linearized_at,
    observe,
    points_3d,
    project_points,
)
from facejax.parallel import sharded_vmap

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import jaxopt

TRANSLATION_SCALE = 100.0  # the solvers see translations in cm: comparable to rotations in rad
SPARSITY_EPS = 0.02


def symmetric_pairs() -> np.ndarray:
    """(npair, 2) indices into FIT_CONTROLS of the left/right pairs."""
    idx = {n: i for i, n in enumerate(FIT_CONTROLS)}
    return np.array([(i, idx[n[:-2] + "_r"]) for n, i in idx.items()
                     if n.endswith("_l") and n[:-2] + "_r" in idx], dtype=np.int64)


# ----------------------------------------------------------------------------- solvers


@dataclasses.dataclass(frozen=True)
class FrameSolver:
    """A per-frame solver: ``solve`` minimises the frame's cost from ``u0`` (NFIT,) and the
    pose parameters ``p0`` (6,) within the bounds ``lo``, ``hi`` (hashable: static under
    jit). ``own_newton_matrix``: it assembles the reduced Newton matrix at every step itself
    (the others are handed the tangent stiffness at each frame's warm start)."""

    name: ClassVar[str] = ""
    own_newton_matrix: ClassVar[bool] = False

    def solve(self, obs: Observer, s: FitSettings, d: FrameData, u0, p0, lo,
              hi) -> FrameResult:
        raise NotImplementedError

    def __str__(self) -> str:
        return self.name


@dataclasses.dataclass(frozen=True)
class BoxGaussNewton(FrameSolver):
    """Gauss–Newton on the exact Jacobian, each step a box-constrained QP (the default)."""

    name: ClassVar[str] = "box_gauss_newton"
    own_newton_matrix: ClassVar[bool] = True

    def solve(self, obs, s, d, u0, p0, lo, hi):
        gn = _box_gauss_newton(obs, s, d, jnp.clip(u0, lo, hi), p0, lo, hi)
        g = 2.0 * gn.jac.T @ gn.residual
        kkt = optimality(gn.u, g[:NFIT], g[NFIT:], lo, hi)
        return FrameResult(u=gn.u, pose=_pose_of(s, gn.p, d), q=gn.q, steps=gn.steps,
                           converged=gn.small | (kkt <= s.kkt_tol), cost=gn.cost,
                           optimality=kkt, hinv=gn.hinv, dq_du=gn.dq_du)


@dataclasses.dataclass(frozen=True)
class _Sigmoid(FrameSolver):
    """Optimistix on the controls reparameterised ``u = lo + (hi − lo) σ(z)`` (the bounds)."""

    def run(self, fn, y0, s):
        raise NotImplementedError

    def solve(self, obs, s, d, u0, p0, lo, hi):
        def unpack(y):
            z, p = y
            return _to_u(z, lo, hi), _pose_of(s, p, d)

        def fn(y, _):
            return residual_vector(obs, s, *unpack(y), d)

        # Optimistix's damping is in the default float type: work in it (float64 under x64).
        work = jnp.asarray(0.0).dtype
        y0 = (_to_z(u0, lo, hi).astype(work), p0.astype(work))
        sol = self.run(fn, y0, s)
        u, pose = (a.astype(u0.dtype) for a in unpack(sol.value))
        return _finish(obs, s, d, u, pose, sol.stats["num_steps"],
                       sol.result == optx.RESULTS.successful, lo, hi)


@dataclasses.dataclass(frozen=True)
class LevenbergMarquardt(_Sigmoid):
    name: ClassVar[str] = "levenberg_marquardt"

    def run(self, fn, y0, s):
        return optx.least_squares(fn, optx.LevenbergMarquardt(rtol=s.tol, atol=s.tol), y0,
                                  max_steps=s.max_steps, throw=False)


@dataclasses.dataclass(frozen=True)
class GaussNewton(_Sigmoid):
    name: ClassVar[str] = "gauss_newton"

    def run(self, fn, y0, s):
        return optx.least_squares(fn, optx.GaussNewton(rtol=s.tol, atol=s.tol), y0,
                                  max_steps=s.max_steps, throw=False)


@dataclasses.dataclass(frozen=True)
class BFGS(_Sigmoid):
    name: ClassVar[str] = "bfgs"

    def run(self, fn, y0, s):
        return optx.minimise(lambda y, a: jnp.sum(fn(y, a) ** 2),
                             optx.BFGS(rtol=s.tol, atol=s.tol), y0, max_steps=s.max_steps,
                             throw=False)


@dataclasses.dataclass(frozen=True)
class _JaxoptBox(FrameSolver):
    """jaxopt with native box bounds on the controls (the pose unbounded)."""

    def run(self, cost, y0, bounds, s):
        raise NotImplementedError

    def solve(self, obs, s, d, u0, p0, lo, hi):
        def cost(y):
            u, p = y
            return jnp.sum(residual_vector(obs, s, u, _pose_of(s, p, d), d) ** 2)

        inf = jnp.full(6, jnp.inf, u0.dtype)
        res = self.run(cost, (jnp.clip(u0, lo, hi), p0), ((lo, -inf), (hi, inf)), s)
        u, p = res.params
        return _finish(obs, s, d, u, _pose_of(s, p, d), res.state.iter_num,
                       res.state.error <= s.tol, lo, hi)


@dataclasses.dataclass(frozen=True)
class LBFGSB(_JaxoptBox):
    name: ClassVar[str] = "lbfgsb"

    def run(self, cost, y0, bounds, s):
        return jaxopt.LBFGSB(fun=cost, maxiter=s.max_steps, tol=s.tol).run(y0, bounds=bounds)


@dataclasses.dataclass(frozen=True)
class ProjectedGradient(_JaxoptBox):
    name: ClassVar[str] = "projected_gradient"

    def run(self, cost, y0, bounds, s):
        return jaxopt.ProjectedGradient(
            fun=cost, projection=jaxopt.projection.projection_box, maxiter=s.max_steps,
            tol=s.tol).run(y0, hyperparams_proj=bounds)


SOLVERS: dict[str, type[FrameSolver]] = {
    c.name: c for c in (BoxGaussNewton, LevenbergMarquardt, GaussNewton, BFGS, LBFGSB,
                        ProjectedGradient)}
if tuple(SOLVERS) != FIT_SOLVERS:  # the schema's names are the registry's
    raise ImportError(f"facejax.fit.frame.SOLVERS {tuple(SOLVERS)} differ from "
                      f"facejax.config.choices.FIT_SOLVERS {FIT_SOLVERS}")


# ----------------------------------------------------------------------------- settings


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """The fit's options (``[fit]`` of the config); hashable, so jit treats it as static.
    ``solver`` is a :class:`FrameSolver`, or its name (mapped to the object here)."""

    solver: FrameSolver = BoxGaussNewton()
    max_steps: int = 8
    sequence_steps: int = 8
    tol: float = 1e-5
    step_tol: float = 1e-3
    kkt_tol: float = 0.2  # px² per unit: converged when no 0.01 control step gains 0.002 px²
    l2_weight: float = 1e-3
    sparsity_weight: float = 1e-3
    symmetry_weight: float = 0.0
    temporal_weight: float = 1e-2
    pose: str = "joint"  # joint | given
    warm_start: bool = True  # each frame starts from the previous answer (else from neutral)
    batch_frames: int = 1
    window_average: bool = True  # tracked points as the tracker's window averages (stencil)
    # Pseudo-Huber scale of the reprojection error, px (0: least squares). A tracked point off
    # by several px at high confidence (an upper-lip point slid along the lip line, a shading
    # change under a one-sided light) otherwise drags bilateral muscles apart: on the tracked
    # clips 3301 / 8443 it took the activation RMSE from 0.065 / 0.069 to 0.042 / 0.049.
    robust_px: float = 1.0

    def __post_init__(self):
        if isinstance(self.solver, str):
            if self.solver not in SOLVERS:
                raise FacejaxError(f"fit.solver: expected one of {', '.join(SOLVERS)}, got "
                                   f"{self.solver!r}")
            object.__setattr__(self, "solver", SOLVERS[self.solver]())
        elif not isinstance(self.solver, FrameSolver):
            raise FacejaxError(f"fit.solver: expected a FrameSolver or one of "
                               f"{', '.join(SOLVERS)}, got {self.solver!r}")
        if self.pose not in ("joint", "given"):
            raise FacejaxError(f"fit.pose: expected 'joint' or 'given', got {self.pose!r}")

    @classmethod
    def from_config(cls, fit) -> FitSettings:
        """From the ``[fit]`` section (:class:`facejax.config.FitConfig`): the same keys."""
        return cls(**{f.name: getattr(fit, f.name) for f in dataclasses.fields(cls)})

    def to_json(self) -> dict:
        """The settings as plain data (the solver by its name)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["solver"] = self.solver.name
        return d


class FrameData(eqx.Module):
    """One frame's inputs: target (n, 2) px, weight (n,) confidence, u_prev (NFIT,) the previous
    frame's controls (temporal prior), pose_given (6,) and q0 (r,) the warm start.

    Optionally the linearization at the start (box Gauss–Newton reuses it instead of
    assembling it again): hinv0 (r, r) and dq_du0 (r, NFIT) from
    :func:`facejax.fit.observe.linearization`, valid where warm () is true."""

    target: jax.Array
    weight: jax.Array
    u_prev: jax.Array
    pose_given: jax.Array
    q0: jax.Array
    hinv0: jax.Array | None = None
    dq_du0: jax.Array | None = None
    warm: jax.Array | None = None


def residual_vector(obs: Observer, s: FitSettings, u, pose, d: FrameData) -> jax.Array:
    """The stacked residual whose squared norm is C(u, pose) (see the module docstring)."""
    return residual_at(obs, s, u, pose, equilibrium_q(obs, u, d.q0), d)


def data_residual(obs: Observer, u, pose, q, target, weight,
                  robust_px: float = 0.0, linear: bool = False) -> jax.Array:
    """(2n,) px: the confidence-weighted reprojection error of the face at reduced
    coordinates ``q``, scaled so that its squared norm is the weighted mean px².

    With ``robust_px`` = δ > 0 each point's error e is shrunk to the pseudo-Huber cost
    ``2 δ² (√(1 + (|e|/δ)²) − 1)`` (quadratic below δ, linear above), written as a residual
    (the square-rooted robust cost of Triggs et al. 2000, §4.3) so every least-squares solver
    sees it: a point the tracker lost by several px pulls no harder than a few px of error.
    ``linear``: instead e scaled by the square root of the cost's slope at e, held constant
    (iteratively reweighted least squares): the same gradient, and the Gauss–Newton matrix
    Σ ρ' JᵀJ, whose steps from a far start are the weighted least-squares ones (the exact
    Jacobian of the shrunk residual halves its radial part, and back-tracking then crawls).
    """
    err = project_points(obs, pose, points_3d(obs, u, q)) - target
    if robust_px > 0:
        if linear:
            slope = jax.lax.rsqrt(1.0 + jnp.sum(err * err, axis=-1) / robust_px**2)
            err = err * jax.lax.stop_gradient(jnp.sqrt(slope))[:, None]
        else:
            err = pseudo_huber_error(err, robust_px)
    w = weight / jnp.maximum(jnp.sum(weight), 1e-12)
    return (err * jnp.sqrt(w)[:, None]).ravel()


def pseudo_huber_error(err: jax.Array, delta: float) -> jax.Array:
    """(n, 2) the point errors ``err`` (n, 2) scaled so that each one's squared norm is the
    pseudo-Huber cost ``2 δ² (√(1 + |e|²/δ²) − 1)``: |e|² for |e| ≪ δ, 2 δ |e| for |e| ≫ δ.
    Smooth, and finite to differentiate at e = 0."""
    t2 = jnp.sum(err * err, axis=-1) / delta**2
    return err * jnp.sqrt(2.0 / (1.0 + jnp.sqrt(1.0 + t2)))[:, None]


def activation_prior(s: FitSettings, u) -> list[jax.Array]:
    """The L2 and smooth-L1 (sparsity) residuals of controls ``u`` (any shape)."""
    return [jnp.sqrt(s.l2_weight) * u,
            jnp.sqrt(s.sparsity_weight) * u / (u * u + SPARSITY_EPS**2) ** 0.25]


def prior_residual(s: FitSettings, u, u_prev) -> jax.Array:
    """The residuals of the priors on controls ``u`` (NFIT,): L2, sparsity, the left/right
    symmetry and the temporal smoothness towards the previous frame's ``u_prev`` (NFIT,)."""
    pairs = symmetric_pairs()
    parts = activation_prior(s, u)
    if s.symmetry_weight > 0:
        parts.append(jnp.sqrt(s.symmetry_weight) * (u[pairs[:, 0]] - u[pairs[:, 1]]))
    if s.temporal_weight > 0:
        parts.append(jnp.sqrt(s.temporal_weight) * (u - u_prev))
    return jnp.concatenate(parts)


def residual_at(obs: Observer, s: FitSettings, u, pose, q, d: FrameData,
                linear: bool = False) -> jax.Array:
    """:func:`residual_vector` with the face at reduced coordinates ``q`` (no solve);
    ``linear``: the robust error in its reweighted form (see :func:`data_residual`)."""
    parts = [data_residual(obs, u, pose, q, d.target, d.weight, s.robust_px, linear),
             prior_residual(s, u, d.u_prev)]
    # In the controls' precision (a float64 camera or x64 constants must not promote it).
    return jnp.concatenate(parts).astype(u.dtype)


def _to_u(z, lo, hi):
    return lo + (hi - lo) * jax.nn.sigmoid(z)


def _to_z(u, lo, hi):
    s = jnp.clip((u - lo) / (hi - lo), 1e-3, 1 - 1e-3)
    return jnp.log(s) - jnp.log1p(-s)


def _pose_of(s: FitSettings, p, d: FrameData):
    if s.pose == "given":
        return d.pose_given
    return jnp.concatenate([p[:3], p[3:] / TRANSLATION_SCALE])


def _pose_param(pose):
    return jnp.concatenate([pose[:3], pose[3:] * TRANSLATION_SCALE])


class FrameResult(eqx.Module):
    u: jax.Array  # (NFIT,)
    pose: jax.Array  # (6,)
    q: jax.Array  # (r,)
    steps: jax.Array  # ()
    converged: jax.Array  # () bool
    cost: jax.Array  # ()
    optimality: jax.Array  # () projected gradient (see :func:`optimality`)
    hinv: jax.Array | None = None  # (r, r) box Gauss–Newton's linearization at the answer
    dq_du: jax.Array | None = None  # (r, NFIT)


@eqx.filter_jit
def fit_frame(obs: Observer, s: FitSettings, d: FrameData, u0: jax.Array,
              pose0: jax.Array) -> FrameResult:
    """Fit one frame from ``u0`` (NFIT,) and ``pose0`` (6,); the jitted unit of the fit."""
    lo, hi = (jnp.asarray(b, u0.dtype) for b in fit_bounds())
    return s.solver.solve(obs, s, d, u0, _pose_param(pose0), lo, hi)


def _finish(obs, s: FitSettings, d: FrameData, u, pose, steps, converged, lo, hi):
    """The :class:`FrameResult` of a generic solver's answer: the equilibrium there, its cost
    and optimality (converged also when the projected gradient is within ``kkt_tol``)."""
    _, q = observe(obs, u, pose, d.q0)
    p_fit = _pose_param(pose)
    c, (gu, gp) = jax.value_and_grad(
        lambda y: jnp.sum(residual_vector(obs, s, y[0], _pose_of(s, y[1], d), d) ** 2))((u, p_fit))
    kkt = optimality(u, gu, gp, lo, hi)
    return FrameResult(u=u, pose=pose, q=q, steps=jnp.asarray(steps),
                       converged=converged | (kkt <= s.kkt_tol), cost=c, optimality=kkt)


class _GaussNewton(eqx.Module):
    u: jax.Array  # (NFIT,)
    p: jax.Array  # (6,) pose parameters
    q: jax.Array  # (r,) the equilibrium at u
    steps: jax.Array
    small: jax.Array  # () bool: stopped on a negligible decrease
    cost: jax.Array
    residual: jax.Array  # (m,) at (u, p), the robust error reweighted (data_residual linear)
    jac: jax.Array  # (m, NFIT + 6) at (u, p)
    hinv: jax.Array  # (r, r) at (u, q)
    dq_du: jax.Array  # (r, NFIT) at (u, q)


def _box_gauss_newton(obs, s: FitSettings, d: FrameData, u0, p0, lo, hi) -> _GaussNewton:
    """Gauss–Newton with the box kept exactly: each step minimises ‖r + J δ‖² (+ a tiny
    Levenberg term) within the bounds by jaxopt's box-constrained QP (coordinate descent on
    the 44×44 normal equations), then is back-tracked on the cost. The problem is nearly
    linear between video frames, so a few steps suffice; no reparameterisation flattens the
    cost at a bound.

    The Jacobian is exact and explicit: at each accepted point the reduced Hessian is
    assembled once (:func:`facejax.fit.observe.linearization`), giving ∂q/∂u = −H⁻¹ ∂²Π/∂q∂u
    without tangent solves, and its inverse is the Newton matrix of the line search's
    equilibrium solves (one or two BFGS updates each). The loop carries q, so nothing is
    solved twice, and it ends holding the residual at its answer and the Jacobian there, or,
    after a full step below ``step_tol`` (or a negligible decrease), at the point one step
    before: the optimality check and the next frame's start need no extra assembly (one of
    the ~3 per frame: up to ~20 % of the time, depending on how far frames are apart)."""
    n = u0.shape[0]
    big = jnp.full(6, 1e6, u0.dtype)
    lo_t, hi_t = jnp.concatenate([lo, -big]), jnp.concatenate([hi, big])
    qp = jaxopt.BoxCDQP(maxiter=300, tol=1e-9)

    def res(th, q, linear=False):
        return residual_at(obs, s, th[:n], _pose_of(s, th[n:], d), q, d, linear)

    def lres(th, q):  # the residual whose Jacobian makes the steps (the same gradient)
        return res(th, q, True)

    def solve(th, q, hinv):
        local = eqx.tree_at(lambda o: o.basis.stiffness_inv, obs, hinv)
        return equilibrium_q(local, th[:n], q)

    def jacobian(th, q, hinv, dq_du):
        jac = jax.jacfwd(lres)(th, q)
        jac = jac.at[:, :n].add(jax.jacfwd(lres, argnums=1)(th, q) @ dq_du.astype(jac.dtype))
        return lres(th, q), jac, hinv, dq_du

    def linearize(th, q):
        return jacobian(th, q, *linearization(obs, th[:n], q))

    def cond(c):
        k, stalled, small = c[7], c[8], c[9]
        return (k < s.max_steps) & ~stalled & ~small

    def body(c):
        th, q, hinv, dq_du, r, jac, f, k, _, _ = c
        g = jac.T @ r
        h = jac.T @ jac
        h = h + 1e-9 * jnp.trace(h) / h.shape[0] * jnp.eye(h.shape[0], dtype=h.dtype)
        step = qp.run(jnp.zeros_like(th), params_obj=(h, g),
                      params_ineq=(lo_t - th, hi_t - th)).params
        slope = g @ step  # < 0: a descent direction (f's derivative along step is 2·slope)
        # Done when the step's predicted gain is negligible or the point is well within the
        # converged tolerance: then neither a line search nor a new Jacobian is paid for.
        predicted = -(2.0 * slope + step @ (h @ step))
        kkt = optimality(th[:n], 2.0 * g[:n], 2.0 * g[n:], lo, hi)
        done = (predicted <= s.tol * f) | (kkt <= 1e-2 * s.kkt_tol)

        def trial(t):
            # From the equilibrium's first-order prediction (one BFGS update fewer than from q).
            qt = solve(th + t * step, q + t * (dq_du @ step[:n]).astype(q.dtype), hinv)
            return jnp.sum(res(th + t * step, qt) ** 2), qt

        def shrink(c2):
            t = 0.5 * c2[0]
            return (t, *trial(t))

        def too_high(c2):
            t, fn, _ = c2
            return (t > 1e-3) & ~(fn <= f + 1e-4 * t * 2 * slope)

        def take_step(_):
            one = jnp.ones((), th.dtype)
            t, fn, qn = jax.lax.while_loop(too_high, shrink, (one, *trial(one)))
            ok = fn < f
            th_new = jnp.where(ok, th + t * step, th)
            q_new = jnp.where(ok, qn, q)
            # A negligible decrease, or a full step below step_tol in every parameter (the
            # next one, on a nearly linear problem, is smaller still), ends the loop.
            small = ok & ((f - fn <= s.tol * jnp.maximum(f, 1e-12))
                          | ((t == 1.0) & (jnp.max(jnp.abs(step)) <= s.step_tol)))

            def keep(a):
                # The last linearization stands in for the next frame's start and the KKT flag.
                return jnp.where(ok, lres(a[0], a[1]), a[2]), *a[3:]

            rn, jn, hn, dn = jax.lax.cond(ok & ~small, lambda a: linearize(a[0], a[1]), keep,
                                          (th_new, q_new, r, jac, hinv, dq_du))
            return th_new, q_new, hn, dn, rn, jn, jnp.where(ok, fn, f), k + 1, ~ok, small

        return jax.lax.cond(done, lambda _: (th, q, hinv, dq_du, r, jac, f, k,
                                              jnp.zeros((), bool), jnp.ones((), bool)),
                            take_step, None)

    th0 = jnp.concatenate([u0, p0])
    if d.warm is None:
        q0 = equilibrium_q(obs, u0, d.q0)
        r0, jac0, hinv0, dq0 = linearize(th0, q0)
    else:  # the previous frame's answer, and its linearization, where d.warm says so
        q0 = jax.lax.cond(d.warm, lambda: d.q0, lambda: equilibrium_q(obs, u0, d.q0))
        r0, jac0, hinv0, dq0 = jax.lax.cond(
            d.warm, lambda a: jacobian(th0, q0, *a), lambda a: linearize(th0, q0),
            (d.hinv0, d.dq_du0))
    no = jnp.zeros((), bool)
    # The cost (robust: not the reweighted residual's square) is carried from the line search.
    f0 = jnp.sum(res(th0, q0) ** 2)
    th, q, hinv, dq_du, r, jac, f, k, _, small = jax.lax.while_loop(
        cond, body, (th0, q0, hinv0, dq0, r0, jac0, f0, jnp.zeros((), jnp.int32), no, no))
    return _GaussNewton(u=th[:n], p=th[n:], q=q, steps=k, small=small, cost=f,
                        residual=r, jac=jac, hinv=hinv, dq_du=dq_du)


def optimality(u, gu, gp, lo, hi) -> jax.Array:
    """() the largest projected-gradient component of the cost (px² per unit control, per rad
    or cm of pose): zero at a point satisfying the box-constrained optimality (KKT)
    conditions. Controls within 1e-3 of a bound count only a gradient pushing inward."""
    eps = 1e-3 * (hi - lo)
    g = jnp.where(u <= lo + eps, jnp.minimum(gu, 0.0), gu)
    g = jnp.where(u >= hi - eps, jnp.maximum(g, 0.0), g)
    return jnp.maximum(jnp.max(jnp.abs(g)), jnp.max(jnp.abs(gp)))


def reprojection_px(obs: Observer, u, pose, q, target, weight, min_confidence=0.0):
    """() mean distance in px between the points at the solved ``q`` and the target points
    of weight > min."""
    uv = project_points(obs, pose, points_3d(obs, u, q))
    err = jnp.linalg.norm(uv - target, axis=-1)
    m = weight > min_confidence
    return jnp.sum(jnp.where(m, err, 0.0)) / jnp.maximum(jnp.sum(m), 1)


@eqx.filter_jit
def _reprojection_batch(obs, u, pose, q, target, weight):
    return eqx.filter_vmap(reprojection_px, in_axes=(None, 0, 0, 0, 0, 0))(
        obs, u, pose, q, target, weight)


@dataclasses.dataclass
class FrameFit:
    """A clip's per-frame fit (numpy arrays)."""

    u: np.ndarray  # (nframe, NFIT)
    pose: np.ndarray  # (nframe, 6)
    q: np.ndarray  # (nframe, r)
    residual_px: np.ndarray  # (nframe,)
    converged: np.ndarray  # (nframe,) bool
    iterations: np.ndarray  # (nframe,) int
    seconds: np.ndarray  # (nframe,) wall time of each frame's solve (a batch's split evenly)
    compile_s: float = 0.0

    @property
    def seconds_per_frame(self) -> float:
        """Mean solve time per frame, excluding the first call's compilation."""
        return float(np.mean(self.seconds))


def _repeat(a, n: int, dtype) -> jax.Array:
    a = np.asarray(a)
    return jnp.asarray(np.broadcast_to(a, (n, *a.shape)), dtype)


def fit_frames(obs: Observer, uv: np.ndarray, confidence: np.ndarray, pose0: np.ndarray,
               settings: FitSettings = FitSettings(), u0: np.ndarray | None = None,
               on_frame=None, mesh=None) -> FrameFit:
    """Fit every frame of a clip.

    Args:
      uv: (nframe, n, 2) px tracked features; confidence: (nframe, n) in [0, 1] (0 ignores a
        point); pose0: (nframe, 6) head poses (the tracker's PnP: the start with
        ``pose = "joint"``, the pose used with ``"given"``).
      u0: (nframe, NFIT) initial controls (e.g. a transducer's prediction); default: the
        previous frame's solution (0 for the first frame, and for every frame without
        ``settings.warm_start``, which also starts the joint pose from ``pose0``).
      on_frame(n): called after every n frames solved.
      mesh: the devices a batch (``batch_frames`` > 1) is sharded over (a mesh with a
        ``"batch"`` axis, :func:`facejax.parallel.batch_mesh`; default every device).
    """
    uv = np.asarray(uv, np.float64)
    nframe = uv.shape[0]
    dtype = obs.basis.origin.dtype
    B = max(1, int(settings.batch_frames))
    u_prev = np.zeros(NFIT)
    pose_prev = np.asarray(pose0[0], np.float64)
    rank = obs.basis.rank
    q_prev = np.zeros(rank)
    # Box Gauss–Newton's linearization at the previous answer: the next frame starts there.
    lin_prev = (np.zeros((rank, rank)), np.zeros((rank, NFIT)), False)
    out = {k: [] for k in ("u", "pose", "q", "res", "ok", "steps", "sec")}
    compile_s = 0.0
    # Box Gauss–Newton assembles its own Newton matrix at every step; the other solvers get
    # the tangent stiffness at each frame's warm start.
    refresh = not settings.solver.own_newton_matrix and settings.warm_start
    if refresh and nframe > B:  # compile the per-frame refresh outside the timed frames
        t = time.perf_counter()
        jax.block_until_ready(linearized_at(obs, jnp.zeros(NFIT, dtype),
                                            jnp.zeros(obs.basis.rank, dtype)))
        compile_s = time.perf_counter() - t
    warm = settings.warm_start
    cold = np.zeros(NFIT)
    for k0 in range(0, nframe, B):
        ks = np.arange(k0, min(nframe, k0 + B))
        start_u = np.stack([u0[k] if u0 is not None else u_prev if warm else cold for k in ks])
        start_pose = np.stack([pose_prev if settings.pose == "joint" and warm else pose0[k]
                               for k in ks])
        if settings.pose == "joint" and k0 == 0:
            start_pose = np.asarray(pose0[ks], np.float64)
        d = FrameData(target=jnp.asarray(uv[ks], dtype),
                      weight=jnp.asarray(confidence[ks], dtype),
                      u_prev=_repeat(u_prev, len(ks), dtype),
                      pose_given=jnp.asarray(pose0[ks], dtype),
                      q0=_repeat(q_prev, len(ks), dtype),
                      hinv0=_repeat(lin_prev[0], len(ks), dtype),
                      dq_du0=_repeat(lin_prev[1], len(ks), dtype),
                      warm=jnp.full(len(ks), lin_prev[2] and u0 is None))
        t = time.perf_counter()
        # The first frame starts at neutral, whose Newton matrix the basis carries.
        obs_k = obs
        if k0 > 0 and refresh:
            obs_k = linearized_at(obs, jnp.asarray(u_prev, dtype), jnp.asarray(q_prev, dtype))
        elif lin_prev[2]:  # box Gauss–Newton from a given start: solve it from the last answer
            obs_k = eqx.tree_at(lambda o: o.basis.stiffness_inv, obs,
                                jnp.asarray(lin_prev[0], dtype))
        if B > 1:
            r = sharded_vmap(fit_frame, obs_k, settings, d, jnp.asarray(start_u, dtype),
                             jnp.asarray(start_pose, dtype), in_axes=(None, None, 0, 0, 0),
                             mesh=mesh)
        else:
            r = fit_frame(obs_k, settings, jax.tree_util.tree_map(lambda a: a[0], d),
                          jnp.asarray(start_u[0], dtype), jnp.asarray(start_pose[0], dtype))
            r = jax.tree_util.tree_map(lambda a: a[None], r)
        res = _reprojection_batch(
            obs, r.u, r.pose, r.q, d.target, d.weight)
        res = np.asarray(res)
        dt = time.perf_counter() - t
        if k0 == 0:
            compile_s += dt
        out["u"].append(np.asarray(r.u, np.float64))
        out["pose"].append(np.asarray(r.pose, np.float64))
        out["q"].append(np.asarray(r.q, np.float64))
        out["res"].append(res)
        out["ok"].append(np.asarray(r.converged, bool) & np.isfinite(res))
        out["steps"].append(np.asarray(r.steps, np.int64))
        out["sec"].append(np.full(len(ks), dt / len(ks)))
        u_prev, pose_prev = out["u"][-1][-1], out["pose"][-1][-1]
        if warm:
            q_prev = out["q"][-1][-1]
        if r.hinv is not None and warm:
            lin_prev = (np.asarray(r.hinv[-1]), np.asarray(r.dq_du[-1]), True)
        if on_frame is not None:
            on_frame(len(ks))
    cat = {k: np.concatenate(v) for k, v in out.items()}
    sec = cat["sec"]
    if nframe > B:  # the first batch's time includes compilation: report the others'
        sec = sec.copy()
        sec[: min(B, nframe)] = np.mean(sec[min(B, nframe):])
    return FrameFit(u=cat["u"], pose=cat["pose"], q=cat["q"], residual_px=cat["res"],
                    converged=cat["ok"], iterations=cat["steps"], seconds=sec,
                    compile_s=compile_s)
