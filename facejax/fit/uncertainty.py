"""Uncertainty and identifiability of fitted controls from the Gauss–Newton Hessian.

With feature errors independent, Gaussian, of standard deviation σ/√c_i px for a point of
confidence c_i, the Fisher information of (u, pose) at the solution is

    F = Σ_i c_i J_iᵀ J_i / σ²,     J_i = ∂uv_i/∂(u, pose)  (2 × (NFIT + 6))

and the Laplace approximation of the posterior covariance is F⁻¹ (pose marginalised by taking
the control block of the inverse). σ is estimated from the fit's own residual,
σ² = Σ c_i ‖e_i‖² / (2 Σ c_i − dof), floored at ``sigma_floor_px`` so that a noise-free fit still
reports the spread one tracking noise level would give. A tiny ridge, relative to each
parameter's own information, keeps F invertible where the features cannot see a control at
all; such a control's standard deviation is then large, and :func:`identifiability` names it.

That is what the features alone say, and it is what judges identifiability. The standard
deviation a fit reports (``activations_std.csv``) is that of the posterior of the objective it
minimised: the Gauss–Newton Hessian of the whole cost at the solution — the features with
their robust (pseudo-Huber) weights, plus the priors (L2, sparsity, symmetry, temporal
smoothness given the previous frame) — in the same σ units,

    A = Σ_i c_i ρ'_i J_iᵀ J_i + W J_Rᵀ J_R,     W = Σ_i c_i,

since the cost is C = Σ c_i ρ_i / W + ‖r_R‖² (``J_R`` the priors' residual Jacobian), so
−log p = W C / (2σ²). Its Gaussian N(û, σ² A⁻¹) is then restricted to the bounds, control by
control: a control at 0 reports the half-normal's 0.60 σ, one the features cannot see at all
the box's own spread ((hi − lo)/√12, 0.29 for an activation) instead of a huge number. The
restriction is centred on the solution û, not on the unconstrained minimiser beyond an active
bound, so at a bound it is an upper bound on the truncated posterior's spread.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import truncnorm

from facejax.fit.frame import FitSettings, prior_residual
from facejax.fit.observe import (
    FIT_CONTROLS,
    NFIT,
    Observer,
    fit_bounds,
    linearization,
    points_3d,
    project_points,
)

SIGMA_FLOOR_PX = 0.3
STD_LIMIT = 0.2  # a control whose standard deviation is above this is not identifiable
RIDGE = 1e-6  # relative to each parameter's diagonal entry of F


@eqx.filter_jit
def feature_jacobian(obs: Observer, u, pose, q) -> tuple[jax.Array, jax.Array]:
    """``(J (n, 2, NFIT + 6) px per unit, uv (n, 2) px)``: the features' Jacobian with respect
    to (u, pose) at the equilibrium ``q`` of ``u``, with the equilibrium's explicit Jacobian
    (no tangent solves), and the features there."""

    def features(theta, z):
        return project_points(obs, theta[NFIT:], points_3d(obs, theta[:NFIT], z))

    theta = jnp.concatenate([u, pose])
    _, dq_du = linearization(obs, u, q)
    j = jax.jacfwd(features)(theta, q)
    j = j.at[..., :NFIT].add(jax.jacfwd(features, argnums=1)(theta, q) @ dq_du.astype(j.dtype))
    return j, features(theta, q)


def fisher_information(jac, weight) -> np.ndarray:
    """((NFIT + 6), (NFIT + 6)) Σ_i c_i J_iᵀ J_i (per σ² = 1 px²) of the Jacobian ``jac``
    (n, 2, NFIT + 6) of :func:`feature_jacobian` and point weights ``weight`` (n,)."""
    j = np.asarray(jac, np.float64)
    return np.einsum("n,nap,naq->pq", np.asarray(weight, np.float64), j, j)


def control_covariance(fisher: np.ndarray, sigma_px: float) -> np.ndarray:
    """(NFIT, NFIT): the control block of σ² F⁻¹ (pose marginalised), with a tiny ridge.

    The ridge is relative to each parameter's own information (F is inverted Jacobi-scaled),
    so it is the same whatever the units: one relative to F's mean diagonal was set by the
    head translation's (~10⁸ px²/m²) and, at ~20 px², hid the weak directions among the
    muscles (buccinator against risorius came out at σ 0.06 instead of 0.66)."""
    f = np.asarray(fisher, np.float64)
    d = np.diag(f)
    # Floored, so that a control the features do not see at all (F_ii = 0) still scales: its
    # σ then comes out huge.
    d = np.maximum(d, max(float(np.mean(d[:NFIT])), 1e-30) * 1e-12)
    s = 1.0 / np.sqrt(d)
    cov = np.linalg.inv(f * np.outer(s, s) + RIDGE * np.eye(len(f))) * np.outer(s, s)
    cov *= sigma_px**2
    return cov[:NFIT, :NFIT]


def residual_sigma(uv_fit, target, weight, dof: int, floor: float = SIGMA_FLOOR_PX) -> float:
    """σ (px): the fit's weighted residual per coordinate, at least ``floor``."""
    e2 = np.sum(np.asarray(weight)[:, None] * (np.asarray(uv_fit) - np.asarray(target)) ** 2)
    n = 2 * float(np.sum(weight)) - dof
    return float(max(np.sqrt(e2 / max(n, 1.0)), floor))


def objective_information(settings: FitSettings, jac, uv_fit, target, weight, u,
                          u_prev) -> np.ndarray:
    """(P, P) the Gauss–Newton Hessian A of the fit's whole cost at ``u`` (see the module
    docstring), per σ² = 1 px²: P = NFIT + 6 with the pose fitted, NFIT with it given.
    ``jac``, ``uv_fit`` from :func:`feature_jacobian`, ``target`` (n, 2) px, ``weight`` (n,),
    ``u_prev`` (NFIT,) the previous frame's controls (its temporal prior)."""
    w = np.asarray(weight, np.float64)
    if settings.robust_px > 0:  # the reweighted least squares' weights ρ'(|e|²)
        e2 = np.sum((np.asarray(uv_fit, np.float64) - np.asarray(target)) ** 2, axis=-1)
        w = w / np.sqrt(1.0 + e2 / settings.robust_px**2)
    a = fisher_information(jac, w)
    jr = np.asarray(_prior_jacobian(settings, jnp.asarray(u), jnp.asarray(u_prev)), np.float64)
    a[:NFIT, :NFIT] += np.sum(weight) * jr.T @ jr
    return a if settings.pose == "joint" else a[:NFIT, :NFIT]


@eqx.filter_jit
def _prior_jacobian(settings: FitSettings, u, u_prev) -> jax.Array:
    return jax.jacfwd(lambda v: prior_residual(settings, v, u_prev))(u)


def bounded_std(mean, std, lo, hi) -> np.ndarray:
    """The standard deviation of N(``mean``, ``std``²) restricted to [``lo``, ``hi``]
    (elementwise): ``std`` well inside, 0.60 ``std`` at a bound, (hi − lo)/√12 when ``std`` is
    much wider than the box."""
    mean, lo, hi = (np.asarray(a, np.float64) for a in (mean, lo, hi))
    # Past 100 box widths the restricted spread is the uniform's to 1e-5, and truncnorm
    # loses its precision.
    s = np.clip(np.asarray(std, np.float64), 1e-12 * (hi - lo), 100.0 * (hi - lo))
    return truncnorm.std((lo - mean) / s, (hi - mean) / s, loc=mean, scale=s)


class FrameUncertainty(NamedTuple):
    """A clip's per-frame uncertainty (:func:`frame_std`)."""

    std: np.ndarray  # (nframe, NFIT) the fit's posterior σ within the bounds (reported)
    feature_std: np.ndarray  # (nframe, NFIT) the features' σ alone (identifiability)
    fisher: np.ndarray  # (nframe, NFIT + 6, NFIT + 6) the features' information, per px²
    sigma: np.ndarray  # (nframe,) px, the feature noise of each frame's residual


def previous_controls(u: np.ndarray, batch_frames: int = 1) -> np.ndarray:
    """(nframe, NFIT): each frame's temporal-prior controls in
    :func:`facejax.fit.frame.fit_frames`, the last answer of the batch before (0 at first)."""
    b = max(1, int(batch_frames))
    start = (np.arange(len(u)) // b) * b
    return np.where((start > 0)[:, None], u[np.maximum(start - 1, 0)], 0.0)


def frame_std(obs: Observer, fit, uv, confidence, settings: FitSettings | None = None,
              floor: float = SIGMA_FLOOR_PX) -> FrameUncertainty:
    """The uncertainty of a :class:`~facejax.fit.frame.FrameFit` made with ``settings``
    (default :class:`~facejax.fit.frame.FitSettings`), each frame at its own solution and
    noise."""
    settings = FitSettings() if settings is None else settings
    dtype = obs.basis.origin.dtype
    lo, hi = fit_bounds()
    u_prev = previous_controls(np.asarray(fit.u), settings.batch_frames)
    stds, feature_stds, fishers, sigmas = [], [], [], []
    for k in range(len(fit.u)):
        u, p, q = (jnp.asarray(a[k], dtype) for a in (fit.u, fit.pose, fit.q))
        jac, uv_fit = feature_jacobian(obs, u, p, q)
        f = fisher_information(jac, confidence[k])
        sigma = residual_sigma(np.asarray(uv_fit), uv[k], confidence[k], NFIT + 6, floor)
        feature_stds.append(np.sqrt(np.clip(np.diag(control_covariance(f, sigma)), 0, None)))
        a = objective_information(settings, jac, uv_fit, uv[k], confidence[k], fit.u[k],
                                  u_prev[k])
        s = np.sqrt(np.clip(np.diag(control_covariance(a, sigma)), 0, None))
        stds.append(bounded_std(np.clip(fit.u[k], lo, hi), s, lo, hi))
        fishers.append(f)
        sigmas.append(sigma)
    return FrameUncertainty(np.stack(stds), np.stack(feature_stds), np.stack(fishers),
                            np.asarray(sigmas))


def identifiability(fisher: np.ndarray, sigma_px: float | np.ndarray = 1.0,
                    std_limit: float = STD_LIMIT, corr_limit: float = 0.9) -> dict:
    """Which controls the features cannot pin down, and which they cannot tell apart.

    ``fisher``: (P, P) or, per frame, (nframe, P, P) per px² (:func:`frame_std`); ``sigma_px``
    the feature noise, one or per frame. Each frame is judged at its own solution, because the
    tissue's stiffening changes what the features see: buccinator and risorius are told apart
    on the neutral face (σ 0.08) and not in a full dimpler (σ 0.65, ρ −0.95), which an average
    of the frames' information hides. Returns ``{"std": {name: median σ_u over the frames},
    "unidentifiable": [names with σ_u > std_limit in at least half the frames],
    "frames_unidentifiable": {name: frames with σ_u > std_limit}, "confused_pairs": [[a, b,
    ρ], ...] with the median |ρ| > corr_limit, "weakest_direction": {name: weight} and
    "condition_number" of the worst-conditioned frame ``weakest_frame``}``.
    """
    fishers = np.asarray(fisher, np.float64).reshape(-1, *np.shape(fisher)[-2:])
    sigmas = np.broadcast_to(np.asarray(sigma_px, np.float64), (len(fishers),))
    covs = np.stack([control_covariance(f, s) for f, s in zip(fishers, sigmas, strict=True)])
    stds = np.sqrt(np.clip(np.diagonal(covs, axis1=1, axis2=2), 0, None))  # (nframe, NFIT)
    corr = np.median(covs / np.maximum(stds[:, :, None] * stds[:, None, :], 1e-300), axis=0)
    std = np.median(stds, axis=0)
    pairs = []
    for i in range(NFIT):
        for j in range(i + 1, NFIT):
            if abs(corr[i, j]) > corr_limit:
                pairs.append([FIT_CONTROLS[i], FIT_CONTROLS[j], round(float(corr[i, j]), 3)])
    pairs.sort(key=lambda p: -abs(p[2]))
    conds, weakest = [], []
    for f in fishers[:, :NFIT, :NFIT]:
        d = np.sqrt(np.maximum(np.diag(f), 1e-300))
        w, v = np.linalg.eigh(f / np.outer(d, d))
        conds.append(w[-1] / max(w[0], 1e-300))
        weakest.append(v[:, 0])
    k = int(np.argmax(conds))
    top = np.argsort(-np.abs(weakest[k]))[:4]
    over = np.sum(stds > std_limit, axis=0)
    return {
        "feature_noise_px": float(np.median(sigmas)),
        "frames": len(fishers),
        "std_limit": std_limit,
        "std": {FIT_CONTROLS[i]: float(std[i]) for i in range(NFIT)},
        "unidentifiable": [FIT_CONTROLS[i] for i in range(NFIT)
                           if 2 * over[i] >= len(fishers)],
        "frames_unidentifiable": {FIT_CONTROLS[i]: int(over[i]) for i in range(NFIT)
                                  if over[i]},
        "confused_pairs": pairs,
        "weakest_frame": k,
        "weakest_direction": {FIT_CONTROLS[i]: round(float(weakest[k][i]), 3) for i in top},
        "condition_number": float(conds[k]),
    }
