"""Running a timeline on a face: the neutral rest state, and a rollout sampled at a frame rate.

This is the library behind ``facejax simulate``, ``facejax demo`` and ``facejax synth``:

    model = build_face_model(generic_face(1))
    clip = rollout_timeline(model, expression_timeline("happiness"), fps=30)
    clip.skin  # (nframe, nvert, 3) m, face frame; clip.controls (nframe, ncontrol)

Frames are rolled out in equal chunks (one compilation) so a caller can show progress.
The rollout starts from the face's neutral state: the static equilibrium under gravity with
every control at zero, so a zero timeline leaves the face exactly at rest.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import numpy as np

from facejax.errors import FacejaxError
from facejax.face.controls import face_controls, face_controls_sequence
from facejax.face.expressions import Timeline, expression_timeline
from facejax.face.integrate import (
    EquilibriumSolver,
    ExplicitEuler,
    ImplicitEuler,
    equilibrium,
    simulate,
    stable_time_step,
)
from facejax.face.model import Controls, FaceModel, FaceState, skin_positions
from facejax.face.reduced import load_or_build_basis
from facejax.face.reduced_dynamics import load_or_build_control_stiffness, reduced_integrator


@dataclasses.dataclass(frozen=True)
class Clip:
    """A simulated clip. times: (nframe,) s; controls: (nframe, ncontrol) commanded controls;
    activation: (nframe, nmuscle) muscle activations (after activation dynamics);
    skin: (nframe, nvert, 3) m; final: the last :class:`FaceState` (all lattice nodes)."""

    times: np.ndarray
    controls: np.ndarray
    activation: np.ndarray
    skin: np.ndarray
    final: FaceState


def divergence_error(err: Exception) -> FacejaxError:
    """The one-line error of a failed rollout (a non-finite state, or another solver error)."""
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    if "diverged" in str(err):
        return FacejaxError("simulation diverged (non-finite positions); try a higher --fps")
    return FacejaxError(f"simulation failed: {first}")


def neutral_state(model: FaceModel, solver: EquilibriumSolver | None = None) -> FaceState:
    """The rest state under gravity with zero controls (static equilibrium)."""
    kwargs = {} if solver is None else {"solver": solver}
    return equilibrium(model, Controls.zeros(model), **kwargs)


def make_integrator(model: FaceModel, name: str, fps: float, substeps: int = 1,
                    newton_steps: int = 3, tol: float = 1e-8, cg_rtol: float = 1e-2,
                    cg_max_steps: int = 60, hessian: str = "assembled",
                    reduced_iterations: int = 1, on_progress=None):
    """(integrator, substeps) for frame rate ``fps``: implicit Euler at the frame step split
    into ``substeps``; ``reduced``, the same in the face's reduced subspace
    (:mod:`facejax.face.reduced_dynamics`; its basis and control stiffness are built on first use
    and cached, ``on_progress()`` ticking ``reduced_dynamics.build_steps`` times); or explicit Euler
    at the largest stable step that divides the frame evenly (at least ``substeps`` of them).
    The Newton/CG options are the implicit one's, ``reduced_iterations`` the reduced one's
    Newton iterations per step."""
    frame_dt = 1.0 / fps
    if name == "reduced":
        rb = load_or_build_basis(model, on_snapshot=on_progress)
        stiffness = load_or_build_control_stiffness(model, rb, on_control=on_progress)
        return reduced_integrator(model, rb, frame_dt / substeps, stiffness,
                                  iterations=reduced_iterations, tol=tol), substeps
    if name == "implicit":
        # Inexact Newton: a 1e-2 CG tolerance and three Newton steps move the skin within 2 µm
        # of a tight solve (measured on a smile at 30 fps) in half the time of the defaults.
        return ImplicitEuler(frame_dt / substeps, newton_steps=newton_steps, tol=tol,
                             cg_rtol=cg_rtol, cg_max_steps=cg_max_steps,
                             hessian=hessian), substeps
    if name == "explicit":
        sub = max(substeps, math.ceil(frame_dt / stable_time_step(model)))
        return ExplicitEuler(frame_dt / sub), sub
    raise FacejaxError(
        f"integrator: expected 'implicit', 'reduced' or 'explicit', got {name!r}")


def integrator_from_config(integrator, model: FaceModel, fps: float, on_progress=None):
    """:func:`make_integrator` of the ``[integrator]`` section (kind, substeps, the implicit
    Newton/CG options, ``reduced_iterations``) for frames at ``fps`` of ``model``."""
    i = integrator
    return make_integrator(model, i.kind, fps, i.substeps, newton_steps=i.newton_steps,
                           tol=i.tol, cg_rtol=i.cg_rtol, cg_max_steps=i.cg_max_steps,
                           hessian=i.hessian, reduced_iterations=i.reduced_iterations,
                           on_progress=on_progress)


def chunk_length(nframe: int, chunks: int = 15, minimum: int = 1) -> int:
    """Frames per chunk: the largest divisor of ``nframe`` at most ``nframe / chunks``
    (equal chunks, one compile). With a ``minimum`` above 1, at least ``minimum`` frames (or
    all): that bound's largest divisor, or the bound itself when every divisor is below half
    of it (a shorter last chunk, one more compile)."""
    target = max(1, nframe // chunks, min(minimum, nframe))
    best = max(d for d in range(1, target + 1) if nframe % d == 0)
    return target if minimum > 1 and 2 * best < target else best


def rollout_timeline(model: FaceModel, timeline: Timeline | str, fps: float | None = None,
                     duration: float | None = None, integrator: str | tuple = "implicit",
                     start: FaceState | None = None,
                     on_chunk: Callable[[int], None] | None = None) -> Clip:
    """Simulate ``timeline`` at ``fps`` frames per second for ``duration`` s.

    ``timeline``: a :class:`~facejax.face.expressions.Timeline`, or the name of a preset
    expression (its onset over 0.4 s, then held). ``fps`` and ``duration`` default to the
    timeline's (else 30 frames per second and 1 s). Frame 0 is the start state (default
    :func:`neutral_state`) at t = 0; frame k is the state at t = k / fps after the integrator
    has run the frame interval with the controls sampled at its end. ``integrator``:
    "implicit" or "explicit" with :func:`make_integrator`'s defaults, or its
    ``(integrator, substeps)``. ``on_chunk(n)`` is called after every chunk of ``n`` frames.
    """
    if isinstance(timeline, str):
        timeline = expression_timeline(timeline, 1.0, duration or 1.0)
    fps = fps or timeline.fps or 30.0
    times = timeline.frame_times(fps, duration)
    nframe = len(times) - 1
    if nframe < 1:
        raise FacejaxError(f"duration {duration} s at {fps} fps gives no frame to simulate")
    values = timeline.sample(times)
    integ, substeps = (make_integrator(model, integrator, fps) if isinstance(integrator, str)
                       else integrator)
    state = neutral_state(model) if start is None else start
    dtype = model.rest.dtype
    skin = [np.asarray(skin_positions(model, state.x), np.float64)]
    acts = [np.asarray(state.a, np.float64)]
    chunk = chunk_length(nframe, minimum=integ.min_chunk_frames)
    for k0 in range(1, nframe + 1, chunk):
        ctrl = face_controls_sequence(model, jax.numpy.asarray(values[k0:k0 + chunk], dtype))
        state, traj = simulate(model, state, ctrl, integ, substeps)
        x = np.asarray(traj.x)
        skin.extend(np.asarray(x[:, : model.nvert], np.float64))
        acts.extend(np.asarray(traj.a, np.float64))
        if on_chunk is not None:
            on_chunk(len(x))
    skin = np.stack(skin)
    if not np.all(np.isfinite(skin)):
        raise FacejaxError("simulation diverged (non-finite positions); try a higher --fps")
    return Clip(times, values, np.stack(acts), skin, state)


def static_pose(model: FaceModel, controls: np.ndarray, x0=None,
                solver: EquilibriumSolver | None = None) -> np.ndarray:
    """(nvert, 3) m: the skin at static equilibrium for a (ncontrol,) control vector."""
    return next(static_poses(model, np.asarray(controls)[None], x0, solver))


def static_poses(model: FaceModel, controls: np.ndarray, x0=None,
                 solver: EquilibriumSolver | None = None):
    """Yields the skin (nvert, 3) m at static equilibrium for each control vector of
    ``controls`` (nframe, ncontrol), each solve warm-started from the one before (the first
    from the lattice ``x0``, default the rest)."""
    kwargs = {} if solver is None else {"solver": solver}
    x = x0
    for u in controls:
        c = face_controls(model, jax.numpy.asarray(u, model.rest.dtype))
        x = equilibrium(model, c, x0=x, **kwargs).x
        yield np.asarray(skin_positions(model, x), np.float64)
