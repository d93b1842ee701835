"""Transducer vs gradient vs hybrid fitting, in and out of the training distribution.

Conditions (:data:`CONDITIONS`), each a small set of synthetic clips with ground truth:

  in_distribution   the training generator (sampler, pose range, noise), another seed
  unseen_au_pairs   AU combinations never drawn in training (HELDOUT_AU_PAIRS)
  other_face        the generic face scaled anisotropically (x 1.08, y 0.93): another shape
  wide_pose         head rotations over 2.5 x the training range
  more_noise        4 x the training feature noise

A clip interpolates between keyframe controls and head poses drawn from the condition
(``steps`` frames per segment), its features are solved by the generator's BFGS equilibrium
warm-started along the clip (60 iterations) and noised. Methods:

  transducer   :func:`facejax.transducer.predict` with the clip's true head pose
  gradient     :func:`facejax.fit.frame.fit_frames` (the [fit] section), started from the
               true pose and, per frame, the previous frame's solution
  hybrid       the same fit started from the transducer's prediction (``u0``)
  truth        the true controls (the residual floor: the noise)

Metrics per (condition, method): activation RMSE over the 35 muscles, RMSE of all 38 controls
in units of their range, the reprojection residual (mean point distance in px between the
observed features and those of the method's controls and pose, all re-observed with one
accurate solver) and the wall time per frame (compilation excluded). The transducer is also
scored on ``samples`` extra frames per condition (rows ``transducer_many``); the
transducer / gradient ratios use the same frames.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from facejax.atomic import atomic_path, write_json, write_text
from facejax.config.choices import COMPARE_CONDITIONS, COMPARE_METHODS, FIT_METHODS
from facejax.errors import FacejaxError
from facejax.face.build import MuscleParams, build, face_mesh
from facejax.face.reduced import with_stiffness
from facejax.fit.frame import FitSettings, fit_frames
from facejax.fit.observe import Observer, fit_bounds
from facejax.plotting import pyplot
from facejax.tissue.lattice import TissueParams
from facejax.transducer.data import GeneratorConfig, generate_dataset
from facejax.transducer.features import neutral_jit
from facejax.transducer.model import check_points, load_transducer, predict
from facejax.transducer.pipeline import build_observer, train_into
from facejax.transducer.sampling import sample_controls, sample_poses
from facejax.transducer.solve import (
    BFGSSolver,
    neutral_stiffness_inv,
    observe_clips,
    points_batch,
    project_batch,
)

CONDITIONS = COMPARE_CONDITIONS
OOD = CONDITIONS[1:]
FACE_SCALE = (1.08, 0.93, 1.0)
WIDE_POSE_FACTOR = 2.5
NOISE_FACTOR = 4.0
TEST_SEED_OFFSET = 1000  # the test sets' seed: experiment.seed + this (+ condition index)
NMUSCLE = 35


@dataclasses.dataclass(frozen=True)
class CompareSettings:
    """frames: fitted frames per condition (``clips`` clips); samples: extra transducer-only
    frames per condition; steps: frames per keyframe segment; conditions: which to run."""

    frames: int = 12
    clips: int = 1
    samples: int = 48
    steps: int = 3
    conditions: tuple[str, ...] = CONDITIONS
    methods: tuple[str, ...] = COMPARE_METHODS

    def __post_init__(self):
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad:
            raise FacejaxError(f"compare: unknown condition {bad[0]!r}; expected "
                               f"{', '.join(CONDITIONS)}")
        badm = [m for m in self.methods if m not in FIT_METHODS]
        if badm:
            raise FacejaxError(f"compare: unknown method {badm[0]!r}; expected transducer, "
                               "gradient, hybrid")
        if self.frames < 1 or self.clips < 1 or self.samples < 0 or self.steps < 1:
            raise FacejaxError("compare: frames, clips and steps must be >= 1, samples >= 0")

    @classmethod
    def from_config(cls, compare) -> CompareSettings:
        """From the ``[compare]`` section (:class:`facejax.config.CompareConfig`)."""
        return cls(**{f.name: getattr(compare, f.name) for f in dataclasses.fields(cls)})


# ----------------------------------------------------------------------------- test data


def scaled_observer(cfg, obs, scale=FACE_SCALE):
    """The observer of the config's face scaled by ``scale`` (x, y, z) about the hinge-axis
    midpoint: same topology and feature vertices, its own lattice and muscles, and the
    generic basis mapped by the same scaling (re-orthonormalised) around its own rest state."""
    S = np.asarray(scale, float)
    face = face_mesh(cfg.face.spec())
    face = dataclasses.replace(face, vertices=face.vertices * S, hinge=face.hinge * S,
                               name=f"{face.name} scaled {tuple(scale)}")
    dtype = np.asarray(obs.basis.origin).dtype
    model = build(face, TissueParams.from_config(cfg.tissue),
                  MuscleParams.from_config(cfg.muscles), dtype).model
    rb = obs.basis
    sag = (np.asarray(rb.origin) - np.asarray(obs.model.rest)) * S
    origin = jnp.asarray(np.asarray(model.rest) + sag, dtype)
    r = rb.rank
    modes = (np.asarray(rb.basis, np.float64) * S[None, :, None]).reshape(-1, r)
    qm, _ = np.linalg.qr(modes)
    basis = jnp.asarray(qm.reshape(model.nfree, 3, r), dtype)
    rb2 = with_stiffness(model, origin, basis, jnp.asarray(rb.singular, dtype))
    return Observer(model, rb2, obs.camera, obs.vertices), face


def condition_generator(cfg, condition: str, index: int):
    """The :class:`~facejax.transducer.data.GeneratorConfig` of a condition's frames."""
    t = cfg.transducer
    g = GeneratorConfig(samples=1, sampler=t.sampler, pose_range_deg=t.pose_range_deg,
                        feature_noise_px=t.feature_noise_px,
                        seed=cfg.experiment.seed + TEST_SEED_OFFSET + index, iterations=60,
                        tol=1e-7)
    if condition == "unseen_au_pairs":
        g = dataclasses.replace(g, sampler="au_heldout")
    elif condition == "wide_pose":
        g = dataclasses.replace(g, pose_range_deg=min(85.0, WIDE_POSE_FACTOR * t.pose_range_deg))
    elif condition == "more_noise":
        g = dataclasses.replace(g, feature_noise_px=NOISE_FACTOR * max(t.feature_noise_px, 0.25))
    return g


def make_clips(obs, gen, nclip: int, nframe: int, steps: int):
    """``(u (N, NFIT), pose (N, 6), uv (N, n, 2), uv_clean)``: ``nclip`` clips of ``nframe``
    frames through keyframes of ``gen``'s sampler and pose range (linear in controls and pose,
    ``steps`` frames per segment), features by the warm-started BFGS equilibrium."""
    nkey = -(-nframe // steps) + 1
    rng = np.random.default_rng([gen.seed, 11])
    key_u = sample_controls(rng, nclip * nkey, gen.sampler).reshape(nclip, nkey, -1)
    key_p = sample_poses(rng, nclip * nkey, gen.pose_range_deg,
                         gen.translation_m).reshape(nclip, nkey, 6)
    s = (np.arange(nframe) / steps)
    k0 = np.floor(s).astype(int)
    w = (s - k0)[None, :, None]
    u = key_u[:, k0] * (1 - w) + key_u[:, k0 + 1] * w
    pose = key_p[:, k0] * (1 - w) + key_p[:, k0 + 1] * w
    dtype = np.asarray(obs.basis.origin).dtype
    uv, _, _ = observe_clips(obs, neutral_stiffness_inv(obs), jnp.asarray(u, dtype),
                             jnp.asarray(pose, dtype), BFGSSolver(gen.iterations, gen.tol), True)
    uv = np.asarray(uv, np.float64).reshape(nclip * nframe, -1, 2)
    noise = np.random.default_rng([gen.seed, 12]).normal(0.0, gen.feature_noise_px, uv.shape)
    return (u.reshape(nclip * nframe, -1), pose.reshape(nclip * nframe, 6), uv + noise, uv)


def reobserve(obs, u, pose) -> np.ndarray:
    """(N, n, 2) px features of controls ``u`` (N, NFIT) at poses ``pose`` (N, 6), by the
    accurate BFGS equilibrium (the same for every method's answer)."""
    dtype = np.asarray(obs.basis.origin).dtype
    kinv = neutral_stiffness_inv(obs)
    pts, _, _ = points_batch(obs, kinv, jnp.asarray(u, dtype), BFGSSolver(60, 1e-7))
    return np.asarray(project_batch(obs, jnp.asarray(pose, dtype), pts), np.float64)


def scores(obs, u_true, u, pose, uv_obs) -> dict:
    lo, hi = fit_bounds()
    err = np.asarray(u) - u_true
    res = np.linalg.norm(reobserve(obs, u, pose) - uv_obs, axis=-1).mean(-1)
    return {"rmse_muscles": float(np.sqrt(np.mean(err[:, :NMUSCLE] ** 2))),
            "rmse_scaled": float(np.sqrt(np.mean((err / (hi - lo)) ** 2))),
            "residual_px": float(np.mean(res))}


# ----------------------------------------------------------------------------- methods


def run_transducer(tr, obs, uv, pose):
    """``(u, seconds per frame)``: batch prediction, timed after one warm-up call."""
    ref = neutral_jit(obs)
    predict(tr, obs, uv, pose, ref=ref)
    t = time.perf_counter()
    u = predict(tr, obs, uv, pose, ref=ref)
    return u, (time.perf_counter() - t) / len(uv)


def transducer_latency(tr, obs, uv, pose, repeat: int = 5) -> float:
    """Seconds for one frame alone (the median of ``repeat``), compilation excluded."""
    ref = neutral_jit(obs)
    predict(tr, obs, uv[:1], pose[:1], ref=ref)
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        predict(tr, obs, uv[:1], pose[:1], ref=ref)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def run_gradient(obs, uv, pose, settings, u0=None):
    """``(u, pose, seconds per frame, converged share, iterations)`` of fit_frames."""
    ff = fit_frames(obs, uv, np.ones(uv.shape[:2]), pose, settings=settings, u0=u0)
    sec = np.asarray(ff.seconds, float)
    return (np.asarray(ff.u), np.asarray(ff.pose), float(np.mean(sec)),
            float(np.mean(ff.converged)), float(np.mean(ff.iterations)), float(ff.compile_s))


# ----------------------------------------------------------------------------- experiment


def trained_transducer(cfg, obs, out: Path, progress):
    """``fit.transducer`` when set, else one trained now into ``out/transducer``."""
    if cfg.fit.transducer is not None:
        tr = load_transducer(cfg.fit.transducer)
        check_points(tr, obs)
        return tr, {"transducer": str(cfg.fit.transducer)}
    folder = out / "transducer"
    folder.mkdir(parents=True, exist_ok=True)
    m = train_into(folder, cfg, progress, "compare")
    return load_transducer(folder), {"transducer": "transducer/", "training": {
        k: m[k] for k in ("samples", "best_epoch", "best_val_loss", "val_rmse_muscles")},
        "training_timings_s": m["timings_s"]}


def compare_into(out: Path, cfg, progress=None, settings: CompareSettings | None = None
                 ) -> dict:
    """Run the comparison of the module docstring into the existing folder ``out``: the
    transducer (trained unless ``fit.transducer``), comparison.csv, comparison.md,
    comparison.png, summary.json. ``settings`` default: ``cfg.compare``'s. Returns the
    metrics."""
    settings = CompareSettings.from_config(cfg.compare) if settings is None else settings
    t_all = time.perf_counter()
    timings = {}
    _, obs = build_observer(cfg, progress, description="compare")
    tr, info = trained_transducer(cfg, obs, out, progress)
    fit = FitSettings.from_config(cfg.fit)
    rows = []
    task = progress.add_task("compare: conditions", total=len(settings.conditions)) \
        if progress is not None else None
    nfit = settings.frames
    for cond in settings.conditions:
        t = time.perf_counter()
        o = obs
        if cond == "other_face":
            o, _ = scaled_observer(cfg, obs)
        gen = condition_generator(cfg, cond, CONDITIONS.index(cond))
        per_clip = -(-nfit // settings.clips)
        u, pose, uv, _ = make_clips(o, gen, settings.clips, per_clip, settings.steps)
        u, pose, uv = u[:nfit], pose[:nfit], uv[:nfit]
        base = {"condition": cond, "frames": len(u), "pose_range_deg": gen.pose_range_deg,
                "noise_px": gen.feature_noise_px, "sampler": gen.sampler}
        rows.append({**base, "method": "truth", **scores(o, u, u, pose, uv),
                     "seconds_per_frame": 0.0})
        ut, sec_t = run_transducer(tr, o, uv, pose)
        if "transducer" in settings.methods or "hybrid" in settings.methods:
            rows.append({**base, "method": "transducer", **scores(o, u, ut, pose, uv),
                         "seconds_per_frame": sec_t})
        for method in ("gradient", "hybrid"):
            if method not in settings.methods:
                continue
            ug, pg, sec, conv, iters, comp = run_gradient(
                o, uv, pose, fit, ut if method == "hybrid" else None)
            if method == "hybrid":
                sec += sec_t
            rows.append({**base, "method": method, **scores(o, u, ug, pg, uv),
                         "seconds_per_frame": sec, "converged": conv, "iterations": iters})
        if settings.samples > 0:
            ds = generate_dataset(o, dataclasses.replace(
                gen, samples=settings.samples, views=1, iterations=40, tol=1e-6,
                seed=gen.seed + 500))
            ok = ds.valid()
            um, sec_m = run_transducer(tr, o, ds.uv[ok], ds.pose[ok])
            rows.append({"condition": cond, "frames": int(ok.sum()),
                         "pose_range_deg": gen.pose_range_deg, "noise_px": gen.feature_noise_px,
                         "sampler": gen.sampler, "method": "transducer_many",
                         **scores(o, ds.u[ok], um, ds.pose[ok], ds.uv[ok]),
                         "seconds_per_frame": sec_m})
        timings[f"{cond}_s"] = time.perf_counter() - t
        if task is not None:
            progress.advance(task)
    latency = transducer_latency(tr, obs, uv, pose)
    metrics = summarise(rows, latency)
    write_text(out / "comparison.csv", table_csv(rows))
    write_text(out / "comparison.md", table_md(rows, metrics, cfg, settings))
    if cfg.output.plots:
        plot(out / "comparison.png", rows, settings, cfg.output.dpi)
    timings["total_s"] = time.perf_counter() - t_all
    write_json(out / "summary.json", {**metrics, **info, "settings": dataclasses.asdict(settings),
                                      "fit": dataclasses.asdict(fit), "rows": rows,
                                      "timings_s": timings})
    return {**metrics, "timings_s": timings}


def _get(rows, cond, method, key):
    for r in rows:
        if r["condition"] == cond and r["method"] == method:
            return r.get(key)
    return None


def summarise(rows, latency: float) -> dict:
    """RMSE ratios transducer / gradient (in-distribution and pooled out-of-distribution, on
    the fitted frames), the transducer's time per frame, and who wins each condition."""
    conds = list(dict.fromkeys(r["condition"] for r in rows))
    out = {"transducer_seconds_per_frame_batched": None,
           "transducer_seconds_per_frame_single": latency, "winners": {}}
    ratios = {}
    for c in conds:
        t, g = _get(rows, c, "transducer", "rmse_muscles"), _get(rows, c, "gradient",
                                                                  "rmse_muscles")
        if t is not None and g:
            ratios[c] = t / g
        cand = [m for m in ("transducer", "gradient", "hybrid")
                if _get(rows, c, m, "rmse_muscles") is not None]
        if cand:
            out["winners"][c] = {
                k: min(cand, key=lambda m, k=k: _get(rows, c, m, k))
                for k in ("rmse_muscles", "residual_px", "seconds_per_frame")}
    many = [r["seconds_per_frame"] for r in rows if r["method"] == "transducer_many"]
    out["transducer_seconds_per_frame_batched"] = float(np.median(many)) if many else None
    out["rmse_ratio_transducer_gradient"] = ratios
    if "in_distribution" in ratios:
        out["rmse_ratio_in_distribution"] = ratios["in_distribution"]
    ood = [ratios[c] for c in OOD if c in ratios]
    if ood:
        out["rmse_ratio_out_of_distribution"] = float(np.exp(np.mean(np.log(ood))))
    return out


COLUMNS = ("condition", "method", "frames", "rmse_muscles", "rmse_scaled", "residual_px",
           "seconds_per_frame", "converged", "iterations", "pose_range_deg", "noise_px",
           "sampler")


def table_csv(rows) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def _fmt(v, digits=3):
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def table_md(rows, metrics, cfg, settings) -> str:
    lines = ["# Transducer vs gradient vs hybrid", "",
             f"Face level {cfg.face.level}, camera {cfg.camera.width}x{cfg.camera.height}; "
             f"fit: {cfg.fit.solver}, max_steps {cfg.fit.max_steps}, pose {cfg.fit.pose}; "
             f"{settings.frames} fitted frames per condition (transducer_many: "
             f"{settings.samples} extra frames, transducer only). RMSE of muscle activations "
             "(0-1); scaled: all 38 controls / range; residual: mean point distance, px; "
             "truth: the noise floor.", "",
             "| condition | method | frames | RMSE muscles | RMSE scaled | residual px | "
             "s / frame | converged | iterations |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k)) for k in (
            "condition", "method", "frames", "rmse_muscles", "rmse_scaled", "residual_px",
            "seconds_per_frame", "converged", "iterations")) + " |")
    lines += ["", "## Where each method wins", ""]
    for c, w in metrics["winners"].items():
        lines.append(f"- **{c}**: lowest activation error: {w['rmse_muscles']}; lowest "
                     f"reprojection residual: {w['residual_px']}; fastest: "
                     f"{w['seconds_per_frame']}.")
    r_in = metrics.get("rmse_ratio_in_distribution")
    t1 = metrics["transducer_seconds_per_frame_single"]
    tb = metrics["transducer_seconds_per_frame_batched"]
    r_out = metrics.get("rmse_ratio_out_of_distribution")
    lines += ["", f"RMSE ratio transducer / gradient: in-distribution {_fmt(r_in)}, "
                  f"out-of-distribution (geometric mean over the OOD conditions) "
                  f"{_fmt(r_out)} (below 1: the transducer is closer to the truth). "
                  f"Transducer time per frame: {_fmt(t1)} s alone, {_fmt(tb)} s batched.",
              ""]
    return "\n".join(lines)


def plot(path, rows, settings, dpi: int = 130) -> None:
    plt = pyplot()


    conds = list(dict.fromkeys(r["condition"] for r in rows))
    methods = [m for m in ("truth", "transducer", "gradient", "hybrid", "transducer_many")
               if any(r["method"] == m for r in rows)]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2), layout="constrained")
    width = 0.8 / len(methods)
    x = np.arange(len(conds))
    for ax, key, label, log in ((axes[0], "rmse_muscles", "activation RMSE (muscles)", False),
                                (axes[1], "residual_px", "reprojection residual (px)", False),
                                (axes[2], "seconds_per_frame", "time per frame (s)", True)):
        for j, m in enumerate(methods):
            if key == "rmse_muscles" and m == "truth":
                continue
            if key == "seconds_per_frame" and m == "truth":
                continue
            v = [_get(rows, c, m, key) for c in conds]
            v = [np.nan if a is None else a for a in v]
            ax.bar(x + (j - (len(methods) - 1) / 2) * width, v, width, label=m,
                   color=f"C{j}")
        ax.set_xticks(x, conds, rotation=25, ha="right", fontsize=8)
        ax.set_title(label, fontsize=10)
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y")
    axes[1].legend(fontsize=8)  # the panel with every method (truth: the noise floor)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, facecolor="white")
    plt.close(fig)
