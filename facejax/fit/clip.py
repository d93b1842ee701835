"""The fit of a clip: features in, every frame's controls, head pose and uncertainty out.

:func:`fit_clip` is what ``facejax fit``, ``facejax run`` (the fit kind), the demo and the
notebooks call::

    feats = read_features("results/track")          # facejax.fit.io
    fit = fit_clip(feats, FitSettings(max_steps=8))
    fit.controls          # (nframe, ncontrol): activations 0-1, jaw rad (gaze 0)
    fit.std               # (nframe, ncontrol): posterior σ within the bounds
    fit.summary()         # what summary.json holds

Methods: ``gradient`` (the per-frame fit through the simulator, :mod:`facejax.fit.frame`),
``transducer`` (the learned network alone) and ``hybrid`` (the network's prediction refined by
the gradient fit). Mode ``sequence`` then fits the clip's excitations through the dynamic
rollout (:mod:`facejax.fit.sequence`).
"""

from __future__ import annotations

import dataclasses
import time

import jax.numpy as jnp
import numpy as np
from scipy.optimize import lsq_linear

from facejax.config.choices import FIT_METHODS
from facejax.errors import FacejaxError
from facejax.face.build import BuiltFace, MuscleParams, build, reduced_basis
from facejax.face.controls import CONTROL_NAMES
from facejax.face.expressions import ACTION_UNITS, au_controls
from facejax.fit.frame import FitSettings, FrameFit, fit_frames, reprojection_px
from facejax.fit.io import Features, read_truth
from facejax.fit.neutral import neutral_frames, neutral_offsets
from facejax.fit.observe import (
    FIT_INDEX,
    NFIT,
    Observer,
    equilibrium_q,
    make_observer,
    points_3d,
    with_offsets,
    with_window,
)
from facejax.fit.sequence import SequenceFit, fit_sequence
from facejax.fit.uncertainty import STD_LIMIT, FrameUncertainty, frame_std, identifiability
from facejax.render.camera import Camera
from facejax.tissue.lattice import TissueParams
from facejax.transducer.model import Transducer, predict
from facejax.vision.headpose import solve_head_pose
from facejax.vision.points import nominal_camera

FIT_LEVEL = 0  # the fit's default face level: the reduced model of level 0 is the fast path
NOMINAL_FOV_DEG = 30.0  # the camera of features without one; the pose's depth fits the scale
ACTIVATION_PRIOR = 0.5  # prior spread of an activation against a real person's feature noise
NOISE_FLOOR_PX = 0.5  # the least feature noise a real person's tracked points are taken to have


@dataclasses.dataclass
class ClipFit:
    """The fit of a clip (numpy arrays; ``nframe`` fitted frames).

    controls: (nframe, ncontrol) what was recovered (a sequence fit's excitations);
    frame_controls: the per-frame fit's; std, feature_std: (nframe, ncontrol) the posterior σ
    and the features' σ alone; activation: the muscles' activations after their dynamics (a
    sequence fit), else None; truth: a synth clip's (excitations, activations) when known."""

    features: Features
    face: BuiltFace
    observer: Observer
    settings: FitSettings
    method: str
    mode: str
    frames: FrameFit
    sequence: SequenceFit | None
    uncertainty: FrameUncertainty
    identifiability: dict
    times: np.ndarray
    controls: np.ndarray
    frame_controls: np.ndarray
    std: np.ndarray
    feature_std: np.ndarray
    truth: tuple | None
    timings: dict
    neutral: dict | None = None  # the neutral frames and identity offsets (fit.neutral)

    @property
    def nframe(self) -> int:
        return len(self.times)

    @property
    def activation(self) -> np.ndarray | None:
        return None if self.sequence is None else scatter(self.sequence.activation, self.nframe)

    def aus(self) -> tuple[list[str], np.ndarray]:
        """FACS intensities of the per-frame controls (:func:`au_intensities`)."""
        return au_intensities(self.frames.u)

    def summary(self) -> dict:
        """The JSON-able record of the fit (``summary.json`` of ``facejax fit``)."""
        fit, n, truth = self.frames, self.nframe, self.truth
        feats, seen = self.features, self.uncertainty.feature_std
        frame_u = self.frame_controls
        s = {
            "command": "facejax fit", "method": self.method, "mode": self.mode,
            "solver": self.settings.solver.name, "settings": self.settings.to_json(), "frames": n,
            "fps": feats.fps, "points": int(feats.uv.shape[1]), "face": self.face.spec,
            "frame_index": [int(k) for k in feats.frame_index],
            "frames_skipped": list(feats.frames_skipped),
            "reduced_rank": int(self.observer.basis.rank), "fitted_controls": NFIT,
            "window_average_sigma_px": (feats.window_sigma_px if self.observer.stencil
                                        is not None else None),
            "residual_px": [round(float(r), 4) for r in fit.residual_px],
            "mean_residual_px": float(np.mean(fit.residual_px)),
            "converged": [bool(c) for c in fit.converged],
            "frames_not_converged": [int(k) for k in np.flatnonzero(~fit.converged)],
            "iterations": [int(i) for i in fit.iterations],
            "seconds_per_frame": fit.seconds_per_frame,
            "first_frame_s_including_compile": fit.compile_s,
            "feature_noise_px": float(np.median(self.uncertainty.sigma)),
            "unidentifiable": self.identifiability["unidentifiable"],
            "neutral": self.neutral,
            "errors_vs_truth": (fit_errors(frame_u, truth, n, std=seen) if self.sequence is None
                                else fit_errors(self.controls, truth, n, "excitation")),
            "timings_s": {k: round(v, 3) for k, v in self.timings.items()},
        }
        seq = self.sequence
        if seq is not None:
            s["sequence"] = {
                "residual_px": [round(float(r), 4) for r in seq.residual_px],
                "mean_residual_px": float(np.mean(seq.residual_px)),
                "iterations": seq.iterations, "converged": seq.converged,
                "seconds": round(seq.seconds, 3),
                "errors_vs_truth_activation": fit_errors(self.activation, truth, n),
            }
            s["frame_mode"] = {"mean_residual_px": float(np.mean(fit.residual_px)),
                               "errors_vs_truth": fit_errors(frame_u, truth, n, std=seen),
                               "errors_vs_truth_excitation": fit_errors(frame_u, truth, n,
                                                                        "excitation")}
        return s


def scatter(u_fit: np.ndarray, n: int) -> np.ndarray:
    """(n, ncontrol) control vectors of fitted controls (n, NFIT) (gaze 0)."""
    out = np.zeros((n, len(CONTROL_NAMES)))
    out[:, FIT_INDEX] = u_fit[:n]
    return out


def au_intensities(u: np.ndarray) -> tuple[list[str], np.ndarray]:
    """(AU names, (nframe, nAU) intensities in [0, 1]): bounded non-negative least squares of
    the fitted controls (nframe, NFIT) on the AU → control matrix."""
    names = list(ACTION_UNITS)
    a = np.stack([au_controls({n: 1.0}, clip=False)[FIT_INDEX] for n in names], 1)
    out = np.stack([lsq_linear(a, row, bounds=(0.0, 1.0)).x for row in u])
    return names, out


def fit_errors(full_u, truth, nframe, against: str = "activation", std=None) -> dict:
    """Recovered-vs-true RMSE (all controls but gaze) against a synth clip's truth: the
    muscles' activations (what the tissue saw; per-frame fits recover these) or their
    excitations (the controls; sequence fits recover these). With ``std`` (nframe, NFIT), the
    fit's standard deviations, also over the frames and muscles where it is at most
    :data:`~facejax.fit.uncertainty.STD_LIMIT` (the ones the features identify)."""
    if truth is None:
        return {}
    exc, act = truth
    n = min(nframe, len(exc))
    true = exc[:n].copy()
    if act is not None and against == "activation":
        true[:, : act.shape[1]] = act[:n]
    d = full_u[:n, FIT_INDEX] - true[:, FIT_INDEX]
    dm = d[:, :35]
    out = {"rmse_activation": float(np.sqrt(np.mean(dm**2))),
           "rmse_controls": float(np.sqrt(np.mean(d**2))),
           "max_abs_error_activation": float(np.abs(dm).max()),
           "jaw_rmse_rad": float(np.sqrt(np.mean(d[:, 35] ** 2))),
           "against": against}
    if std is not None:
        seen = np.asarray(std)[:n, :35] <= STD_LIMIT
        out["rmse_activation_identifiable"] = (float(np.sqrt(np.mean(dm[seen] ** 2)))
                                               if seen.any() else float("nan"))
        out["identifiable_share"] = float(np.mean(seen))
    return out


def features_camera(feats: Features) -> Camera:
    """The features' camera, or a nominal pinhole from their image size."""
    if feats.camera is not None:
        return feats.camera
    return nominal_camera(feats.width, feats.height, NOMINAL_FOV_DEG)


def fit_face_spec(feats: Features, face: dict | None = None) -> dict:
    """The face a clip is fitted on: ``face`` (a spec) when given, else the tracker's face,
    else the generic face at :data:`FIT_LEVEL`."""
    if face is not None:
        return dict(face)
    return dict(feats.face) if feats.face else {"level": FIT_LEVEL}


def initial_poses(obs: Observer, uv, conf, pose0) -> np.ndarray:
    """Head poses by PnP on the neutral model's points where ``pose0`` has none (nframe, 6)."""
    dtype = obs.basis.origin.dtype
    p3 = np.asarray(points_3d(obs, jnp.zeros(NFIT, dtype), jnp.zeros(obs.basis.rank, dtype)),
                    np.float64)
    out = np.zeros((len(uv), 6))
    for k in range(len(uv)):
        if pose0 is not None and np.all(np.isfinite(pose0[k])):
            out[k] = pose0[k]
            continue
        out[k] = solve_head_pose(uv[k], p3, obs.camera, confidence=conf[k]).pose
    return out


def transducer_frames(obs: Observer, u0, pose0, uv, conf) -> FrameFit:
    """A :class:`FrameFit` of a transducer's prediction alone (the residuals of its controls)."""
    dtype = obs.basis.origin.dtype
    qs, res = [], []
    t = time.perf_counter()
    for k in range(len(u0)):
        u = jnp.asarray(u0[k], dtype)
        q = equilibrium_q(obs, u)
        qs.append(np.asarray(q))
        res.append(float(reprojection_px(obs, u, jnp.asarray(pose0[k], dtype), q,
                                         jnp.asarray(uv[k], dtype), jnp.asarray(conf[k], dtype))))
    n = len(u0)
    return FrameFit(u=np.asarray(u0), pose=np.asarray(pose0), q=np.stack(qs),
                    residual_px=np.asarray(res), converged=np.ones(n, bool),
                    iterations=np.zeros(n, np.int64),
                    seconds=np.full(n, (time.perf_counter() - t) / n))


def noise_aware_priors(settings: FitSettings, noise_px: float, confidence) -> FitSettings:
    """``settings`` with the activation priors at least those of a Gaussian prior of spread
    :data:`ACTIVATION_PRIOR` against feature noise ``noise_px`` (floored at
    :data:`NOISE_FLOOR_PX`): the cost is a mean over the points, so a control that moves the
    points by less than their noise gains less than the prior costs. On rendered clips the
    noise is small and the configured weights hold."""
    sigma = max(float(noise_px), NOISE_FLOOR_PX)
    points = max(float(np.median(np.sum(np.asarray(confidence) > 0, axis=1))), 1.0)
    weight = sigma**2 / (points * ACTIVATION_PRIOR**2)
    return dataclasses.replace(settings, l2_weight=max(settings.l2_weight, weight),
                               sparsity_weight=max(settings.sparsity_weight, weight))


def _personal_neutral(obs: Observer, feats: Features, pose0, neutral):
    """The observer with the person's identity offsets, the head poses re-solved with them,
    and the figures for the summary."""
    index = feats.frame_index
    if neutral == "auto":
        rows = neutral_frames(obs, feats.uv, feats.confidence, feats.ids)
    else:
        hit = np.flatnonzero(index == int(neutral))
        if not len(hit):
            raise FacejaxError(f"--neutral-frame {neutral}: not a fitted frame (frames "
                               f"{int(index[0])}-{int(index[-1])}, without "
                               f"{list(feats.frames_skipped)})")
        rows = hit
    offsets, _, residual = neutral_offsets(obs, feats.uv[rows], feats.confidence[rows],
                                           pose0[rows])
    obs = with_offsets(obs, offsets)
    pose0 = initial_poses(obs, feats.uv, feats.confidence, None)
    size = np.linalg.norm(offsets, axis=1) * 1e3
    return obs, pose0, {"frames": [int(index[r]) for r in rows],
                        "chosen": "auto" if neutral == "auto" else "given",
                        "offset_mm_median": round(float(np.median(size)), 3),
                        "offset_mm_max": round(float(size.max()), 3),
                        "residual_px": round(residual, 3)}


def fit_clip(feats: Features, settings: FitSettings | None = None, method: str = "gradient",
             mode: str = "frame", transducer: Transducer | None = None,
             face: dict | None = None, max_frames: int | None = None,
             tissue: TissueParams | None = None, muscles: MuscleParams | None = None,
             neutral: str | int = "auto", progress=None) -> ClipFit:
    """Fit a clip's features.

    Args:
      feats: the tracked features (:func:`facejax.fit.io.read_features`).
      settings: the fit's options (default :class:`FitSettings`).
      method: ``gradient``, ``transducer`` or ``hybrid`` (the last two need ``transducer``).
      mode: ``frame`` (quasi-static per frame) or ``sequence`` (then through the rollout).
      face: the face spec to fit on (default: the tracker's face, else the generic level 0).
      max_frames: fit only the first frames.
      tissue, muscles: the face model's options (the defaults when None): give the ones a
        synthetic clip was made with, so that the fit's model is the clip's.
      neutral: the person's identity offsets (:mod:`facejax.fit.neutral`) from the clip's
        neutral frames: ``"auto"`` (for a real person's features: not for a synthetic clip of
        the model's own face), ``"off"``, or the video frame number of the neutral frame.
      progress: a rich-``Progress``-like object for the stages (none when None).
    """
    settings = FitSettings() if settings is None else settings
    if method not in FIT_METHODS:
        raise FacejaxError(f"fit method: expected one of {', '.join(FIT_METHODS)}, got "
                           f"{method!r}")
    if method != "gradient" and transducer is None:
        raise FacejaxError(f"--method {method} needs --transducer DIR (a trained transducer)")
    if mode not in ("frame", "sequence"):
        raise FacejaxError(f"fit mode: expected frame or sequence, got {mode!r}")
    timings: dict[str, float] = {}
    n = len(feats.uv) if max_frames is None else min(len(feats.uv), max_frames)
    if n < 1:
        raise FacejaxError("--max-frames must be at least 1")
    feats = dataclasses.replace(feats, uv=feats.uv[:n], confidence=feats.confidence[:n],
                                head_pose=None if feats.head_pose is None
                                else feats.head_pose[:n], frames=feats.frame_index[:n])
    uv, conf = feats.uv, feats.confidence
    t = time.perf_counter()
    b = build(fit_face_spec(feats, face), tissue, muscles)
    task = None if progress is None else progress.add_task(
        "reduced basis (cached after the first run)", total=None)
    rb = reduced_basis(b, None if task is None else lambda: progress.advance(task))
    if task is not None:
        progress.update(task, total=1, completed=1)
    obs = make_observer(b.model, rb, features_camera(feats), feats.vertices, b.face.nvert)
    timings["model_s"] = time.perf_counter() - t
    pose0 = feats.head_pose
    if pose0 is None or not np.all(np.isfinite(pose0)):
        pose0 = initial_poses(obs, uv, conf, pose0)
    if settings.window_average and feats.window_sigma_px:
        obs = with_window(obs, b.face.faces, pose0[0], feats.window_sigma_px)
    neutral_info = None
    if neutral != "off" and (neutral != "auto" or feats.real_person):
        t = time.perf_counter()
        obs, pose0, neutral_info = _personal_neutral(obs, feats, pose0, neutral)
        settings = noise_aware_priors(settings, neutral_info["residual_px"], conf)
        neutral_info["prior_weights"] = {"l2_weight": settings.l2_weight,
                                         "sparsity_weight": settings.sparsity_weight}
        timings["neutral_s"] = time.perf_counter() - t
    u0 = None
    if method in ("transducer", "hybrid"):
        t = time.perf_counter()
        u0 = np.asarray(predict(transducer, obs, uv, pose0), np.float64)
        timings["transducer_s"] = time.perf_counter() - t
    task = None if progress is None else progress.add_task(f"fitting ({settings.solver})",
                                                           total=n)
    t = time.perf_counter()
    if method == "transducer":
        fit = transducer_frames(obs, u0, pose0, uv, conf)
    else:
        fit = fit_frames(obs, uv, conf, pose0, settings, u0=u0,
                         on_frame=None if task is None else lambda k: progress.advance(task, k))
    if task is not None:
        progress.update(task, completed=n)
    timings["fit_s"] = time.perf_counter() - t
    seq = None
    if mode == "sequence":
        task = None if progress is None else progress.add_task(
            "sequence fit through the rollout", total=None)
        seq = fit_sequence(obs, uv, conf, fit.pose, fit, feats.fps, settings,
                           max_steps=settings.sequence_steps)
        if task is not None:
            progress.update(task, total=1, completed=1)
        timings["sequence_s"] = seq.seconds
    t = time.perf_counter()
    unc = frame_std(obs, fit, uv, conf, settings)
    ident = identifiability(unc.fisher, unc.sigma)
    timings["uncertainty_s"] = time.perf_counter() - t
    frame_u = scatter(fit.u, n)
    full_std, full_feature_std = np.zeros_like(frame_u), np.zeros_like(frame_u)
    full_std[:, FIT_INDEX] = unc.std
    full_feature_std[:, FIT_INDEX] = unc.feature_std
    video = feats.video if feats.video is not None and feats.video.is_file() else None
    truth = read_truth(feats.clip_folder or (video.parent if video else None),
                       feats.frame_index)
    return ClipFit(features=feats, face=b, observer=obs, settings=settings, method=method,
                   neutral=neutral_info,
                   mode=mode, frames=fit, sequence=seq, uncertainty=unc, identifiability=ident,
                   times=feats.frame_index / feats.fps, frame_controls=frame_u,
                   controls=frame_u if seq is None else scatter(seq.excitation, n),
                   std=full_std, feature_std=full_feature_std, truth=truth, timings=timings)
