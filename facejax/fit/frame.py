"""Per-frame (quasi-static) fitting: controls and head pose from one frame's 2D features.

For frame k the fit minimises

    C(u, p) = Σ_i c_i ‖uv_i(u, p) − f_i‖² / Σ_i c_i                   (px², confidence-weighted)
            + λ_2 Σ u² + λ_s Σ |u|_ε + λ_sym Σ_pairs (u_l − u_r)² + λ_t Σ (u − u_{k−1})²

over the fitted controls ``u`` within their bounds (activations in [0, 1], ``jaw_open`` in its
range) and, with ``pose = "joint"``, the head pose ``p`` — through the reduced equilibrium with
implicit differentiation (:mod:`facejax.fit.observe`). ``|u|_ε = u² / √(u² + ε²)`` is a smooth
L1. Every term is a sum of squares, so least-squares solvers see the residual vector.

Solvers (``FitSettings.solver``): ``box_gauss_newton`` (the default: Gauss–Newton steps
solved within the bounds by jaxopt's box-constrained QP); optimistix ``levenberg_marquardt``,
``gauss_newton`` and ``bfgs``, with the bounds by the smooth reparameterisation
``u = lo + (hi − lo) σ(z)``; jaxopt ``lbfgsb`` and ``projected_gradient`` with native box
bounds. Each frame is warm-started from the previous one (controls, pose and the equilibrium's
reduced coordinates), and its reduced solves use the tangent stiffness at the previous frame's
solution (:func:`facejax.fit.observe.linearized_at`); ``batch_frames`` > 1 solves that many
frames at once with ``vmap``, all started from the previous batch's last.

Measured on level 0 (2-core CPU, noise-free clip of a random 3-AU mixture): box Gauss–Newton
converged every frame in 2–6 steps to 0.03–0.06 px (~6 s per frame); Levenberg–Marquardt
with 10 steps left the onset frames at 0.3–0.5 px, its sigmoid flat for muscles started at
0; L-BFGS-B needed 100 iterations and up to 2 min on onset frames.
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from facejax.errors import FacejaxError
from facejax.fit.observe import (
    FIT_CONTROLS,
    NFIT,
    Observer,
    fit_bounds,
    linearized_at,
    observe,
    points_3d,
    project_points,
)

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import jaxopt

SOLVERS = ("box_gauss_newton", "levenberg_marquardt", "gauss_newton", "bfgs", "lbfgsb",
           "projected_gradient")
TRANSLATION_SCALE = 100.0  # the solvers see translations in cm: comparable to rotations in rad
SPARSITY_EPS = 0.02


def symmetric_pairs() -> np.ndarray:
    """(npair, 2) indices into FIT_CONTROLS of the left/right pairs."""
    idx = {n: i for i, n in enumerate(FIT_CONTROLS)}
    return np.array([(i, idx[n[:-2] + "_r"]) for n, i in idx.items()
                     if n.endswith("_l") and n[:-2] + "_r" in idx], dtype=np.int64)


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """The fit's options (``[fit]`` of the config); hashable, so jit treats it as static."""

    solver: str = "box_gauss_newton"
    max_steps: int = 8
    sequence_steps: int = 60
    tol: float = 1e-5
    kkt_tol: float = 0.2  # px² per unit: converged when no 0.01 control step gains 0.002 px²
    l2_weight: float = 1e-3
    sparsity_weight: float = 1e-3
    symmetry_weight: float = 0.0
    temporal_weight: float = 1e-2
    pose: str = "joint"  # joint | given
    batch_frames: int = 1

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise FacejaxError(f"fit.solver: expected one of {', '.join(SOLVERS)}, got "
                               f"{self.solver!r}")
        if self.pose not in ("joint", "given"):
            raise FacejaxError(f"fit.pose: expected 'joint' or 'given', got {self.pose!r}")

    @staticmethod
    def from_config(fit) -> FitSettings:
        """From a :class:`facejax.config.FitConfig` section."""
        names = {f.name for f in dataclasses.fields(FitSettings)}
        return FitSettings(**{k: getattr(fit, k) for k in names if hasattr(fit, k)})


class FrameData(eqx.Module):
    """One frame's inputs: target (n, 2) px, weight (n,) confidence, u_prev (NFIT,) the previous
    frame's controls (temporal prior), pose_given (6,) and q0 (r,) the warm start."""

    target: jax.Array
    weight: jax.Array
    u_prev: jax.Array
    pose_given: jax.Array
    q0: jax.Array


def residual_vector(obs: Observer, s: FitSettings, u, pose, d: FrameData) -> jax.Array:
    """The stacked residual whose squared norm is C(u, pose) (see the module docstring)."""
    uv, _ = observe(obs, u, pose, d.q0)
    w = d.weight / jnp.maximum(jnp.sum(d.weight), 1e-12)
    data = ((uv - d.target) * jnp.sqrt(w)[:, None]).ravel()
    pairs = symmetric_pairs()
    parts = [data, jnp.sqrt(s.l2_weight) * u,
             jnp.sqrt(s.sparsity_weight) * u / (u * u + SPARSITY_EPS**2) ** 0.25]
    if s.symmetry_weight > 0:
        parts.append(jnp.sqrt(s.symmetry_weight) * (u[pairs[:, 0]] - u[pairs[:, 1]]))
    if s.temporal_weight > 0:
        parts.append(jnp.sqrt(s.temporal_weight) * (u - d.u_prev))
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


@eqx.filter_jit
def fit_frame(obs: Observer, s: FitSettings, d: FrameData, u0: jax.Array,
              pose0: jax.Array) -> FrameResult:
    """Fit one frame from ``u0`` (NFIT,) and ``pose0`` (6,); the jitted unit of the fit."""
    lo, hi = (jnp.asarray(b, u0.dtype) for b in fit_bounds())
    p0 = _pose_param(pose0)

    if s.solver in ("levenberg_marquardt", "gauss_newton", "bfgs"):
        def unpack(y):
            z, p = y
            return _to_u(z, lo, hi), _pose_of(s, p, d)

        def fn(y, _):
            return residual_vector(obs, s, *unpack(y), d)

        # Optimistix's damping is in the default float type: work in it (float64 under x64).
        work = jnp.asarray(0.0).dtype
        y0 = (_to_z(u0, lo, hi).astype(work), p0.astype(work))
        if s.solver == "bfgs":
            sol = optx.minimise(lambda y, a: jnp.sum(fn(y, a) ** 2),
                                optx.BFGS(rtol=s.tol, atol=s.tol), y0,
                                max_steps=s.max_steps, throw=False)
        else:
            cls = (optx.LevenbergMarquardt if s.solver == "levenberg_marquardt"
                   else optx.GaussNewton)
            sol = optx.least_squares(fn, cls(rtol=s.tol, atol=s.tol), y0,
                                     max_steps=s.max_steps, throw=False)
        u, pose = (a.astype(u0.dtype) for a in unpack(sol.value))
        steps = sol.stats["num_steps"]
        converged = sol.result == optx.RESULTS.successful
    elif s.solver == "box_gauss_newton":
        u, p, steps, converged = _box_gauss_newton(obs, s, d, jnp.clip(u0, lo, hi), p0, lo, hi)
        pose = _pose_of(s, p, d)
    else:
        def cost(y):
            u, p = y
            return jnp.sum(residual_vector(obs, s, u, _pose_of(s, p, d), d) ** 2)

        inf = jnp.full(6, jnp.inf, u0.dtype)
        bounds = ((lo, -inf), (hi, inf))
        y0 = (jnp.clip(u0, lo, hi), p0)
        if s.solver == "lbfgsb":
            res = jaxopt.LBFGSB(fun=cost, maxiter=s.max_steps, tol=s.tol).run(y0, bounds=bounds)
        else:
            res = jaxopt.ProjectedGradient(
                fun=cost, projection=jaxopt.projection.projection_box, maxiter=s.max_steps,
                tol=s.tol).run(y0, hyperparams_proj=bounds)
        u, p = res.params
        pose = _pose_of(s, p, d)
        steps = res.state.iter_num
        converged = res.state.error <= s.tol
    _, q = observe(obs, u, pose, d.q0)
    p_fit = _pose_param(pose)
    c, (gu, gp) = jax.value_and_grad(
        lambda y: jnp.sum(residual_vector(obs, s, y[0], _pose_of(s, y[1], d), d) ** 2))((u, p_fit))
    kkt = optimality(u, gu, gp, lo, hi)
    return FrameResult(u=u, pose=pose, q=q, steps=jnp.asarray(steps),
                       converged=converged | (kkt <= s.kkt_tol), cost=c, optimality=kkt)


def _box_gauss_newton(obs, s: FitSettings, d: FrameData, u0, p0, lo, hi):
    """Gauss–Newton with the box kept exactly: each step minimises ‖r + J δ‖² (+ a tiny
    Levenberg term) within the bounds by jaxopt's box-constrained QP (coordinate descent on
    the 44×44 normal equations), then is back-tracked on the cost. The problem is nearly
    linear between video frames, so a few steps suffice (each one Jacobian: NFIT + 6 implicit
    tangents through the reduced equilibrium); no reparameterisation flattens the cost at a
    bound. Returns (u, pose parameters, steps, converged)."""
    n = u0.shape[0]
    big = jnp.full(6, 1e6, u0.dtype)
    lo_t, hi_t = jnp.concatenate([lo, -big]), jnp.concatenate([hi, big])
    qp = jaxopt.BoxCDQP(maxiter=300, tol=1e-9)

    def res(th):
        return residual_vector(obs, s, th[:n], _pose_of(s, th[n:], d), d)

    def cost(th):
        return jnp.sum(res(th) ** 2)

    def cond(c):
        _, k, _, stalled, small = c
        return (k < s.max_steps) & ~stalled & ~small

    def body(c):
        th, k, f, _, _ = c
        r, jac = res(th), jax.jacfwd(res)(th)
        g = jac.T @ r
        h = jac.T @ jac
        h = h + 1e-9 * jnp.trace(h) / h.shape[0] * jnp.eye(h.shape[0], dtype=h.dtype)
        step = qp.run(jnp.zeros_like(th), params_obj=(h, g),
                      params_ineq=(lo_t - th, hi_t - th)).params
        slope = g @ step  # < 0: a descent direction (f's derivative along step is 2·slope)

        def shrink(c2):
            t, _ = c2
            return 0.5 * t, cost(th + 0.5 * t * step)

        def too_high(c2):
            t, fn = c2
            return (t > 1e-3) & ~(fn <= f + 1e-4 * t * 2 * slope)

        t, fn = jax.lax.while_loop(too_high, shrink, (jnp.ones((), th.dtype), cost(th + step)))
        ok = fn < f
        th_new = jnp.where(ok, th + t * step, th)
        f_new = jnp.where(ok, fn, f)
        small = ok & (f - f_new <= s.tol * jnp.maximum(f, 1e-12))
        return th_new, k + 1, f_new, ~ok, small

    th0 = jnp.concatenate([u0, p0])
    no = jnp.zeros((), bool)
    th, k, _, _, small = jax.lax.while_loop(
        cond, body, (th0, jnp.zeros((), jnp.int32), cost(th0), no, no))
    return th[:n], th[n:], k, small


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


def fit_frames(obs: Observer, uv: np.ndarray, confidence: np.ndarray, pose0: np.ndarray,
               settings: FitSettings = FitSettings(), u0: np.ndarray | None = None,
               on_frame=None) -> FrameFit:
    """Fit every frame of a clip.

    Args:
      uv: (nframe, n, 2) px tracked features; confidence: (nframe, n) in [0, 1] (0 ignores a
        point); pose0: (nframe, 6) head poses (the tracker's PnP: the start with
        ``pose = "joint"``, the pose used with ``"given"``).
      u0: (nframe, NFIT) initial controls (e.g. a transducer's prediction); default: the
        previous frame's solution (0 for the first frame).
      on_frame(n): called after every n frames solved.
    """
    uv = np.asarray(uv, np.float64)
    nframe = uv.shape[0]
    dtype = obs.basis.origin.dtype
    B = max(1, int(settings.batch_frames))
    u_prev = np.zeros(NFIT)
    pose_prev = np.asarray(pose0[0], np.float64)
    q_prev = np.zeros(obs.basis.rank)
    out = {k: [] for k in ("u", "pose", "q", "res", "ok", "steps", "sec")}
    batched = eqx.filter_vmap(fit_frame, in_axes=(None, None, 0, 0, 0)) if B > 1 else None
    compile_s = 0.0
    if nframe > B:  # compile the per-frame refresh outside the timed frames
        t = time.perf_counter()
        jax.block_until_ready(linearized_at(obs, jnp.zeros(NFIT, dtype),
                                            jnp.zeros(obs.basis.rank, dtype)))
        compile_s = time.perf_counter() - t
    for k0 in range(0, nframe, B):
        ks = np.arange(k0, min(nframe, k0 + B))
        start_u = np.stack([u_prev if u0 is None else u0[k] for k in ks])
        start_pose = np.stack([pose_prev if settings.pose == "joint" else pose0[k] for k in ks])
        if settings.pose == "joint" and k0 == 0:
            start_pose = np.asarray(pose0[ks], np.float64)
        d = FrameData(target=jnp.asarray(uv[ks], dtype),
                      weight=jnp.asarray(confidence[ks], dtype),
                      u_prev=jnp.asarray(np.broadcast_to(u_prev, (len(ks), NFIT)), dtype),
                      pose_given=jnp.asarray(pose0[ks], dtype),
                      q0=jnp.asarray(np.broadcast_to(q_prev, (len(ks), len(q_prev))), dtype))
        t = time.perf_counter()
        # The first frame starts at neutral, whose Newton matrix the basis carries.
        obs_k = obs if k0 == 0 else linearized_at(obs, jnp.asarray(u_prev, dtype),
                                                  jnp.asarray(q_prev, dtype))
        if batched is not None:
            r = batched(obs_k, settings, d, jnp.asarray(start_u, dtype),
                        jnp.asarray(start_pose, dtype))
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
        u_prev, pose_prev, q_prev = out["u"][-1][-1], out["pose"][-1][-1], out["q"][-1][-1]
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
