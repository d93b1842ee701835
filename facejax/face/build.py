"""The one face builder: a face (a generic level, a spec or a mesh) → its tissue lattice and model.

Every command, experiment, notebook and the transducer study builds its face here, so the model
that made a clip and the model that fits it are the same whenever their options are::

    b = build(1)                                  # the generic face at Loop level 1
    b = build({"mesh": "head.obj", "landmarks": "head.json", "units": "cm"})
    b = build_from_config(cfg)                    # the [face], [tissue], [muscles] sections
    b.model                                       # the FaceModel pytree
    model = build_face(generic_face(0))           # just the model

A face *spec* is the JSON-able description results folders record: ``{"level": N}`` or
``{"mesh", "landmarks", "units"}``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import numpy as np

from facejax.config.choices import MAX_LEVEL, MIN_LEVEL
from facejax.errors import FacejaxError
from facejax.face.integrate import stable_time_step
from facejax.face.model import FaceModel, build_face_model
from facejax.face.reduced import ReducedBasis, load_or_build_basis
from facejax.mesh import generic_face, load_face
from facejax.mesh.facemesh import FaceMesh
from facejax.tissue.lattice import LAYER_NAMES, NLAYER, Lattice, TissueParams, build_lattice


@dataclasses.dataclass(frozen=True)
class MuscleParams:
    """Facial-muscle options: every maximal force scaled by ``fmax_scale``; activation and
    deactivation time constants ``tau_act``, ``tau_deact`` (s; SCIENCE.md §4)."""

    fmax_scale: float = 1.0
    tau_act: float = 0.015
    tau_deact: float = 0.05

    @classmethod
    def from_config(cls, muscles) -> MuscleParams:
        """From the ``[muscles]`` section (:class:`facejax.config.MusclesConfig`)."""
        return cls(fmax_scale=muscles.fmax_scale, tau_act=muscles.tau_act,
                   tau_deact=muscles.tau_deact)


@dataclasses.dataclass
class BuiltFace:
    """A built face: its surface, tissue options and lattice, the model, the stable explicit
    time step (s), the build's wall times (s) and the spec it came from (None for a mesh given
    as an object)."""

    face: FaceMesh
    params: TissueParams
    lattice: Lattice
    model: FaceModel
    stable_dt: float
    times: dict
    spec: dict | None = None
    muscles: MuscleParams = MuscleParams()


def face_mesh(face: FaceMesh | dict | int) -> FaceMesh:
    """The surface of a face given as a mesh, a spec or a generic-face level."""
    if isinstance(face, FaceMesh):
        return face
    spec = {"level": face} if isinstance(face, int) else face
    if "level" in spec:
        level = spec["level"]
        if not (isinstance(level, int) and MIN_LEVEL <= level <= MAX_LEVEL):
            raise FacejaxError(f"face level must be in {MIN_LEVEL}-{MAX_LEVEL} (Loop level of "
                               f"the generic face), got {level!r}")
        return generic_face(level)
    return load_face(spec["mesh"], spec["landmarks"], spec.get("units"))


def build(face: FaceMesh | dict | int, tissue: TissueParams | None = None,
          muscles: MuscleParams | None = None, dtype=np.float32) -> BuiltFace:
    """Build a face's lattice and :class:`~facejax.face.model.FaceModel` (host side, numpy).

    Args:
      face: a :class:`~facejax.mesh.facemesh.FaceMesh`, a spec dict or a generic-face level.
      tissue: the tissue's physical parameters (default :class:`TissueParams`).
      muscles: muscle strength and activation dynamics (default :class:`MuscleParams`).
      dtype: the model's float type (float32 for simulation, float64 in tests).
    """
    tissue = TissueParams() if tissue is None else tissue
    muscles = MuscleParams() if muscles is None else muscles
    times = {}
    t = time.perf_counter()
    mesh = face_mesh(face)
    times["face_s"] = time.perf_counter() - t
    t = time.perf_counter()
    lattice = build_lattice(mesh, tissue)
    model = build_face_model(mesh, tissue, lattice=lattice, dtype=dtype,
                             fmax_scale=muscles.fmax_scale,
                             tau_activation=(muscles.tau_act, muscles.tau_deact))
    times["lattice_model_s"] = time.perf_counter() - t
    t = time.perf_counter()
    dt = float(stable_time_step(model))
    times["stable_dt_s"] = time.perf_counter() - t
    spec = None if isinstance(face, FaceMesh) else ({"level": face} if isinstance(face, int)
                                                    else dict(face))
    return BuiltFace(mesh, tissue, lattice, model, dt, times, spec, muscles)


def build_face(face: FaceMesh | dict | int, tissue: TissueParams | None = None,
               muscles: MuscleParams | None = None, dtype=np.float32) -> FaceModel:
    """The :class:`~facejax.face.model.FaceModel` of :func:`build`."""
    return build(face, tissue, muscles, dtype).model


def build_from_config(cfg) -> BuiltFace:
    """:func:`build` of a config's ``[face]``, ``[tissue]`` and ``[muscles]`` sections, in
    ``integrator.dtype``."""
    if cfg.integrator.dtype == "float64":
        if not jax.config.jax_enable_x64:
            raise FacejaxError("integrator.dtype: expected float32 unless JAX_ENABLE_X64=1 is "
                               "set, got 'float64'")
    dtype = np.float64 if cfg.integrator.dtype == "float64" else np.float32
    return build(cfg.face.spec(), TissueParams.from_config(cfg.tissue),
                 MuscleParams.from_config(cfg.muscles), dtype)


def reduced_basis(b: BuiltFace, on_snapshot: Callable[[], None] | None = None) -> ReducedBasis:
    """The face's reduced basis (built once per model, minutes, then cached on disk);
    ``on_snapshot()`` ticks once per snapshot solve while it builds."""
    return load_or_build_basis(b.model, on_snapshot=on_snapshot)


def figures(b: BuiltFace) -> dict:
    """The model's figures (what ``facejax info --json`` prints): counts, mass, thickness,
    stiffness-fit errors, the stable step."""
    face, lat, model = b.face, b.lattice, b.model
    th = np.asarray(lat.thickness) * 1e3
    lm = face.landmarks
    height = None
    if "nasion" in lm and "gnathion" in lm:
        height = float(np.linalg.norm(face.vertices[lm["nasion"]] - face.vertices[lm["gnathion"]]))
    lo, hi = face.vertices.min(0), face.vertices.max(0)
    edges = face.vertices[face.faces[:, [1, 2, 0]]] - face.vertices[face.faces]
    mass = np.asarray(model.node_mass, np.float64)
    return {
        "face": face.name,
        "level": int(face.level),
        "surface_vertices": int(face.nvert),
        "triangles": int(face.nface),
        "landmarks": len(lm),
        "ibug68": all(f"ibug{i:02d}" in lm for i in range(68)),
        "nodes": int(model.nnode),
        "free_nodes": int(model.nfree),
        "bone_nodes": int(model.nnode - model.nfree),
        "free_coordinates": int(3 * model.nfree),
        "springs": int(lat.nspring),
        "elements": int(lat.nprism),
        "element_type": "prism",
        "layers": int(NLAYER),
        "layer_names": list(LAYER_NAMES),
        "layer_modulus_pa": [float(v) for v in np.asarray(model.layer_modulus)],
        "total_mass_kg": float(mass.sum()),
        "stable_dt_s": float(b.stable_dt),
        "thinned_vertices": int(lat.thinned),
        "spring_fit_error": float(lat.fit_error),
        "stiffness_error": float(lat.stiffness_error),
        "tissue_thickness_mm": {"min": float(th.min()), "median": float(np.median(th)),
                                "max": float(th.max())},
        "mean_edge_mm": float(np.linalg.norm(edges, axis=2).mean() * 1e3),
        "face_height_m": height,
        "bbox_m": {"min": [float(v) for v in lo], "max": [float(v) for v in hi]},
        "dtype": str(np.asarray(model.rest).dtype),
    }
