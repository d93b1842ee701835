"""Uncertainty and identifiability of fitted controls from the Gauss–Newton Hessian.

With feature errors independent, Gaussian, of standard deviation σ/√c_i px for a point of
confidence c_i, the Fisher information of (u, pose) at the solution is

    F = Σ_i c_i J_iᵀ J_i / σ²,     J_i = ∂uv_i/∂(u, pose)  (2 × (NFIT + 6))

and the Laplace approximation of the posterior covariance is F⁻¹ (pose marginalised by taking
the control block of the inverse). σ is estimated from the fit's own residual,
σ² = Σ c_i ‖e_i‖² / (2 Σ c_i − dof), floored at ``sigma_floor_px`` so that a noise-free fit still
reports the spread one tracking noise level would give. A tiny ridge (the regularisers' scale)
keeps F invertible where the features cannot see a control at all; such a control's standard
deviation is then large, and :func:`identifiability` names it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.fit.observe import (
    FIT_CONTROLS,
    NFIT,
    Observer,
    linearization,
    points_3d,
    project_points,
)

SIGMA_FLOOR_PX = 0.3
RIDGE = 1e-6  # relative to the mean diagonal of F


@eqx.filter_jit
def fisher_information(obs: Observer, u, pose, q, weight) -> jax.Array:
    """((NFIT + 6), (NFIT + 6)) Σ_i c_i J_iᵀ J_i (px⁻² per σ² = 1 px²) at the equilibrium
    ``q`` of ``u``, with the equilibrium's explicit Jacobian (no tangent solves)."""

    def features(theta, z):
        return project_points(obs, theta[NFIT:], points_3d(obs, theta[:NFIT], z))

    theta = jnp.concatenate([u, pose])
    _, dq_du = linearization(obs, u, q)
    j = jax.jacfwd(features)(theta, q)  # (n, 2, NFIT + 6)
    j = j.at[..., :NFIT].add(jax.jacfwd(features, argnums=1)(theta, q) @ dq_du.astype(j.dtype))
    return jnp.einsum("n,nap,naq->pq", weight, j, j)


def control_covariance(fisher: np.ndarray, sigma_px: float) -> np.ndarray:
    """(NFIT, NFIT): the control block of σ² F⁻¹ (pose marginalised), with a tiny ridge."""
    f = np.asarray(fisher, np.float64)
    ridge = RIDGE * max(float(np.mean(np.diag(f))), 1e-30)
    cov = np.linalg.inv(f + ridge * np.eye(len(f))) * sigma_px**2
    return cov[:NFIT, :NFIT]


def residual_sigma(uv_fit, target, weight, dof: int, floor: float = SIGMA_FLOOR_PX) -> float:
    """σ (px): the fit's weighted residual per coordinate, at least ``floor``."""
    e2 = np.sum(np.asarray(weight)[:, None] * (np.asarray(uv_fit) - np.asarray(target)) ** 2)
    n = 2 * float(np.sum(weight)) - dof
    return float(max(np.sqrt(e2 / max(n, 1.0)), floor))


@eqx.filter_jit
def _at_solution(obs: Observer, u, pose, q, weight):
    return fisher_information(obs, u, pose, q, weight), project_points(obs, pose,
                                                                       points_3d(obs, u, q))


def frame_std(obs: Observer, fit, uv, confidence, floor: float = SIGMA_FLOOR_PX):
    """(std (nframe, NFIT), mean Fisher (NFIT + 6, NFIT + 6) per px², sigma (nframe,)) of a
    :class:`~facejax.fit.frame.FrameFit`."""
    dtype = obs.basis.origin.dtype
    stds, fishers, sigmas = [], [], []
    for k in range(len(fit.u)):
        u, p, q = (jnp.asarray(a[k], dtype) for a in (fit.u, fit.pose, fit.q))
        f, uv_fit = _at_solution(obs, u, p, q, jnp.asarray(confidence[k], dtype))
        f = np.asarray(f, np.float64)
        sigma = residual_sigma(np.asarray(uv_fit), uv[k], confidence[k], NFIT + 6, floor)
        stds.append(np.sqrt(np.clip(np.diag(control_covariance(f, sigma)), 0, None)))
        fishers.append(f)
        sigmas.append(sigma)
    return np.stack(stds), np.mean(fishers, axis=0), np.asarray(sigmas)


def identifiability(fisher: np.ndarray, sigma_px: float = 1.0, std_limit: float = 0.2,
                    corr_limit: float = 0.9) -> dict:
    """Which controls the features cannot pin down, and which they cannot tell apart.

    Returns ``{"std": {name: σ_u}, "unidentifiable": [names with σ_u > std_limit],
    "confused_pairs": [[a, b, ρ], ...] with |ρ| > corr_limit, "weakest_direction": {name:
    weight}}`` at feature noise ``sigma_px``.
    """
    cov = control_covariance(fisher, sigma_px)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    corr = cov / np.maximum(np.outer(std, std), 1e-300)
    pairs = []
    for i in range(NFIT):
        for j in range(i + 1, NFIT):
            if abs(corr[i, j]) > corr_limit:
                pairs.append([FIT_CONTROLS[i], FIT_CONTROLS[j], round(float(corr[i, j]), 3)])
    pairs.sort(key=lambda p: -abs(p[2]))
    f = np.asarray(fisher, np.float64)[:NFIT, :NFIT]
    d = np.sqrt(np.maximum(np.diag(f), 1e-300))
    w, v = np.linalg.eigh(f / np.outer(d, d))
    weak = v[:, 0]
    top = np.argsort(-np.abs(weak))[:4]
    return {
        "feature_noise_px": float(sigma_px),
        "std": {FIT_CONTROLS[i]: float(std[i]) for i in range(NFIT)},
        "unidentifiable": [FIT_CONTROLS[i] for i in range(NFIT) if std[i] > std_limit],
        "confused_pairs": pairs,
        "weakest_direction": {FIT_CONTROLS[i]: round(float(weak[i]), 3) for i in top},
        "condition_number": float(w[-1] / max(w[0], 1e-300)),
    }
