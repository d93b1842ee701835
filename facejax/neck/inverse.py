"""Muscle activations from head motion.

Input: a sequence of skull orientations (a ``head_pose.csv`` from ``facejax track`` or any CSV
with a ``time`` column and one of the orientation column sets of :func:`read_head_pose`).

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
   ``min Σ_k ‖e(R(q(t_k)), R_k)‖² / σ² + λ Σ u²`` over ``u ∈ [0, 1]``, by ``jaxopt.LBFGSB`` on
   gradients through the whole rollout, warm-started from the static solution.

Outputs (:func:`write_outputs`): ``activations.csv``/``.sto``, ``forces.csv``/``.sto`` (OpenSim
Storage tables: header, ``endheader``, tab-separated columns), ``residuals.csv`` and a summary.
"""

from __future__ import annotations

import csv
import math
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


def _euler_np(flex, lat, axial):
    return np.stack([np.asarray(C.euler_to_matrix(float(a), float(b), float(c)))
                     for a, b, c in zip(flex, lat, axial, strict=True)])


def read_head_pose(path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``time`` (T,) and skull orientations (T, 3, 3) from a CSV (see ORIENTATION_COLUMNS)."""
    path = Path(path)
    if not path.exists():
        raise FacejaxError(f"{path}: no such file")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise FacejaxError(f"{path}: no rows")
    cols = set(rows[0].keys())
    if "time" not in cols:
        raise FacejaxError(f"{path}: missing column 'time'")
    for names in ORIENTATION_COLUMNS:
        if set(names) <= cols:
            break
    else:
        raise FacejaxError(f"{path}: need orientation columns, one of "
                           + "; ".join(",".join(n) for n in ORIENTATION_COLUMNS))
    try:
        t = np.array([float(r["time"]) for r in rows])
        v = np.array([[float(r[n]) for n in names] for r in rows])
    except ValueError as err:
        raise FacejaxError(f"{path}: non-numeric value ({err})") from None
    if not np.all(np.isfinite(v)) or not np.all(np.isfinite(t)):
        raise FacejaxError(f"{path}: non-finite value")
    if len(t) < 3:
        raise FacejaxError(f"{path}: need at least 3 frames, got {len(t)}")
    if np.any(np.diff(t) <= 0):
        raise FacejaxError(f"{path}: time must increase strictly")
    if names[0] == "qw":
        r = quat_to_matrix(v)
    elif names[0] == "flex":
        r = _euler_np(v[:, 0], v[:, 1], v[:, 2])
    else:
        if names[0].endswith("_deg"):
            v = np.radians(v)
        r = _euler_np(v[:, 0], v[:, 2], v[:, 1])  # pitch, roll, yaw → flex, lat, axial
    return t, r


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


def _dyn_loss(u_frames, model, state0, r_seq, steps_per_frame):
    frames = simulate_frames(model, state0, u_frames, steps_per_frame)
    rs = jax.vmap(lambda q: C.skull_rotation(model, q))(frames.q)
    e = jax.vmap(C.orientation_error)(rs, r_seq)
    return (jnp.sum(e * e) / DYNAMIC_SIGMA**2 + DYNAMIC_EFFORT * jnp.sum(u_frames**2)) \
        / r_seq.shape[0]


@eqx.filter_jit
def _dynamic_fit(model, state0, r_seq, u0, steps_per_frame, maxiter):
    def loss(u, model, state0, r_seq):
        return _dyn_loss(u, model, state0, r_seq, steps_per_frame)

    solver = jaxopt.LBFGSB(fun=loss, maxiter=maxiter, tol=1e-6, history_size=20,
                           implicit_diff=False)
    bounds = (jnp.zeros_like(u0), jnp.ones_like(u0))
    u, state = solver.run(u0, bounds, model, state0, r_seq)
    frames = simulate_frames(model, state0, u, steps_per_frame)
    rs = jax.vmap(lambda q: C.skull_rotation(model, q))(frames.q)
    err = jax.vmap(C.rotation_angle)(rs, r_seq)
    l, ld = jax.vmap(lambda q, qd: D.muscle_velocity(model, q, qd))(frames.q, frames.qd)
    f = jax.vmap(lambda a, ll, lld: D.muscle_tension(model, a, ll, lld))(frames.act, l, ld)
    return u, frames, err, f, state.iter_num


def dynamic_inverse(model: D.NeckModel, times, r_seq, static: C.StaticSolution,
                    maxiter: int = 60) -> InverseResult:
    """Refine per-frame excitations through the simulated dynamics (see the module notes)."""
    n = frame_steps(model, times)
    dtype = model.dt.dtype
    state0 = D.NeckState(q=static.q[0], qd=jnp.zeros_like(static.q[0]), act=static.act[0],
                         t=jnp.zeros((), dtype))
    u, frames, err, f, _ = _dynamic_fit(model, state0, jnp.asarray(r_seq, dtype),
                                        jnp.asarray(static.act, dtype), n, maxiter)
    return InverseResult(static=static, excitation=u, act=frames.act, force=f,
                         sim_pose_error=err, q=frames.q)


def fit_sequence(model: D.NeckModel, times, r_seq, tone: float = 0.0, dynamic: bool = True,
                 maxiter: int = 60) -> InverseResult:
    """Static then (optionally) dynamic inverse of a skull orientation sequence."""
    static = static_inverse(model, times, r_seq, tone)
    if dynamic:
        return dynamic_inverse(model, times, r_seq, static, maxiter)
    return InverseResult(static=static, excitation=static.act, act=static.act,
                         force=static.force, sim_pose_error=static.pose_error, q=static.q)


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
