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
# # The neck: dynamics, tension control, and MuJoCo
#
# The neck is an articulated chain C7 → C1 → skull with 3-DOF joints (flexion, lateral
# bending, axial rotation), joint springs and damping, and 72 Hill-type muscles along via-point
# paths; the dynamics are $M(q)\ddot q + b(q, \dot q) = \tau_{passive} + B(q) f$ integrated with
# semi-implicit Euler. It exports itself to MuJoCo XML, so C MuJoCo can run the same model.
#
# Run as a script (`python notebooks/neck.py`) or with jupytext. `FACEJAX_NOTEBOOK_SMALL=1`
# shortens the runs (CI); figures go to `FACEJAX_NOTEBOOK_OUT` (default
# `results/notebooks/neck`). The notebook runs in float64 (as the MuJoCo cross-checks do).

# %%
import math
import os
from pathlib import Path

import matplotlib

import facejax as fj  # before jax: it sets the XLA flags facejax needs

try:
    get_ipython  # noqa: B018, F821 (defined in Jupyter)
except NameError:
    matplotlib.use("Agg")  # a script run: figures go to files only

import equinox as eqx  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # user code may; the library never does

import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

SMALL = os.environ.get("FACEJAX_NOTEBOOK_SMALL", "") not in ("", "0")
DROP_S = 0.25 if SMALL else 1.0
TONES = (0.0, 0.4) if SMALL else (0.0, 0.2, 0.4, 0.6)
OUT = Path(os.environ.get("FACEJAX_NOTEBOOK_OUT", "results/notebooks/neck"))
OUT.mkdir(parents=True, exist_ok=True)


def save(fig, name):
    fig.savefig(OUT / name, dpi=110, facecolor="white")
    print(f"figure: {OUT / name}")


# %% [markdown]
# ## The model

# %%
neck = fj.make_neck(dtype=jnp.float64)
print(f"bodies: {', '.join(neck.body_names)}; {neck.ndof} joint DOFs; {neck.nmuscle} muscles; "
      f"dt = {float(neck.dt) * 1e3:g} ms; total mass {float(np.sum(neck.body_mass)):.2f} kg")

# %% [markdown]
# ## Passive dynamics, cross-checked with C MuJoCo
#
# Without muscle activity the ligamentous neck cannot carry the head: it buckles forward under
# gravity. The joint limits are soft constraints in MuJoCo and a smooth penalty here, and
# MuJoCo has its own muscle curves, so the comparison runs both without limits and with the
# `mujoco` Hill curves; the rest is the same equations, so the trajectories agree to
# round-off.

# %%
free = eqx.tree_at(lambda m: m.joint_limit_k, fj.make_neck(curves="mujoco", dtype=jnp.float64),
                   jnp.asarray(0.0))
steps = int(round(DROP_S / float(free.dt)))
ctrl = np.zeros((steps, free.nmuscle))
_, tr = fj.simulate_neck(free, fj.neck_rest_state(free), jnp.asarray(ctrl))
skull_of = jax.jit(jax.vmap(lambda q: fj.neck_body_poses(free, q)[0][-1]))
skull_fj = np.asarray(skull_of(tr.q))
t = np.arange(1, steps + 1) * float(free.dt)

try:
    import mujoco
except ImportError:  # mujoco is in the test extra
    mujoco = None
if mujoco is not None:
    mj = mujoco.MjModel.from_xml_string(fj.to_mjcf(free, export_limits=False))
    d = mujoco.MjData(mj)
    q_mj = []
    for u in ctrl:
        d.ctrl[:] = u
        mujoco.mj_step(mj, d)
        q_mj.append(d.qpos.copy())
    q_mj = np.array(q_mj)
    skull_mj = np.asarray(skull_of(jnp.asarray(q_mj)))  # the same kinematics of MuJoCo's qpos
    ang_err = np.abs(np.asarray(tr.q) - q_mj).max()
    pos_err = np.linalg.norm(skull_fj - skull_mj, axis=1).max()
    print(f"facejax vs C MuJoCo over {DROP_S:g} s: joint angles within {ang_err:.2e} rad, skull "
          f"within {pos_err:.2e} m")

fig, axes = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
for j, lab in enumerate("xyz"):
    axes[0].plot(t, skull_fj[:, j] * 1e3, label=f"facejax {lab}")
    if mujoco is not None:
        axes[0].plot(t, skull_mj[:, j] * 1e3, "--", color="k", lw=0.8,
                     label="C MuJoCo" if j == 0 else None)
axes[0].set_xlabel("time (s)")
axes[0].set_ylabel("skull position (mm)")
axes[0].set_title("passive drop (no muscle activity, no joint limits)")
axes[0].legend(fontsize=8)
qd = np.degrees(np.asarray(tr.q))
for b, name in enumerate(free.body_names):
    axes[1].plot(t, qd[:, 3 * b], label=name)
axes[1].set_xlabel("time (s)")
axes[1].set_ylabel("flexion (deg)")
axes[1].set_title("flexion of each joint")
axes[1].legend(fontsize=7, ncol=2)
save(fig, "passive_drop.png")

# %% [markdown]
# ## Tension control
#
# To hold the head in a posture, the controller solves a static optimisation: activations with
# minimal effort whose muscle torques balance gravity and the joint springs at the target
# posture, plus a co-contraction **tone** that stiffens the neck without moving it. A higher
# tone makes the held head deflect less after a push (here a 0.05 N s flexion impulse at the
# skull, with the stretch reflex on).

# %%
target = fj.euler_to_matrix(math.radians(8.0), 0.0, math.radians(10.0))
impulse_steps = 300 if SMALL else 600
responses, acts = {}, {}
for tone in TONES:
    sol = fj.tension_control(neck, target, tone)
    peak, ang = fj.impulse_response(neck, sol, steps=impulse_steps)
    responses[tone] = (float(peak), np.degrees(np.asarray(ang)))
    acts[tone] = np.asarray(sol.act)
    print(f"tone {tone:.1f}: pose error {math.degrees(float(sol.pose_error)):.1e} deg, mean "
          f"activation {acts[tone].mean():.3f}, peak deflection {math.degrees(float(peak)):.3f} "
          "deg")

fig, axes = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
tt = np.arange(1, impulse_steps + 1) * float(neck.dt)
for tone, (_, ang) in responses.items():
    axes[0].plot(tt, ang, label=f"tone {tone:.1f}")
axes[0].set_xlabel("time after the impulse (s)")
axes[0].set_ylabel("skull deflection (deg)")
axes[0].set_title("impulse response of the held head")
axes[0].legend()
order = np.argsort(acts[TONES[-1]])[::-1][:16]
width = 0.8 / len(TONES)
for k, tone in enumerate(TONES):
    axes[1].bar(np.arange(len(order)) + k * width, acts[tone][order], width,
                label=f"tone {tone:.1f}")
axes[1].set_xticks(np.arange(len(order)) + 0.4 - width / 2)
axes[1].set_xticklabels([neck.muscle_names[i] for i in order], rotation=70, fontsize=7)
axes[1].set_ylabel("activation")
axes[1].set_title("the most active muscles holding the posture")
axes[1].legend(fontsize=8)
save(fig, "tension_control.png")
peaks = [responses[t][0] for t in TONES]
falls = all(b < a for a, b in zip(peaks, peaks[1:], strict=False))
print("peak deflection decreases with tone:", falls)
