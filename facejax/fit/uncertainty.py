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
STD_LIMIT = 0.2  # a control whose standard deviation is above this is not identifiable
RIDGE = 1e-6  # relative to each parameter's diagonal entry of F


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


@eqx.filter_jit
def _at_solution(obs: Observer, u, pose, q, weight):
    return fisher_information(obs, u, pose, q, weight), project_points(obs, pose,
                                                                       points_3d(obs, u, q))


def frame_std(obs: Observer, fit, uv, confidence, floor: float = SIGMA_FLOOR_PX):
    """(std (nframe, NFIT), Fisher (nframe, NFIT + 6, NFIT + 6) per px², sigma (nframe,) px)
    of a :class:`~facejax.fit.frame.FrameFit`, each frame at its own solution and noise."""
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
    return np.stack(stds), np.stack(fishers), np.asarray(sigmas)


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
