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
# # A tour of the facejax face model
#
# The generic face is built in four steps on the host: a **surface mesh** with named
# **landmarks** (iBUG-68 and anatomical points), a multilayer **tissue lattice** (dermis, fat,
# muscle layers of prisms between the skin and the skull), the **muscles** (35 Waters-type
# linear, sheet and sphincter muscles placed from the landmarks) and the jaw and eyelids. The
# assembled `FaceModel` is a pytree; `equilibrium` solves the quasi-static rest state for a set
# of controls, which is how the expressions below are posed.
#
# Run it as a script (`python notebooks/face_tour.py`) or open it with jupytext. With
# `FACEJAX_NOTEBOOK_SMALL=1` it uses the level-0 face (CI); figures go to
# `FACEJAX_NOTEBOOK_OUT` (default `results/notebooks/face_tour`).

# %%
import os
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
LEVEL = 0 if SMALL else 1
SIZE = 192 if SMALL else 384
OUT = Path(os.environ.get("FACEJAX_NOTEBOOK_OUT", "results/notebooks/face_tour"))
OUT.mkdir(parents=True, exist_ok=True)


def save(fig, name):
    fig.savefig(OUT / name, dpi=110, facecolor="white")
    print(f"figure: {OUT / name}")


# %% [markdown]
# ## The surface mesh and its landmarks

# %%
face = fj.generic_face(LEVEL)
print(f"{face.name}: {face.nvert} vertices, {face.nface} triangles, {len(face.landmarks)} "
      "named landmarks")
renderer = fj.FaceRenderer(face, SIZE, SIZE)
neutral_img = renderer.render(face.vertices)
uv = np.asarray(renderer.project(face.vertices[face.ibug68]))

fig, axes = plt.subplots(1, 2, figsize=(10, 5), layout="constrained")
axes[0].imshow(neutral_img)
axes[0].plot(uv[:, 0], uv[:, 1], "o", ms=2.5, color="tab:red")
axes[0].set_title("rendered face with the iBUG-68 landmarks")
v = face.vertices
axes[1].triplot(v[:, 0] * 1e3, v[:, 1] * 1e3, face.faces, lw=0.25, color="0.4")
axes[1].plot(v[face.ibug68, 0] * 1e3, v[face.ibug68, 1] * 1e3, "o", ms=2.5, color="tab:red")
axes[1].set_aspect("equal")
axes[1].set_xlabel("x (mm)")
axes[1].set_ylabel("y (mm)")
axes[1].set_title(f"front view of the mesh (Loop level {LEVEL})")
for ax in axes[:1]:
    ax.axis("off")
save(fig, "mesh_landmarks.png")

# %% [markdown]
# ## The tissue lattice
#
# Each surface vertex has a column of nodes down to the skull; prisms between neighbouring
# columns carry springs (and a volume term) with the modulus of their layer. The thickness
# follows the anatomy: thin over the forehead and nose, thick in the cheeks.

# %%
built = fj.build(face)
lattice, model = built.lattice, built.model
thick = np.asarray(lattice.thickness) * 1e3
print(f"lattice: {model.nnode} nodes ({model.nfree} free), {len(lattice.spring_ij)} springs, "
      f"{len(lattice.prism_nodes)} prisms; thickness {thick.min():.1f}-{thick.max():.1f} mm")

fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), layout="constrained")
sc = axes[0].tripcolor(v[:, 0] * 1e3, v[:, 1] * 1e3, face.faces, thick, shading="gouraud",
                       cmap="viridis")
axes[0].set_aspect("equal")
axes[0].set_title("soft-tissue thickness (mm)")
fig.colorbar(sc, ax=axes[0], shrink=0.8)
rest = np.asarray(model.spring_rest) * 1e3
k = np.asarray(model.spring_k())
axes[1].scatter(rest, k, s=1, alpha=0.3)
axes[1].set_xlabel("spring rest length (mm)")
axes[1].set_ylabel("spring stiffness (N/m)")
axes[1].set_yscale("log")
axes[1].set_title(f"{len(rest)} springs, layers: {', '.join(fj.LAYER_NAMES)}")
save(fig, "tissue.png")

# %% [markdown]
# ## The muscles
#
# Every muscle pulls a set of free nodes (its insertion entries, with weights) toward its
# anchor on the skull or the mandible. Below, each muscle's insertion centroid and the line to
# its anchor, over the front view.

# %%
mus = model.muscles
node = np.asarray(mus.node)
which = np.asarray(mus.muscle)
w = np.asarray(mus.weight)
anchor = np.asarray(mus.anchor)
x_free = np.asarray(model.rest)  # (nfree, 3) rest positions of the free nodes
fig, ax = plt.subplots(figsize=(6.5, 7), layout="constrained")
ax.triplot(v[:, 0] * 1e3, v[:, 1] * 1e3, face.faces, lw=0.2, color="0.75")
cmap = plt.get_cmap("tab20")
for m in range(mus.nmuscle):
    sel = which == m
    if not sel.any():
        continue
    p = (w[sel, None] * x_free[node[sel]]).sum(0) / w[sel].sum()
    a = anchor[sel].mean(0)
    ax.plot([a[0] * 1e3, p[0] * 1e3], [a[1] * 1e3, p[1] * 1e3], "-", color=cmap(m % 20), lw=1.5)
    ax.plot(p[0] * 1e3, p[1] * 1e3, "o", color=cmap(m % 20), ms=3)
ax.set_aspect("equal")
ax.set_title(f"{mus.nmuscle} facial muscles: insertion centroid and anchor")
ax.set_xlabel("x (mm)")
ax.set_ylabel("y (mm)")
save(fig, "muscles.png")
print("muscles:", ", ".join(mus.names))

# %% [markdown]
# ## Expressions
#
# The six basic expressions are EMFACS prototypes: sets of FACS action units, each mapped to
# muscle excitations. `static_pose` solves the quasi-static equilibrium for a control vector;
# the colour map shows how far the skin moved from the neutral rest state.

# %%
names = ["happiness"] if SMALL else ["happiness", "sadness", "surprise", "fear", "anger",
                                     "disgust"]
# small runs: a looser quasi-static solve (sub-0.1 mm here), enough for pictures
solver = fj.EquilibriumSolver(newton_steps=8, cg_rtol=1e-3, cg_max_steps=200) if SMALL else None
neutral = fj.static_pose(model, np.zeros_like(fj.expression_controls("neutral")),
                         solver=solver)
posed = {n: fj.static_pose(model, fj.expression_controls(n), solver=solver) for n in names}
disp = {n: np.linalg.norm(x - neutral, axis=1) * 1e3 for n, x in posed.items()}
top = max(d.max() for d in disp.values())
fig, axes = plt.subplots(2, len(names) + 1, figsize=(2.6 * (len(names) + 1), 5.6),
                         layout="constrained")
axes[0, 0].imshow(renderer.render(neutral))
axes[0, 0].set_title("neutral (rest under gravity)", fontsize=9)
axes[1, 0].axis("off")
for j, n in enumerate(names, start=1):
    axes[0, j].imshow(renderer.render(posed[n]))
    axes[0, j].set_title(n, fontsize=9)
    cols = plt.get_cmap("magma")(disp[n] / top)[:, :3]
    axes[1, j].imshow(renderer.render(posed[n], colors=cols, eyes=False))
    axes[1, j].set_title(f"displacement, max {disp[n].max():.1f} mm", fontsize=8)
for ax in axes.ravel():
    ax.axis("off")
save(fig, "expressions.png")
for n in names:
    print(f"{n}: max skin displacement {disp[n].max():.2f} mm, mean {disp[n].mean():.2f} mm")
