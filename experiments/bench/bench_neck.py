"""Neck benchmark: facejax vs C MuJoCo and MJX on CPU, all on the exported model, in one run.

    python experiments/bench/bench_neck.py [--json PATH] [--quick] [--no-mjx-grad]
                                           [--scipy-time-cap S] [--scipy-maxiter N]

The model is the default neck with MuJoCo's muscle curves (``curves="mujoco"``, the only muscle
MJCF can express) and no joint-limit penalty (MuJoCo's limits are a different, constraint-based
law; both vanish inside the range), exported with :func:`facejax.neck.mjcf.to_mjcf` from its
float64 parameters. facejax runs float32 (jax's default) except in the inverse (below), C MuJoCo
float64, MJX float32. Every jitted program is compiled before it is timed; compile times are
reported beside.

- ``steps_per_s`` (facejax, jitted ``lax.scan``), ``mujoco_steps_per_s`` (``mj_step`` loop),
  ``mjx_steps_per_s`` (``mjx.step`` in a jitted ``lax.scan``; mujoco-mjx from the ``mujoco``
  extra), 1000 steps at constant excitation 0.2, and the ratios. ``mjx_max_qpos_diff_vs_c``
  checks MJX against C MuJoCo.
- ``grad_s`` / ``grad_compile_s``: gradient of a final-pose loss with respect to the 72
  (constant) excitations through 100 steps, facejax reverse mode; ``grad_finite``, and
  ``grad_rel_err_vs_mujoco_fd`` against central differences of the same loss on float64 C
  MuJoCo rollouts (the reference; float32 round-off sets the floor).
- MJX's gradient of the same kind of loss through 100 steps, with one compiled program and the
  model as an argument: ``mjx_grad_finite`` for MuJoCo's default muscle (``dynprm[2] = 0``, the
  hard activation/deactivation switch: its reverse-mode derivative is NaN — ``0 · ∞`` in the
  unselected ``where`` branch) and ``mjx_grad_finite_smoothed`` for the exported model
  (``dynprm[2] = 0.1``, the smooth blend facejax uses), with its error against the same
  finite-difference reference (``mjx_grad_rel_err_vs_mujoco_fd``) and ``grad_rel_diff_vs_mjx``.
- Inverse: a reachable target — the skull orientation after 0.5 s of the constant excitations
  that tension control (:func:`facejax.neck.control.tension_control`) gives for 10° flexion and
  10° axial rotation, rolled out in C MuJoCo from the rest state — is recovered from
  ``u0 = 0.1``, both minimising ``‖ρ‖²/σ² + ε Σu²`` (ρ = 2 sin(θ/2) n, the quaternion residual
  of :func:`facejax.neck.inverse.pose_residual`, σ = 1 mrad, ε = 1e-4) over ``u ∈ [0, 1]⁷²``:
  (a) facejax, :func:`facejax.neck.inverse.reach_pose` — box-constrained Levenberg–Marquardt
  on Jacobians through the jitted 500-step rollout (3 residuals: one forward pass and a batch
  of three reverse passes for each of the first two evaluations and after a rejected step, a
  forward pass and a Broyden update otherwise), in float64 like the C MuJoCo it is compared
  with, stopping below 1e-8 rad, its iterations down to 1e-4 rad run on a float32 copy of the
  model (``float32_tol``: iterative refinement, the float64 phase removes float32's rounding)
  (``inverse_s`` after compilation, ``inverse_compile_s`` beside), and the same purely in
  float32 stopping below 1e-6 rad (``inverse_f32_*``); (b)
  ``scipy.optimize.minimize(method="L-BFGS-B")`` with 2-point finite-difference gradients
  (73 C MuJoCo rollouts per gradient), capped at ``--scipy-maxiter`` iterations and
  ``--scipy-time-cap`` seconds (``scipy_fd_stopped_by`` says what stopped it); its pose error
  after every iteration is logged (``scipy_fd_history_s_err``, the logging's own rollouts not
  timed) to give the speedup at equal error. Every ``*_pose_err_rad`` is the geodesic angle
  between the target and the skull after a **C MuJoCo** rollout of the recovered excitations,
  one judge for all.

Run time: 4–8 minutes on 2 shared cores, half of it compiling MJX's gradient
(``--no-mjx-grad`` skips that part; ``--quick`` is a 1.5-minute smoke run).

Targets (issue 8): faster than MJX on this CPU; a finite gradient where MJX's default muscle
returns NaN, compiling in under 20 s; the inverse ≥ 30× faster than the scipy-FD baseline at a
smaller pose error.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

from facejax.xla_flags import set_xla_cpu_flags

set_xla_cpu_flags()  # before jax is imported (MJX's deep chain stalls XLA:CPU without it)

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

from facejax.atomic import write_json  # noqa: E402
from facejax.neck import control as C  # noqa: E402
from facejax.neck import dynamics as D  # noqa: E402
from facejax.neck import inverse as I  # noqa: E402
from facejax.neck import mjcf  # noqa: E402

SIGMA = 1e-3          # rad; pose weight of the inverse loss (1 unit per mrad²)
EFFORT = 1e-4         # weight of Σu² in the inverse loss (a tie-breaker only)
STEPS = 1000          # steps for the steps/s figures
GRAD_STEPS = 100      # steps the gradients go through
INVERSE_STEPS = 500   # 0.5 s at dt = 1 ms
TARGET_DEG = (10.0, 0.0, 10.0)   # flex, lat, axial of the tension-control target
U0 = 0.1              # initial guess of both inverses
POSE_TOL = 1e-8       # rad; facejax's float64 inverse stops below this pose error
POSE_TOL_F32 = 1e-6   # rad; the float32 one (near float32's resolution of a rotation)
FLOAT32_TOL = 1e-4    # rad; the float64 inverse iterates in float32 down to this error first
TARGETS = {"ratio_vs_mjx": 1.0, "grad_compile_s_max": 20.0, "inverse_speedup": 30.0}


def bench_model(dtype):
    """The default neck with MuJoCo's curves and no joint-limit penalty, in ``dtype``."""
    model = D.make_neck(curves="mujoco", dtype=dtype)
    return eqx.tree_at(lambda m: m.joint_limit_k, model, jnp.asarray(0.0, dtype))


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def aot(fn, *args):
    """(compiled, compile seconds) of ``jax.jit(fn)`` for ``args``."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t


def timed(fn, *args, repeat: int = 3):
    """(result, best wall seconds over ``repeat`` runs)."""
    best, out = math.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return out, best


def vee_err(r, r_target):
    e = r_target.T @ r
    return 0.5 * np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])


def pose_residual(r, r_target):
    """numpy twin of :func:`facejax.neck.inverse.pose_residual`: 2 sin(θ/2) n."""
    c = 0.5 * (np.trace(r_target.T @ r) - 1.0)
    return vee_err(r, r_target) / np.sqrt(max(0.5 * (1.0 + c), 1e-6))


def angle_between(r, r_target) -> float:
    c = (np.trace(r_target.T @ r) - 1.0) / 2.0
    s = np.linalg.norm(vee_err(r, r_target))
    return float(np.arctan2(s, c))


class MjRollout:
    """C MuJoCo rollouts of constant controls from the rest state (``qpos0``)."""

    def __init__(self, mj):
        self.mj = mj
        self.d = mujoco.MjData(mj)
        self.sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "skull")
        self.calls = 0

    def skull(self, u, steps: int) -> np.ndarray:
        d = self.d
        mujoco.mj_resetData(self.mj, d)
        d.ctrl[:] = u
        for _ in range(steps):
            mujoco.mj_step(self.mj, d)
        mujoco.mj_kinematics(self.mj, d)   # mj_step leaves xmat at the pose before the last step
        self.calls += 1
        return d.xmat[self.sid].reshape(3, 3).copy()


def bench_forward(model, mj, res):
    log("forward: facejax, C MuJoCo")
    s0 = D.rest_state(model)
    u = jnp.full((STEPS, model.nmuscle), 0.2, model.dt.dtype)
    sim, res["sim_compile_s"] = aot(lambda s, x: D.rollout(model, s, x)[0], s0, u)
    st, sec = timed(sim, s0, u)
    res["steps_per_s"] = STEPS / sec
    d = mujoco.MjData(mj)
    best = math.inf
    for _ in range(3):
        mujoco.mj_resetData(mj, d)
        d.ctrl[:] = 0.2
        t = time.perf_counter()
        for _ in range(STEPS):
            mujoco.mj_step(mj, d)
        best = min(best, time.perf_counter() - t)
    res["mujoco_steps_per_s"] = STEPS / best
    res["ratio_vs_mujoco"] = res["steps_per_s"] / res["mujoco_steps_per_s"]
    res["facejax_f32_max_qpos_diff_vs_c"] = float(np.abs(np.asarray(st.q) - d.qpos).max())
    return d.qpos.copy()


def grad_loss_facejax(model, r_target):
    s0 = D.rest_state(model)

    def loss(uc):
        st, _ = D.rollout(model, s0, jnp.broadcast_to(uc, (GRAD_STEPS, model.nmuscle)))
        e = C.orientation_error(C.skull_rotation(model, st.q), r_target)
        return jnp.sum(e * e) / SIGMA**2
    return loss


def fd_grad_mujoco(runner, r_target, u0, h: float = 1e-6) -> np.ndarray:
    """Central finite differences of the same loss on float64 C MuJoCo rollouts (the reference
    gradient; 144 rollouts of GRAD_STEPS steps)."""
    def loss(u):
        e = vee_err(runner.skull(u, GRAD_STEPS), r_target)
        return float(np.sum(e * e) / SIGMA**2)
    u0 = np.asarray(u0, dtype=float)
    g = np.zeros_like(u0)
    for i in range(len(u0)):
        du = np.zeros_like(u0)
        du[i] = h
        g[i] = (loss(u0 + du) - loss(u0 - du)) / (2 * h)
    return g


def bench_grad(model, runner, res, r_target, u0):
    log("gradient: facejax, and central differences on C MuJoCo as the reference")
    g, res["grad_compile_s"] = aot(jax.grad(grad_loss_facejax(model, r_target)), u0)
    gv, res["grad_s"] = timed(g, u0)
    gv = np.asarray(gv, dtype=float)
    res["grad_finite"] = bool(np.all(np.isfinite(gv)))
    g_ref = fd_grad_mujoco(runner, np.asarray(r_target, dtype=float), u0)
    res["grad_rel_err_vs_mujoco_fd"] = float(np.linalg.norm(gv - g_ref) / np.linalg.norm(g_ref))
    return gv, g_ref


def bench_mjx(model, mj, xml_hard, res, q_c, r_target, u0, g_fj, g_ref, do_grad: bool):
    try:
        from mujoco import mjx
    except ImportError as err:
        res["mjx_steps_per_s"] = None
        res["mjx_grad_finite"] = None
        res["mjx_note"] = f"mujoco.mjx not importable ({err}); install the 'mujoco' extra"
        return
    log("forward: MJX (compiling)")
    res["mjx_version"] = getattr(mjx, "__version__", mujoco.__version__)
    m = mjx.put_model(mj)
    d0 = mjx.make_data(m)

    def roll(mm, c, n):
        dd = d0.replace(ctrl=c)
        dd, _ = jax.lax.scan(lambda x, _: (mjx.step(mm, x), None), dd, None, length=n)
        return dd

    c = jnp.full(model.nmuscle, 0.2, jnp.float32)
    sim, res["mjx_sim_compile_s"] = aot(lambda mm, cc: roll(mm, cc, STEPS).qpos, m, c)
    q_mjx, sec = timed(sim, m, c)
    res["mjx_steps_per_s"] = STEPS / sec
    res["ratio_vs_mjx"] = res["steps_per_s"] / res["mjx_steps_per_s"]
    res["mjx_max_qpos_diff_vs_c"] = float(np.abs(np.asarray(q_mjx) - q_c).max())
    if not do_grad:
        res["mjx_grad_finite"] = None
        res["mjx_note"] = "MJX gradient skipped (--no-mjx-grad)"
        return
    log("gradient: MJX, one compile for MuJoCo's default muscle and the exported smooth one")
    sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "skull")
    rt = jnp.asarray(r_target, jnp.float32)

    def loss(mm, cc):
        r = roll(mm, cc, GRAD_STEPS).xmat[sid]
        e = C.orientation_error(r, rt)
        return jnp.sum(e * e) / SIGMA**2

    m_hard = mjx.put_model(mujoco.MjModel.from_xml_string(xml_hard))
    g, res["mjx_grad_compile_s"] = aot(jax.grad(loss, argnums=1), m, u0)
    g_smooth, res["mjx_grad_s"] = timed(g, m, u0, repeat=1)
    g_hard, _ = timed(g, m_hard, u0, repeat=1)
    g_smooth, g_hard = np.asarray(g_smooth), np.asarray(g_hard)
    res["mjx_grad_finite"] = bool(np.all(np.isfinite(g_hard)))
    res["mjx_grad_nan_count"] = int(np.sum(~np.isfinite(g_hard)))
    res["mjx_grad_finite_smoothed"] = bool(np.all(np.isfinite(g_smooth)))
    res["mjx_grad_rel_err_vs_mujoco_fd"] = float(np.linalg.norm(g_smooth - g_ref)
                                                 / np.linalg.norm(g_ref))
    res["grad_rel_diff_vs_mjx"] = float(np.linalg.norm(g_fj - g_smooth) / np.linalg.norm(g_smooth))


def tension_target(model, runner):
    """The skull orientation reached after 0.5 s from rest under the tension-control
    activations of TARGET_DEG (reachable by construction), and those activations."""
    r_des = C.euler_to_matrix(*[math.radians(v) for v in TARGET_DEG])
    sol = C.tension_control(model, r_des, 0.0)
    u_true = np.clip(np.asarray(sol.act, dtype=float), 0.0, 1.0)
    r_goal = runner.skull(u_true, INVERSE_STEPS)
    return u_true, r_goal, float(sol.pose_error)


def facejax_inverse(model, r_goal, maxiter: int, pose_tol: float):
    """(compile s, solve s, excitations, iterations, converged) of :func:`reach_pose`."""
    s0 = D.rest_state(model)
    r_goal_j = jnp.asarray(r_goal, model.dt.dtype)
    x0 = jnp.full(model.nmuscle, U0, model.dt.dtype)

    def run(x):
        out = I.reach_pose(model, s0, r_goal_j, INVERSE_STEPS, x, sigma=SIGMA, effort=EFFORT,
                           maxiter=maxiter, pose_tol=pose_tol, float32_tol=FLOAT32_TOL)
        return out.excitation, out.lm.iterations, out.lm.converged

    fit, compile_s = aot(run, x0)
    (uf, iters, conv), solve_s = timed(fit, x0, repeat=2)
    return compile_s, solve_s, np.asarray(uf, dtype=float), int(iters), bool(conv)


def bench_inverse(model, runner, res, maxiter: int, scipy_maxiter: int, time_cap: float):
    log("inverse: target from tension control")
    u_true, r_goal, static_err = tension_target(model, runner)
    res["inverse_target_deg"] = list(TARGET_DEG)
    res["inverse_target_angle_from_rest_rad"] = angle_between(r_goal, np.eye(3))
    res["inverse_target_static_pose_err_rad"] = static_err
    res["inverse_target_mean_excitation"] = float(u_true.mean())
    n = model.nmuscle
    # float64, like the C MuJoCo rollouts it is judged by and compared with (float32 facejax
    # agrees with C MuJoCo to ~1e-7 rad along these trajectories, which would floor its error)
    log("inverse: facejax box-constrained Levenberg-Marquardt, float64 (compile, then time)")
    with jax.enable_x64(True):
        model64 = bench_model(jnp.float64)
        (res["inverse_compile_s"], res["inverse_s"], uf, res["inverse_iters"],
         res["inverse_converged"]) = facejax_inverse(model64, r_goal, maxiter, POSE_TOL)
    res["inverse_dtype"] = "float64"
    res["inverse_pose_tol_rad"] = POSE_TOL
    res["inverse_pose_err_rad"] = angle_between(runner.skull(uf, INVERSE_STEPS), r_goal)
    log("inverse: facejax, float32 (compile, then time)")
    (res["inverse_f32_compile_s"], res["inverse_f32_s"], uf32, res["inverse_f32_iters"],
     _) = facejax_inverse(model, r_goal, maxiter, POSE_TOL_F32)
    res["inverse_f32_pose_err_rad"] = angle_between(runner.skull(uf32, INVERSE_STEPS), r_goal)

    def fd_loss(x):
        e = pose_residual(runner.skull(x, INVERSE_STEPS), r_goal)
        return float(np.sum(e * e) / SIGMA**2 + EFFORT * np.sum(x * x))

    log(f"inverse: scipy L-BFGS-B, FD gradients on C MuJoCo (cap {scipy_maxiter} iterations, "
        f"{time_cap:g} s)")
    history = []               # (seconds without the callback's own rollouts, pose error)
    clock = {"t0": time.perf_counter(), "callback": 0.0, "capped": False}

    def callback(intermediate_result):
        t = time.perf_counter()
        elapsed = t - clock["t0"] - clock["callback"]
        history.append((elapsed, angle_between(runner.skull(intermediate_result.x,
                                                            INVERSE_STEPS), r_goal)))
        clock["callback"] += time.perf_counter() - t
        if elapsed > time_cap:
            clock["capped"] = True
            raise StopIteration

    runner.calls = 0
    out = scipy.optimize.minimize(fd_loss, np.full(n, U0), method="L-BFGS-B",
                                  bounds=[(0.0, 1.0)] * n, callback=callback,
                                  options={"maxiter": scipy_maxiter})
    res["scipy_fd_inverse_s"] = time.perf_counter() - clock["t0"] - clock["callback"]
    res["scipy_fd_iters"] = int(out.nit)
    res["scipy_fd_rollouts"] = runner.calls - len(history)
    res["scipy_fd_stopped_by"] = ("time cap" if clock["capped"] else
                                  "iteration cap" if out.nit >= scipy_maxiter else
                                  "converged (" + str(out.message) + ")")
    res["scipy_fd_caps"] = {"maxiter": scipy_maxiter, "time_s": time_cap}
    res["scipy_fd_pose_err_rad"] = angle_between(runner.skull(out.x, INVERSE_STEPS), r_goal)
    res["scipy_fd_history_s_err"] = [[round(t, 3), e] for t, e in history]
    res["inverse_speedup"] = res["scipy_fd_inverse_s"] / res["inverse_s"]
    res["inverse_f32_speedup"] = res["scipy_fd_inverse_s"] / res["inverse_f32_s"]
    res["inverse_err_ratio_scipy_over_facejax"] = (res["scipy_fd_pose_err_rad"]
                                                  / max(res["inverse_pose_err_rad"], 1e-300))
    # the speedup at equal accuracy: when did scipy first reach facejax float32's error?
    reached = [t for t, e in history if e <= res["inverse_f32_pose_err_rad"]]
    res["scipy_fd_time_to_f32_err_s"] = reached[0] if reached else None
    res["inverse_f32_speedup_at_equal_err"] = (reached[0] / res["inverse_f32_s"] if reached
                                               else None)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", help="write the results as JSON here")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: no MJX gradient, 3 inverse iterations, scipy capped at 2")
    ap.add_argument("--no-mjx-grad", action="store_true",
                    help="skip MJX's gradient (its compile takes minutes on 2 cores)")
    ap.add_argument("--inverse-iters", type=int, default=20,
                    help="cap on facejax's Levenberg-Marquardt iterations")
    ap.add_argument("--scipy-maxiter", type=int, default=30, help="cap on scipy's iterations")
    ap.add_argument("--scipy-time-cap", type=float, default=120.0,
                    help="cap on scipy's wall time (s), checked after each iteration")
    args = ap.parse_args()
    if args.quick:
        args.no_mjx_grad, args.inverse_iters, args.scipy_maxiter = True, 3, 2
    t_all = time.perf_counter()
    res: dict = {"processor": platform.processor() or platform.machine(),
                 "cpu_count": os.cpu_count(), "loadavg_start": os.getloadavg()[0],
                 "jax": jax.__version__, "backend": jax.default_backend(),
                 "mujoco": mujoco.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
                 "quick": args.quick}
    model = bench_model(jnp.float32)
    with jax.enable_x64(True):   # export the exact (float64) parameters, not float32-rounded
        xml = mjcf.to_mjcf(bench_model(jnp.float64), export_limits=False)
        xml_hard = mjcf.to_mjcf(bench_model(jnp.float64), export_limits=False, smoothing=0.0)
    mj = mujoco.MjModel.from_xml_string(xml)
    runner = MjRollout(mj)
    q_c = bench_forward(model, mj, res)
    r_grad = np.asarray(C.euler_to_matrix(0.05, 0.0, 0.05))
    u0 = jnp.full(model.nmuscle, 0.15, jnp.float32)
    g_fj, g_ref = bench_grad(model, runner, res, jnp.asarray(r_grad, model.dt.dtype), u0)
    bench_mjx(model, mj, xml_hard, res, q_c, r_grad, u0, g_fj, g_ref, not args.no_mjx_grad)
    bench_inverse(model, runner, res, args.inverse_iters, args.scipy_maxiter,
                  args.scipy_time_cap)
    res["loadavg_end"] = os.getloadavg()[0]
    res["total_s"] = time.perf_counter() - t_all
    res["targets"] = TARGETS
    res["targets_met"] = {
        "faster_than_mjx": (res.get("ratio_vs_mjx") or 0) > TARGETS["ratio_vs_mjx"]
        if res.get("mjx_steps_per_s") else None,
        "grad_finite_and_compile_under_20s": res["grad_finite"]
        and res["grad_compile_s"] < TARGETS["grad_compile_s_max"],
        "inverse_f32_30x_faster_at_equal_error": bool(
            (res["inverse_f32_speedup_at_equal_err"] or 0) >= TARGETS["inverse_speedup"]),
        "inverse_30x_faster_at_smaller_error": bool(
            res["inverse_speedup"] >= TARGETS["inverse_speedup"]
            and res["inverse_pose_err_rad"] < res["scipy_fd_pose_err_rad"]),
    }
    print(f"\n{'metric':40s} value")
    for k, v in res.items():
        if k == "scipy_fd_history_s_err":
            v = f"{len(v)} iterations (in the JSON)"
        print(f"{k:40s} {v:.6g}" if isinstance(v, float) else f"{k:40s} {v}")
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
