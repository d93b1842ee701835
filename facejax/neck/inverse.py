"""Muscle activations from head motion.

Input: a sequence of skull orientations (a ``head_pose.csv`` from ``facejax track`` or any CSV
with a ``time`` column and one of the orientation column sets of :func:`load_head_pose`).

1. **Static optimisation, per frame** (:func:`static_inverse`): the posture that realises each
   orientation (:func:`facejax.neck.control.solve_posture`), joint rates and accelerations by
   central differences over the frames, then the minimal-effort activations Σa² that supply the
   torque of the equations of motion at that frame (:func:`facejax.neck.control.solve_activations`),
   all frames at once with ``vmap``. Reported per frame: the residual joint torques the muscles
   cannot supply and the orientation error; a frame is *unreachable* when either exceeds its
   tolerance.
2. **Dynamic, over the sequence** (:func:`dynamic_inverse`): excitations at the frames (linearly
   interpolated between them) are refined so that the *simulated* skull — with activation
   dynamics, inertia and the muscles' own force–velocity behaviour — follows the orientations,
   ``min Σ_k ‖ρ(R(q(t_k)), R_k)‖² / σ² + λ Σ u²`` over ``u ∈ [0, 1]`` (ρ: :func:`pose_residual`),
   warm-started from the static solution: by box-constrained Levenberg–Marquardt on exact
   Jacobians through the rollout for short clips, by ``jaxopt.LBFGSB`` on gradients through
   it for long ones (:data:`LM_MAX_RESIDUALS`).

Outputs (:func:`write_outputs`): ``activations.csv``/``.sto``, ``forces.csv``/``.sto`` (OpenSim
Storage tables: header, ``endheader``, tab-separated columns), ``residuals.csv`` and a summary.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxopt
import numpy as np

from facejax.atomic import atomic_path
from facejax.errors import FacejaxError
from facejax.neck import control as C
from facejax.neck import dynamics as D

UNREACHABLE_POSE_DEG = 1.0     # a frame whose posture misses the orientation by more is unreachable
UNREACHABLE_TORQUE = 0.05      # N m; ... or whose muscles leave more residual torque at a joint
DYNAMIC_SIGMA = 1e-3           # rad; pose weight of the dynamic fit
DYNAMIC_EFFORT = 1e-3          # weight of Σu² in the dynamic fit (per frame and muscle)

ORIENTATION_COLUMNS = (
    ("qw", "qx", "qy", "qz"),              # unit quaternion, world frame
    ("flex", "lat", "axial"),              # intrinsic y–x–z angles, rad (the joints' convention)
    ("pitch_deg", "yaw_deg", "roll_deg"),  # degrees: pitch about y (+ chin down), yaw about z
    ("pitch", "yaw", "roll"),              # (+ face left), roll about x (+ right ear down); rad
)


def quat_to_matrix(q):
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4) ordered w, x, y, z."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def matrix_to_quat(r):
    """Unit quaternions (..., 4) (w, x, y, z, w ≥ 0) from rotation matrices (..., 3, 3)."""
    r = np.asarray(r, dtype=float)
    w = 0.5 * np.sqrt(np.maximum(0.0, 1 + r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]))
    x = 0.5 * np.sqrt(np.maximum(0.0, 1 + r[..., 0, 0] - r[..., 1, 1] - r[..., 2, 2]))
    y = 0.5 * np.sqrt(np.maximum(0.0, 1 - r[..., 0, 0] + r[..., 1, 1] - r[..., 2, 2]))
    z = 0.5 * np.sqrt(np.maximum(0.0, 1 - r[..., 0, 0] - r[..., 1, 1] + r[..., 2, 2]))
    x = np.copysign(x, r[..., 2, 1] - r[..., 1, 2])
    y = np.copysign(y, r[..., 0, 2] - r[..., 2, 0])
    z = np.copysign(z, r[..., 1, 0] - r[..., 0, 1])
    q = np.stack([w, x, y, z], -1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def pose_residual(r, r_target):
    """Orientation residual (3,) that vanishes only at ``R = R_*``: twice the vector part of the
    relative quaternion, ``2 sin(θ/2) n``, from ``e = sin θ n`` (:func:`control.orientation_error`)
    divided by ``cos(θ/2) = √((1 + cos θ)/2)``. ``e`` alone also vanishes at θ = π, a false
    minimum an unlimited neck driven hard can fall into; ``‖2 sin(θ/2)‖`` grows monotonically
    to π. Smooth for θ < π (the floor only guards the antipode)."""
    e = C.orientation_error(r, r_target)
    c = 0.5 * (jnp.trace(r_target.T @ r) - 1.0)
    return e / jnp.sqrt(jnp.maximum(0.5 * (1.0 + c), 1e-6))


def _euler_np(flex, lat, axial):
    return np.stack([np.asarray(C.euler_to_matrix(float(a), float(b), float(c)))
                     for a, b, c in zip(flex, lat, axial, strict=True)])


#: ``facejax track``'s ``head_pose.csv``: ``frame,rx,ry,rz,tx,ty,tz``, the axis-angle ``r`` of
#: ``x_world = R(r) x_face + t`` (:func:`facejax.render.camera.head_pose_transform`), NaN where a
#: frame's pose was not solved. The translation is not used: the neck sets where the head is.
TRACK_COLUMNS = ("frame", "rx", "ry", "rz")
#: Face frame (+x subject's left, +y up, +z out of the face; facejax.mesh) → neck frame
#: (x anterior, y left, z up; facejax.neck.skeleton): ``v_neck = FACE_TO_NECK @ v_face``.
FACE_TO_NECK = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
POSE_REFERENCES = ("first", "absolute")


@dataclass(frozen=True)
class HeadPoses:
    """A skull orientation sequence read by :func:`load_head_pose`."""

    times: np.ndarray        # (T,) s
    rotations: np.ndarray    # (T, 3, 3) skull orientation in the neck's world frame
    source: str              # which column set was read
    missing: tuple           # frame indices whose pose was missing and interpolated


def _rotvec_to_matrix(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    th = np.linalg.norm(v, axis=-1)[..., None, None]
    k = np.zeros(v.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    safe = np.where(th > 1e-12, th, 1.0)
    a = np.where(th > 1e-12, np.sin(safe) / safe, 1.0)
    b = np.where(th > 1e-12, (1.0 - np.cos(safe)) / safe**2, 0.5)
    return np.eye(3) + a * k + b * (k @ k)


def _fill_missing(r: np.ndarray) -> tuple[np.ndarray, tuple]:
    """Replace non-finite rotations by normalised linear interpolation of the neighbouring
    quaternions (held constant before the first and after the last valid frame)."""
    ok = np.all(np.isfinite(r), axis=(-2, -1))
    missing = tuple(int(i) for i in np.nonzero(~ok)[0])
    if not missing:
        return r, ()
    idx = np.nonzero(ok)[0]
    q = matrix_to_quat(r[idx])
    for k in range(1, len(q)):            # one hemisphere, so that interpolation is short-way
        if q[k] @ q[k - 1] < 0:
            q[k] = -q[k]
    frames = np.arange(len(r))
    qi = np.stack([np.interp(frames, idx, q[:, c]) for c in range(4)], -1)
    out = r.copy()
    out[~ok] = quat_to_matrix(qi[~ok])
    return out, missing


def _times_from_frames(path: Path, rows, fps):
    if fps is None:
        meta = path.parent / "features.json"
        if meta.exists():
            try:
                fps = float(json.loads(meta.read_text()).get("fps") or 0) or None
            except (ValueError, TypeError, AttributeError):
                fps = None
    if fps is None:
        raise FacejaxError(f"{path}: no 'time' column and no fps (no features.json with an "
                           "fps beside it): pass --fps")
    if not fps > 0:
        raise FacejaxError(f"{path}: fps must be > 0, got {fps}")
    try:
        frames = np.array([float(r["frame"]) for r in rows])
    except ValueError as err:
        raise FacejaxError(f"{path}: non-numeric frame ({err})") from None
    return frames / fps


def load_head_pose(path, fps: float | None = None, reference: str = "first") -> HeadPoses:
    """Read a head-pose trajectory: ``time`` (or ``frame`` and ``fps``) and skull orientations.

    Column sets, first match wins: :data:`ORIENTATION_COLUMNS` (skull orientations in the neck
    frame; need ``time``, no missing values), or ``facejax track``'s ``head_pose.csv``
    (:data:`TRACK_COLUMNS`; times from ``time``, else ``frame / fps`` with ``fps`` from the
    argument or the ``features.json`` that ``facejax track`` writes beside it). Tracked poses
    are face-frame rotations in the tracker's world frame; they become skull orientations by
    the axis change :data:`FACE_TO_NECK` and, with ``reference="first"`` (default), relative to
    the first tracked frame, taken as the neutral posture (the camera's frame is not the
    torso's); ``"absolute"`` takes the tracker's world frame as the neutral head frame (the
    synthetic clips of ``facejax synth``). Missing (NaN) tracked poses are interpolated and
    listed in ``missing``.
    """
    path = Path(path)
    if reference not in POSE_REFERENCES:
        raise FacejaxError(f"unknown pose reference {reference!r}; expected {POSE_REFERENCES}")
    if not path.exists():
        raise FacejaxError(f"{path}: no such file")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise FacejaxError(f"{path}: no rows")
    cols = set(rows[0].keys())
    for names in (*ORIENTATION_COLUMNS, TRACK_COLUMNS):
        if set(names) <= cols:
            break
    else:
        raise FacejaxError(f"{path}: need orientation columns, one of "
                           + "; ".join(",".join(n) for n in ORIENTATION_COLUMNS)
                           + "; or facejax track's " + ",".join(TRACK_COLUMNS) + ",...")
    track = names == TRACK_COLUMNS
    if "time" not in cols and not track:
        raise FacejaxError(f"{path}: missing column 'time'")
    keys = names[1:] if track else names
    try:
        v = np.array([[float(r[n]) for n in keys] for r in rows])
        t = (np.array([float(r["time"]) for r in rows]) if "time" in cols
             else _times_from_frames(path, rows, fps))
    except ValueError as err:
        raise FacejaxError(f"{path}: non-numeric value ({err})") from None
    if not np.all(np.isfinite(t)) or (not track and not np.all(np.isfinite(v))):
        raise FacejaxError(f"{path}: non-finite value")
    if len(t) < 3:
        raise FacejaxError(f"{path}: need at least 3 frames, got {len(t)}")
    if np.any(np.diff(t) <= 0):
        raise FacejaxError(f"{path}: time must increase strictly")
    missing: tuple = ()
    if track:
        good = np.all(np.isfinite(v), axis=1)
        if good.sum() < 3:
            raise FacejaxError(f"{path}: fewer than 3 frames have a head pose")
        r_face = np.full((len(v), 3, 3), np.nan)
        r_face[good] = _rotvec_to_matrix(v[good])
        if reference == "first":
            r_face = np.einsum("ji,tjk->tik", r_face[np.argmax(good)], r_face)
        r = np.einsum("ij,tjk,lk->til", FACE_TO_NECK, r_face, FACE_TO_NECK)
        r, missing = _fill_missing(r)
        source = "facejax track head_pose.csv (" + ",".join(TRACK_COLUMNS) + f"; {reference})"
    elif names[0] == "qw":
        r, source = quat_to_matrix(v), "quaternion"
    elif names[0] == "flex":
        r, source = _euler_np(v[:, 0], v[:, 1], v[:, 2]), "flex,lat,axial"
    else:
        if names[0].endswith("_deg"):
            v = np.radians(v)
        r = _euler_np(v[:, 0], v[:, 2], v[:, 1])  # pitch, roll, yaw → flex, lat, axial
        source = ",".join(names)
    return HeadPoses(times=t, rotations=r, source=source, missing=missing)


def read_head_pose(path, fps: float | None = None,
                   reference: str = "first") -> tuple[np.ndarray, np.ndarray]:
    """``(times (T,), skull orientations (T, 3, 3))`` of :func:`load_head_pose`."""
    d = load_head_pose(path, fps, reference)
    return d.times, d.rotations


def frame_steps(model: D.NeckModel, times) -> int:
    """Simulation steps per frame; the frames must be (nearly) uniformly spaced."""
    dts = np.diff(np.asarray(times, dtype=float))
    h = float(np.median(dts))
    if np.max(np.abs(dts - h)) > 0.1 * h:
        raise FacejaxError("head pose frames are not uniformly spaced (resample them first)")
    n = int(round(h / float(model.dt)))
    if n < 1:
        raise FacejaxError(f"frame interval {h:g} s is shorter than the time step")
    return n


class InverseResult(eqx.Module):
    static: C.StaticSolution         # per frame (leading axis T)
    excitation: jax.Array            # (T, nmuscle) dynamic-fit excitations at the frames
    act: jax.Array                   # (T, nmuscle) simulated activations at the frames
    force: jax.Array                 # (T, nmuscle) simulated tensions at the frames (N)
    sim_pose_error: jax.Array        # (T,) rad, simulated skull vs target
    q: jax.Array                     # (T, ndof) simulated posture at the frames


@eqx.filter_jit
def _static_all(model, r_seq, frame_dt, tone):
    q = jax.vmap(lambda r: C.solve_posture(model, r))(r_seq)
    qd = jnp.gradient(q, frame_dt, axis=0)
    qdd = jnp.gradient(qd, frame_dt, axis=0)
    return jax.vmap(lambda r, a, b, c: C.solve_static(model, r, tone, qd=b, qdd=c, q=a))(
        r_seq, q, qd, qdd)


def static_inverse(model: D.NeckModel, times, r_seq, tone: float = 0.0) -> C.StaticSolution:
    """Per-frame static optimisation (minimal effort when ``tone`` = 0)."""
    dtype = model.dt.dtype
    times = np.asarray(times, dtype=float)
    frame_dt = float(np.median(np.diff(times)))
    return _static_all(model, jnp.asarray(r_seq, dtype=dtype), jnp.asarray(frame_dt, dtype),
                       jnp.asarray(tone, dtype))


def excitation_schedule(u_frames, steps_per_frame: int):
    """Per-step excitations ((T−1)·n, nmuscle) linearly interpolated between frame values."""
    w = jnp.arange(steps_per_frame, dtype=u_frames.dtype) / steps_per_frame
    seg = u_frames[:-1, None, :] * (1 - w)[None, :, None] + u_frames[1:, None, :] * w[None, :, None]
    return seg.reshape(-1, u_frames.shape[-1])


def simulate_frames(model, state0, u_frames, steps_per_frame: int):
    """Simulate the interpolated excitations; returns the states at the frames (T leading)."""
    _, tr = D.rollout(model, state0, excitation_schedule(u_frames, steps_per_frame))
    idx = jnp.arange(1, u_frames.shape[0]) * steps_per_frame - 1
    first = jax.tree_util.tree_map(lambda x: x[None], state0)
    rest = jax.tree_util.tree_map(lambda x: x[idx], tr)
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), first, rest)


def _dyn_residual(u_frames, model, state0, r_seq, steps_per_frame):
    """Pose residuals (T−1, 3) of the simulated frames after the first (rad / σ)."""
    frames = simulate_frames(model, state0, u_frames, steps_per_frame)
    rs = jax.vmap(lambda q: C.skull_rotation(model, q))(frames.q[1:])
    return jax.vmap(pose_residual)(rs, r_seq[1:]) / DYNAMIC_SIGMA


def _dyn_loss(u_frames, model, state0, r_seq, steps_per_frame):
    rho = _dyn_residual(u_frames, model, state0, r_seq, steps_per_frame)
    return (jnp.sum(rho * rho) + DYNAMIC_EFFORT * jnp.sum(u_frames**2)) / r_seq.shape[0]


def _frame_outputs(model, state0, r_seq, u, steps_per_frame):
    frames = simulate_frames(model, state0, u, steps_per_frame)
    rs = jax.vmap(lambda q: C.skull_rotation(model, q))(frames.q)
    err = jax.vmap(C.rotation_angle)(rs, r_seq)
    l, ld = jax.vmap(lambda q, qd: D.muscle_velocity(model, q, qd))(frames.q, frames.qd)
    f = jax.vmap(lambda a, ll, lld: D.muscle_tension(model, a, ll, lld))(frames.act, l, ld)
    return frames, err, f


@eqx.filter_jit
def _dynamic_fit_lbfgsb(model, state0, r_seq, u0, steps_per_frame, maxiter):
    def loss(u, model, state0, r_seq):
        return _dyn_loss(u, model, state0, r_seq, steps_per_frame)

    solver = jaxopt.LBFGSB(fun=loss, maxiter=maxiter, tol=1e-6, history_size=20,
                           implicit_diff=False)
    bounds = (jnp.zeros_like(u0), jnp.ones_like(u0))
    u, state = solver.run(u0, bounds, model, state0, r_seq)
    return (u, *_frame_outputs(model, state0, r_seq, u, steps_per_frame), state.iter_num)


@eqx.filter_jit
def _dynamic_fit_lm(model, state0, r_seq, u0, steps_per_frame, maxiter):
    # the same objective as _dyn_loss, halved: ½‖ρ/√T‖² + ½ (λ/T) ‖u‖²
    nframe = r_seq.shape[0]
    shape = u0.shape

    def residual(x):
        rho = _dyn_residual(x.reshape(shape), model, state0, r_seq, steps_per_frame)
        return rho.reshape(-1) / jnp.sqrt(jnp.asarray(nframe, u0.dtype))

    lm = box_levenberg_marquardt(residual, u0.reshape(-1), jnp.zeros(u0.size, u0.dtype),
                                 jnp.ones(u0.size, u0.dtype), effort=DYNAMIC_EFFORT / nframe,
                                 maxiter=maxiter, rtol=1e-6)
    u = lm.x.reshape(shape)
    return (u, *_frame_outputs(model, state0, r_seq, u, steps_per_frame), lm.iterations)


#: The dynamic fit uses Levenberg–Marquardt up to this many pose residuals (3 per frame): its
#: Jacobian costs a batch of that many reverse passes through the rollout, cheap for short
#: clips and converging in a few iterations; longer sequences use L-BFGS-B (one gradient per
#: iteration, memory and time linear in the length).
LM_MAX_RESIDUALS = 96
DYNAMIC_METHODS = ("auto", "lm", "lbfgsb")


def dynamic_inverse(model: D.NeckModel, times, r_seq, static: C.StaticSolution,
                    maxiter: int = 60, method: str = "auto") -> InverseResult:
    """Refine per-frame excitations through the simulated dynamics (see the module notes).

    ``method``: ``"lm"`` (box-constrained Levenberg–Marquardt, :func:`box_levenberg_marquardt`),
    ``"lbfgsb"`` (``jaxopt.LBFGSB``) or ``"auto"`` (LM up to :data:`LM_MAX_RESIDUALS`)."""
    if method not in DYNAMIC_METHODS:
        raise FacejaxError(f"unknown dynamic inverse method {method!r}; "
                           f"expected one of {DYNAMIC_METHODS}")
    n = frame_steps(model, times)
    dtype = model.dt.dtype
    nframe = len(np.asarray(times))
    if method == "auto":
        method = "lm" if 3 * (nframe - 1) <= LM_MAX_RESIDUALS else "lbfgsb"
    fit = _dynamic_fit_lm if method == "lm" else _dynamic_fit_lbfgsb
    state0 = D.NeckState(q=static.q[0], qd=jnp.zeros_like(static.q[0]), act=static.act[0],
                         t=jnp.zeros((), dtype))
    u, frames, err, f, _ = fit(model, state0, jnp.asarray(r_seq, dtype),
                               jnp.asarray(static.act, dtype), n, maxiter)
    return InverseResult(static=static, excitation=u, act=frames.act, force=f,
                         sim_pose_error=err, q=frames.q)


def fit_sequence(model: D.NeckModel, times, r_seq, tone: float = 0.0, dynamic: bool = True,
                 maxiter: int = 60, method: str = "auto") -> InverseResult:
    """Static then (optionally) dynamic inverse of a skull orientation sequence."""
    static = static_inverse(model, times, r_seq, tone)
    if dynamic:
        return dynamic_inverse(model, times, r_seq, static, maxiter, method)
    return InverseResult(static=static, excitation=static.act, act=static.act,
                         force=static.force, sim_pose_error=static.pose_error, q=static.q)


# --------------------------------------------------------------------------------------------
# box-constrained Levenberg–Marquardt for few-residual problems
# --------------------------------------------------------------------------------------------


class LMResult(eqx.Module):
    """Solution of :func:`box_levenberg_marquardt`; failure is a value, nothing raises."""

    x: jax.Array            # (n,) the solution, inside the bounds
    residual: jax.Array     # (nres,) r(x)
    cost: jax.Array         # () ½‖r‖² + ½ ε‖x‖²
    iterations: jax.Array   # () steps tried (one residual and Jacobian evaluation each)
    converged: jax.Array    # () bool: ½‖r‖² below atol, or a relative cost decrease below rtol


def _box_step(jac, g, lam, eps, lo, hi, passes):
    """Minimise ``gᵀδ + ½ δᵀ (JᵀJ + (ε+λ) I) δ`` over ``lo ≤ δ ≤ hi`` (lo ≤ 0 ≤ hi).

    Active set: variables at a bound that the gradient pushes outward are fixed there, the
    free ones solved exactly by Woodbury in the residual space, ``(J_fᵀJ_f + μI)⁻¹ =
    (I − J_fᵀ (J_f J_fᵀ + μI)⁻¹ J_f)/μ`` — an nres × nres solve (well conditioned in float32
    whatever the pose weight), never an n × n one; ``passes`` rounds of fix / solve / clip."""
    mu = eps + lam
    nres = jac.shape[0]

    def solve_free(free, delta_fixed):
        jf = jac * free[None, :]
        rhs = jnp.where(free, -g - jac.T @ (jac @ delta_fixed), 0.0)
        small = jf @ jf.T + mu * jnp.eye(nres, dtype=jac.dtype)
        x = (rhs - jf.T @ jnp.linalg.solve(small, jf @ rhs)) / mu
        return jnp.where(free, x, delta_fixed)

    def body(_, delta):
        grad = g + jac.T @ (jac @ delta) + mu * delta
        at_lo = (delta <= lo) & (grad > 0)
        at_hi = (delta >= hi) & (grad < 0)
        fixed = jnp.where(at_lo, lo, jnp.where(at_hi, hi, 0.0))
        return jnp.clip(solve_free(~(at_lo | at_hi), fixed), lo, hi)

    delta0 = jnp.clip(solve_free(jnp.ones_like(g, dtype=bool), jnp.zeros_like(g)), lo, hi)
    return jax.lax.fori_loop(0, passes, body, delta0)


def box_levenberg_marquardt(residual_fn, x0, lo, hi, effort: float = 0.0, maxiter: int = 30,
                            rtol: float = 1e-6, atol: float = 0.0, passes: int = 8,
                            lam0: float = 1e-2, exact_jacobians: int | None = None) -> LMResult:
    """``min ½‖r(x)‖² + ½ ε‖x‖²`` over ``lo ≤ x ≤ hi`` by Levenberg–Marquardt with the box
    handled by an active set inside each step (:func:`_box_step`).

    Made for a few residuals and many unknowns (a final pose, 3 residuals, from 72 constant
    excitations): the Jacobian is one forward pass and a batch of ``nres`` reverse passes
    (``vmap`` of the VJP; about 1.5 gradients for 3 residuals, since the dynamics' linear
    solves are differentiated implicitly, :func:`facejax.neck.dynamics.spd_solve`). The loop
    body evaluates the residual and Jacobian at one point — the start, then each trial step,
    kept when it lowers the cost — so the rollout appears once in the compiled program. Damping
    λ (relative to the largest ``diag(JᵀJ)`` at ``x0``) is divided by 3 on an accepted step and
    multiplied by 4 on a rejected one. At most ``maxiter`` steps. Traceable; jit the caller.

    ``exact_jacobians`` (static; None: always exact): after that many exact evaluations, trial
    points get the residual alone (one forward pass, several times cheaper than the reverse
    passes) and a Broyden secant update of the Jacobian, ``J += (Δr − J δ) δᵀ / δᵀδ``; a
    rejected secant step re-evaluates the current point exactly before the next trial. On the
    neck's final-pose problem this reaches the same tolerance in about 3/4 of the time.
    """
    dtype = x0.dtype
    nres = jax.eval_shape(residual_fn, x0).shape[0]

    def cost_of(r, x):
        return 0.5 * jnp.sum(r * r) + 0.5 * effort * jnp.sum(x * x)

    def value_jac(c):
        r, vjp = jax.vjp(residual_fn, c["p"])
        jac = jax.vmap(lambda e: vjp(e)[0])(jnp.eye(nres, dtype=r.dtype))
        return r, jac

    def value_secant(c):
        r = residual_fn(c["p"])
        d = c["p"] - c["x"]
        jac = c["jac"] + jnp.outer(r - c["r"] - c["jac"] @ d, d) / jnp.maximum(d @ d, 1e-300)
        return r, jac

    def cond(c):
        return (c["k"] <= maxiter) & ~c["done"]

    def body(c):
        if exact_jacobians is None:
            secant = jnp.asarray(False)
            r_p, j_p = value_jac(c)
        else:
            secant = (c["k"] >= exact_jacobians) & ~c["refresh"]
            r_p, j_p = jax.lax.cond(secant, value_secant, value_jac, c)
        c_p = cost_of(r_p, c["p"])
        first = c["k"] == 0
        again = c["refresh"]  # the current point itself, evaluated exactly
        ok = jnp.isfinite(c_p) & ((c_p < c["cost"]) | again)
        slow = ok & ~first & ~again & ((c["cost"] - c_p) <= rtol * c["cost"])
        x = jnp.where(ok, c["p"], c["x"])
        r = jnp.where(ok, r_p, c["r"])
        jac = jnp.where(ok, j_p, c["jac"])
        cost = jnp.where(ok, c_p, c["cost"])
        scale = jnp.where(first, jnp.maximum(jnp.max(jnp.sum(j_p * j_p, axis=0)), 1e-30),
                          c["scale"])
        lam = jnp.where(first | again, c["lam"],
                        jnp.where(ok, c["lam"] / 3.0, c["lam"] * 4.0))
        done = slow | (0.5 * jnp.sum(r * r) <= atol) | (lam > 1e12) | (first & ~ok)
        refresh = secant & ~ok
        delta = _box_step(jac, jac.T @ r + effort * x, lam * scale, effort, lo - x, hi - x,
                          passes)
        p = jnp.where(refresh, x, jnp.clip(x + delta, lo, hi))
        return {"k": c["k"] + 1, "p": p, "x": x, "r": r, "jac": jac, "cost": cost, "lam": lam,
                "scale": scale, "done": done, "refresh": refresh}

    init = {"k": jnp.asarray(0), "p": x0, "x": x0, "r": jnp.zeros(nres, dtype),
            "jac": jnp.zeros((nres, x0.shape[0]), dtype), "cost": jnp.asarray(jnp.inf, dtype),
            "lam": jnp.asarray(lam0, dtype), "scale": jnp.asarray(1.0, dtype),
            "done": jnp.asarray(False), "refresh": jnp.asarray(False)}
    out = jax.lax.while_loop(cond, body, init)
    return LMResult(x=out["x"], residual=out["r"], cost=out["cost"],
                    iterations=jnp.maximum(out["k"] - 1, 0), converged=out["done"])


class ReachResult(eqx.Module):
    """Constant excitations that bring the skull to a target orientation after a rollout."""

    excitation: jax.Array   # (nmuscle,)
    pose_error: jax.Array   # () rad, facejax's rollout vs the target
    lm: LMResult


def _to_float32(tree):
    return jax.tree_util.tree_map(
        lambda a: a.astype(jnp.float32) if eqx.is_inexact_array(a) else a, tree)


def _reach(model, state0, r_target, steps, u0, sigma, effort, maxiter, pose_tol,
           exact_jacobians) -> ReachResult:
    def residual(u):
        st = D.final_state(model, state0, u, steps)
        return pose_residual(C.skull_rotation(model, st.q), r_target) / sigma

    zero, one = jnp.zeros_like(u0), jnp.ones_like(u0)
    # stop on the pose alone: the effort term sets a cost floor, so a relative-decrease test
    # would stop before the pose tolerance is met
    lm = box_levenberg_marquardt(residual, u0, zero, one, effort=2.0 * effort, maxiter=maxiter,
                                 atol=0.5 * (pose_tol / sigma) ** 2, rtol=0.0,
                                 exact_jacobians=exact_jacobians)
    # ‖residual‖ σ = 2 sin(θ/2): the angle from the last residual, without another rollout
    angle = 2.0 * jnp.arcsin(jnp.clip(0.5 * sigma * jnp.linalg.norm(lm.residual), 0.0, 1.0))
    return ReachResult(excitation=lm.x, pose_error=angle, lm=lm)


@eqx.filter_jit
def reach_pose(model: D.NeckModel, state0: D.NeckState, r_target, steps: int, u0,
               sigma: float = DYNAMIC_SIGMA, effort: float = 1e-4, maxiter: int = 30,
               pose_tol: float = 1e-5, exact_jacobians: int | None = 2,
               float32_tol: float | None = None) -> ReachResult:
    """72 constant excitations in [0, 1] whose ``steps``-step rollout from ``state0`` ends with
    the skull at ``r_target`` (3, 3): ``min ‖ρ(R(q_T), R_*)‖²/σ² + ε Σu²`` (ρ:
    :func:`pose_residual`) by :func:`box_levenberg_marquardt` (3 residuals; Jacobians through
    the rollout, exact for the first ``exact_jacobians`` evaluations and after a rejected
    step, Broyden-updated otherwise; None: always exact). Stops when the pose error is below
    ``pose_tol`` (rad). ``steps`` is static. Jitted entry point.

    ``float32_tol`` (rad), for a float64 model: iterate on a float32 copy of the model down to
    that pose error first (its rollout costs half, measured on 2 cores), then refine in float64
    from there (iterative refinement: the float64 phase fixes what float32 rounding left). The
    result's ``lm.iterations`` counts both phases."""
    if float32_tol is None or model.dt.dtype == jnp.float32:
        return _reach(model, state0, r_target, steps, u0, sigma, effort, maxiter, pose_tol,
                      exact_jacobians)
    dtype = model.dt.dtype
    coarse = _reach(_to_float32(model), _to_float32(state0), r_target.astype(jnp.float32),
                    steps, u0.astype(jnp.float32), sigma, effort, maxiter, float32_tol,
                    exact_jacobians)
    # From a close start one exact Jacobian, then secant updates, finish the job.
    fine = _reach(model, state0, r_target, steps, coarse.excitation.astype(dtype), sigma,
                  effort, maxiter, pose_tol, None if exact_jacobians is None else 1)
    return eqx.tree_at(lambda r: r.lm.iterations, fine,
                       fine.lm.iterations + coarse.lm.iterations)


def unreachable_frames(static: C.StaticSolution) -> np.ndarray:
    """Indices of frames whose pose or torque the muscles cannot produce."""
    pose = np.degrees(np.asarray(static.pose_error)) > UNREACHABLE_POSE_DEG
    torque = np.abs(np.asarray(static.residual)).max(axis=-1) > UNREACHABLE_TORQUE
    return np.nonzero(pose | torque)[0]


# --------------------------------------------------------------------------------------------
# outputs (host side)
# --------------------------------------------------------------------------------------------


def write_table_csv(path, times, names, values) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time", *names])
        for t, row in zip(times, np.asarray(values), strict=True):
            w.writerow([f"{t:.6f}", *(f"{v:.8g}" for v in row)])


def write_sto(path, times, names, values, title: str, degrees: bool = False) -> None:
    """OpenSim Storage (.sto) table: version-1 header, ``endheader``, tab-separated columns."""
    values = np.asarray(values)
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        fh.write(f"{title}\nversion=1\nnRows={len(times)}\nnColumns={len(names) + 1}\n")
        fh.write(f"inDegrees={'yes' if degrees else 'no'}\nendheader\n")
        fh.write("\t".join(["time", *names]) + "\n")
        for t, row in zip(times, values, strict=True):
            fh.write("\t".join([f"{t:.6f}", *(f"{v:.8g}" for v in row)]) + "\n")


def write_outputs(out_dir, model: D.NeckModel, times, res: InverseResult) -> dict:
    """Write the inverse's tables into ``out_dir``; return the summary dict."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = list(model.muscle_names)
    dof = [f"{b}_{a}" for b in model.body_names for a in ("flex", "lat", "axial")]
    times = np.asarray(times, dtype=float)
    write_table_csv(out / "activations.csv", times, names, res.act)
    write_table_csv(out / "excitations.csv", times, names, res.excitation)
    write_table_csv(out / "forces.csv", times, names, res.force)
    write_table_csv(out / "static_activations.csv", times, names, res.static.act)
    write_table_csv(out / "residuals.csv", times, dof, res.static.residual)
    write_sto(out / "activations.sto", times, names, res.act, "neck_activations")
    write_sto(out / "forces.sto", times, names, res.force, "neck_forces")
    unreach = unreachable_frames(res.static)
    err = np.degrees(np.asarray(res.sim_pose_error))
    return {
        "frames": int(len(times)),
        "static_pose_error_deg_max": float(np.degrees(np.max(np.asarray(res.static.pose_error)))),
        "static_residual_torque_max_Nm": float(np.abs(np.asarray(res.static.residual)).max()),
        "sim_pose_rmse_deg": float(math.sqrt(float(np.mean(err**2)))),
        "sim_pose_error_deg_max": float(err.max()),
        "unreachable_frames": [int(i) for i in unreach],
        "mean_activation": float(np.mean(np.asarray(res.act))),
    }
