# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Inverse estimation: muscle activations from 2D features
#
# facejax recovers the controls of the face (35 muscle activations, `jaw_open`, both eyelids)
# and the head pose from 2D feature points by gradient optimisation through the simulator:
# per frame, a box-constrained Gauss–Newton fit of the reprojection error through the reduced
# static equilibrium, whose Jacobian comes exactly from the implicit function theorem. This
# notebook measures it on a clip whose truth is known:
#
# 1. **recovery accuracy** — fitted against true activations, with **uncertainty bands** from
#    the Gauss–Newton Hessian at each solution;
# 2. **identifiability** — which controls these features cannot pin down or tell apart;
# 3. **feature noise** — how the error grows with pixel noise on the tracked points;
# 4. **the learned baseline** — a neural-network transducer (features → controls) against the
#    gradient fit, and the hybrid that starts the gradient fit from the network's guess.
#
# Run it as a script (`python notebooks/inverse.py`) or open it with jupytext. With
# `FACEJAX_NOTEBOOK_SMALL=1` (CI) the clip is shorter, the noise sweep has two levels and the
# transducer trains on a tiny dataset (so it is a poor network: the comparison's shape, not its
# verdict; `facejax run configs/transducer_vs_gradient.toml` is the full study). Figures go to
# `FACEJAX_NOTEBOOK_OUT` (default `results/notebooks/inverse`). The first run on a machine
# builds the level-0 face's reduced basis (about 3 minutes on 2 cores; cached afterwards).

# %%
import os
import time
from pathlib import Path

import matplotlib

import facejax as fj  # before jax: it sets the XLA flags facejax needs

try:
    get_ipython  # noqa: B018, F821 (defined in Jupyter)
except NameError:
    matplotlib.use("Agg")  # a script run: figures go to files only

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

SMALL = os.environ.get("FACEJAX_NOTEBOOK_SMALL", "") not in ("", "0")
DURATION, FPS = (0.4, 10.0) if SMALL else (1.0, 15.0)
NOISE_PX = (0.0, 1.0) if SMALL else (0.0, 0.5, 1.0, 2.0, 4.0)
OUT = Path(os.environ.get("FACEJAX_NOTEBOOK_OUT", "results/notebooks/inverse"))
OUT.mkdir(parents=True, exist_ok=True)


def save(fig, name):
    fig.savefig(OUT / name, dpi=110, facecolor="white")
    print(f"figure: {OUT / name}")


# %% [markdown]
# ## A clip with hidden truth
#
# A smile with raised brows (AU1 + AU2 + AU6 + AU12) eases in from neutral and holds. `synth`'s
# rollout is the full model's dynamics (activation dynamics and tissue lag included); the fit
# sees only the projected 2D points (68 iBUG landmarks and 98 skin points) and the camera:
# noise-free, what a perfect tracker would report.

# %%
AUS = {"AU1": 0.6, "AU2": 0.6, "AU6": 0.7, "AU12": 0.8}
timeline = fj.timeline_from_dict({
    "fps": FPS, "duration": DURATION, "easing": "smooth",
    "keyframe": [{"time": 0.0, "expression": "neutral"},
                 {"time": 0.6 * DURATION, "aus": AUS},
                 {"time": DURATION, "aus": AUS}]}, "notebook")
built = fj.build(0)
clip = fj.simulate_clip(built.model, timeline, FPS, DURATION)
camera = fj.FaceRenderer(built.face, 384, 384).camera
points = fj.default_landmark_vertices(built.face)
nframe = len(clip.times)
poses = np.zeros((nframe, 6))
uv = fj.truth_2d(camera, clip.skin, points, poses)  # (nframe, npoint, 2) px
confidence = np.ones(uv.shape[:2])
truth_act = clip.activation
times = clip.times
print(f"{nframe} frames, {uv.shape[1]} feature points")

# %% [markdown]
# ## Recovery accuracy and uncertainty
#
# Each frame starts from the previous frame's answer (controls, equilibrium and its
# linearization). The standard deviations come from the Gauss–Newton Hessian of the fit's
# cost at each solution (the features and the priors), with the residual's own noise level,
# floored at 0.3 px (a noise-free fit still reports the spread one tracking-noise level would
# give), restricted to the bounds. The bands are the spread that feature noise causes given
# the priors; they do not include the fit's model error: the fit solves the reduced static
# equilibrium (0.4–1.7 mm from the full model on the tracked points), while the clip comes from
# the full model's dynamics. Muscles whose pulls look alike in 2D (the medial and lateral
# frontalis, say) then trade activation between them.

# %%
obs = fj.make_observer(built.model, fj.reduced_basis(built), camera, points)
fit = fj.fit_frames(obs, uv, confidence, poses, fj.FitSettings())
unc = fj.frame_std(obs, fit, uv, confidence)
ident = fj.identifiability(unc.fisher, unc.sigma)
nm = truth_act.shape[1]
keep = unc.feature_std[:, :nm] <= fj.STD_LIMIT  # (frame, muscle): where the features identify it


def activation_rmse(u):
    """RMSE over the frames and muscles the features identify."""
    return float(np.sqrt(np.mean((u[:, :nm][keep] - truth_act[keep]) ** 2)))


print(f"compile {fit.compile_s:.0f} s, then {fit.seconds_per_frame:.2f} s per frame; "
      f"Gauss–Newton steps per frame {fit.iterations.tolist()}; "
      f"converged {int(fit.converged.sum())}/{nframe}")
print(f"mean residual {np.mean(fit.residual_px):.3f} px; activation RMSE "
      f"{activation_rmse(fit.u):.4f} over the {keep.mean():.0%} of frames × muscles identified")

# %%
shown = np.argsort(-truth_act.max(0))[:6]
fig, axes = plt.subplots(2, 3, figsize=(11, 5.5), sharex=True, sharey=True)
for ax, i in zip(axes.ravel(), shown, strict=True):
    ax.plot(times, truth_act[:, i], "k--", lw=1.5, label="truth")
    ax.plot(times, fit.u[:, i], color="C0", lw=2, label="fitted")
    ax.fill_between(times, np.maximum(fit.u[:, i] - 2 * unc.std[:, i], 0.0),
                    np.minimum(fit.u[:, i] + 2 * unc.std[:, i], 1.0), color="C0", alpha=0.25,
                    label="±2σ")
    ax.set_title(fj.FIT_CONTROLS[i], fontsize=10)
    ax.set_ylim(-0.1, 1.1)
    ax.grid(alpha=0.3)
for ax in axes[-1]:
    ax.set_xlabel("time (s)")
for ax in axes[:, 0]:
    ax.set_ylabel("activation")
axes[0, 0].legend(loc="upper left", fontsize=8)
fig.suptitle("Recovered activations of the six most active muscles (noise-free features)")
fig.tight_layout()
save(fig, "recovery.png")

# %% [markdown]
# ## Identifiability
#
# The control block of the inverse Fisher information, frame by frame at the fit's own noise
# level: a control with σ above 0.2 is one these features cannot pin down in that frame, and
# strongly correlated pairs are ones they cannot tell apart (the report `facejax fit` writes as
# `identifiability.json`; the bars are each control's median σ over the frames).

# %%
sd = np.array([ident["std"][n] for n in fj.FIT_CONTROLS])
fig, ax = plt.subplots(figsize=(12, 4))
colors = ["0.6" if n in ident["unidentifiable"] else "C0" for n in fj.FIT_CONTROLS]
ax.bar(np.arange(len(sd)), sd, color=colors)
ax.axhline(fj.STD_LIMIT, color="C3", lw=1, ls="--", label=f"identifiable below σ = {fj.STD_LIMIT}")
ax.set_yscale("log")
ax.set_xticks(np.arange(len(sd)))
ax.set_xticklabels(fj.FIT_CONTROLS, rotation=75, ha="right", fontsize=7)
ax.set_ylabel(f"median σ ({ident['feature_noise_px']:.2f} px noise)")
ax.set_title("Per-control standard deviation (grey: not identifiable from these features)")
ax.legend()
fig.tight_layout()
save(fig, "identifiability.png")
print("unidentifiable:", ", ".join(ident["unidentifiable"]) or "none")
for a, b, rho in ident["confused_pairs"][:8]:
    print(f"  {a} ~ {b}: correlation {rho:+.2f}")

# %% [markdown]
# ## Feature noise
#
# Gaussian noise of σ px per coordinate on every point, the same clip fitted again.

# %%
rng = np.random.default_rng(0)
noise_rmse, noise_res = [], []
for s in NOISE_PX:
    noisy = uv + rng.normal(0.0, s, uv.shape)
    f = fj.fit_frames(obs, noisy, confidence, poses, fj.FitSettings()) if s > 0 else fit
    noise_rmse.append(activation_rmse(f.u))
    noise_res.append(float(np.mean(f.residual_px)))
    print(f"noise {s:.1f} px: RMSE {noise_rmse[-1]:.4f}, residual {noise_res[-1]:.2f} px, "
          f"{f.seconds_per_frame:.2f} s per frame")
fig, ax = plt.subplots(figsize=(5.5, 4))
ax.plot(NOISE_PX, noise_rmse, "o-", lw=2)
ax.axhline(0.03, color="C2", ls=":", label="noise-free target 0.03")
ax.axhline(0.06, color="C3", ls=":", label="tracked-video target 0.06")
ax.set_xlabel("feature noise σ (px per coordinate)")
ax.set_ylabel("activation RMSE (identifiable muscles)")
ax.set_title("Recovery error against feature noise")
ax.grid(alpha=0.3)
ax.legend(fontsize=8)
fig.tight_layout()
save(fig, "noise.png")

# %% [markdown]
# ## The learned baseline
#
# The transducer is an MLP from normalised feature displacements (pose removed) to controls,
# trained on equilibria the simulator generates (sparse AU mixtures, uniform draws, the basic
# expressions, random head poses and feature noise). The hybrid starts the gradient fit from
# its prediction on every frame.

# %%
gen = fj.GeneratorConfig(samples=128 if SMALL else 8000, seed=0)
train = fj.TrainSettings(hidden=(128, 128), epochs=40 if SMALL else 200, seed=0)
t = time.perf_counter()
dataset = fj.generate_dataset(obs, gen)
network, history = fj.train_transducer(obs, dataset, train)
print(f"transducer: {gen.samples} samples, trained in {time.perf_counter() - t:.0f} s "
      f"(validation loss {history.initial_val_loss:.3f} → {history.best_val_loss:.3f})")

fj.predict(network, obs, uv, poses, confidence)  # compiled, not timed
t = time.perf_counter()
u_net = fj.predict(network, obs, uv, poses, confidence)
net_s = (time.perf_counter() - t) / nframe
hybrid = fj.fit_frames(obs, uv, confidence, poses, fj.FitSettings(), u0=u_net)
rows = [("transducer", activation_rmse(u_net), net_s),
        ("gradient", activation_rmse(fit.u), fit.seconds_per_frame),
        ("hybrid", activation_rmse(hybrid.u), net_s + hybrid.seconds_per_frame)]
print(f"{'method':12s} {'RMSE':>8s} {'s/frame':>9s}")
for name, rmse, sec in rows:
    print(f"{name:12s} {rmse:8.4f} {sec:9.4f}")

fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.8))
names = [r[0] for r in rows]
a1.bar(names, [r[1] for r in rows], color=["C1", "C0", "C2"])
a1.set_ylabel("activation RMSE (identifiable muscles)")
a1.set_title("Accuracy on the clip")
a2.bar(names, [r[2] for r in rows], color=["C1", "C0", "C2"])
a2.set_yscale("log")
a2.set_ylabel("seconds per frame")
a2.set_title("Time per frame (after compilation)")
fig.tight_layout()
save(fig, "transducer.png")
