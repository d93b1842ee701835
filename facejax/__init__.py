"""facejax: a differentiable, jit-compiled JAX simulator of the human face and neck.

The public API, flat::

    import facejax as fj

    face = fj.generic_face(1)                     # the bundled face at Loop level 1
    model = fj.build_face(face)                   # its tissue lattice, muscles, jaw: a pytree
    clip = fj.rollout_timeline(model, "happiness")  # 30 frames/s, 1 s: clip.skin (31, nvert, 3)
    rest = fj.equilibrium(model, fj.Controls.zeros(model))

    feats = fj.read_features("results/track")     # what `facejax track` wrote
    fit = fj.fit_clip(feats)                      # muscle activations, head pose, σ

Names are imported on first use, so ``import facejax`` is cheap and does not import jax. It
does set the XLA:CPU flags facejax needs (:mod:`facejax.xla_flags`): import facejax before
jax for them to take effect.
"""

from __future__ import annotations

import importlib

from facejax.xla_flags import set_xla_cpu_flags

__version__ = "0.1.0"

set_xla_cpu_flags()  # environment only; read when jax starts its CPU backend

# public name -> the module that defines it ("module:name" where it has another name there)
_API = {
    # faces (host geometry)
    "FaceMesh": "facejax.mesh.facemesh",
    "generic_face": "facejax.mesh",
    "load_face": "facejax.mesh",
    "save_mesh": "facejax.mesh",
    # the face model: the one builder, its options, its state
    "build": "facejax.face.build",
    "build_face": "facejax.face.build",
    "build_from_config": "facejax.face.build",
    "BuiltFace": "facejax.face.build",
    "MuscleParams": "facejax.face.build",
    "reduced_basis": "facejax.face.build",
    "figures": "facejax.face.build",
    "TissueParams": "facejax.tissue.lattice",
    "LAYER_NAMES": "facejax.tissue.lattice",
    "FaceModel": "facejax.face.model",
    "FaceState": "facejax.face.model",
    "Controls": "facejax.face.model",
    "skin_positions": "facejax.face.model",
    # simulation
    "simulate": "facejax.face.integrate",
    "equilibrium": "facejax.face.integrate",
    "ExplicitEuler": "facejax.face.integrate",
    "ImplicitEuler": "facejax.face.integrate",
    "EquilibriumSolver": "facejax.face.integrate",
    "rollout_timeline": "facejax.face.simulation",
    "neutral_state": "facejax.face.simulation",
    "make_integrator": "facejax.face.simulation",
    "static_pose": "facejax.face.simulation",
    "static_poses": "facejax.face.simulation",
    "Clip": "facejax.face.simulation",
    # controls and expressions
    "CONTROL_NAMES": "facejax.face.controls",
    "face_controls": "facejax.face.controls",
    "vector_from_dict": "facejax.face.controls",
    "control_bounds": "facejax.face.controls",
    "EXPRESSIONS": "facejax.face.expressions",
    "ACTION_UNITS": "facejax.face.expressions",
    "expression_controls": "facejax.face.expressions",
    "expression_timeline": "facejax.face.expressions",
    "load_timeline": "facejax.face.expressions",
    "timeline_from_dict": "facejax.face.expressions",
    "Timeline": "facejax.face.expressions",
    # rendering and cameras
    "FaceRenderer": "facejax.render.scene",
    "Camera": "facejax.render.camera",
    "frontal_camera": "facejax.render.camera",
    "orbit_camera": "facejax.render.camera",
    # synthetic clips with hidden truth
    "simulate_clip": "facejax.synth",
    "head_motion": "facejax.synth",
    "render_frames": "facejax.synth",
    "truth_2d": "facejax.synth",
    # feature points on the face
    "default_landmark_vertices": "facejax.vision.points",
    # fitting
    "make_observer": "facejax.fit.observe",
    "Observer": "facejax.fit.observe",
    "observe": "facejax.fit.observe",
    "FitSettings": "facejax.fit.frame",
    "fit_frames": "facejax.fit.frame",
    "fit_clip": "facejax.fit.clip",
    "FIT_CONTROLS": "facejax.fit.observe",
    "frame_std": "facejax.fit.uncertainty",
    "identifiability": "facejax.fit.uncertainty",
    "STD_LIMIT": "facejax.fit.uncertainty",
    "ClipFit": "facejax.fit.clip",
    "read_features": "facejax.fit.io",
    "Features": "facejax.fit.io",
    # the learned baseline
    "load_transducer": "facejax.transducer",
    "predict": "facejax.transducer",
    "GeneratorConfig": "facejax.transducer",
    "generate_dataset": "facejax.transducer",
    "TrainSettings": "facejax.transducer",
    "train_transducer": "facejax.transducer",
    # the neck
    "neck_from_config": "facejax.neck.dynamics",
    "make_neck": "facejax.neck.dynamics",
    "NeckModel": "facejax.neck.dynamics",
    "NeckState": "facejax.neck.dynamics",
    "neck_rest_state": "facejax.neck.dynamics:rest_state",
    "simulate_neck": "facejax.neck.dynamics:simulate",
    "neck_body_poses": "facejax.neck.dynamics:body_poses",
    "tension_control": "facejax.neck.control",
    "impulse_response": "facejax.neck.control:impulse_response_jit",
    "euler_to_matrix": "facejax.neck.control",
    "to_mjcf": "facejax.neck.mjcf",
    # configuration
    "load_config": "facejax.config",
    "Config": "facejax.config",
    "FacejaxError": "facejax.errors",
}

__all__ = sorted(_API)


def __getattr__(name: str):
    where = _API.get(name)
    if where is None:
        raise AttributeError(f"module 'facejax' has no attribute {name!r}")
    module, _, attr = where.partition(":")  # "module:attribute" where the names differ
    value = getattr(importlib.import_module(module), attr or name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(_API))
