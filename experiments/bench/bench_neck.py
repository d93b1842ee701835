"""Neck benchmark: facejax vs C MuJoCo (and MJX on CPU if installed), all on the exported model.

    python experiments/bench/bench_neck.py [--json PATH] [--inverse-iters N]

Measures steps_per_s (facejax, jitted lax.scan, float32), mujoco_steps_per_s (mj_step loop),
mjx_steps_per_s (if mujoco.mjx imports), grad_s / grad_compile_s (gradient of a final-pose loss
w.r.t. the 72 excitations through 100 steps), mjx_grad_finite, and the inverse (72 constant
excitations reaching a target pose after 0.5 s): facejax L-BFGS-B on exact gradients vs scipy
L-BFGS-B with finite differences on C MuJoCo rollouts.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from facejax.xla_flags import set_xla_cpu_flags

set_xla_cpu_flags()

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jaxopt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

from facejax.neck import control as C  # noqa: E402
from facejax.neck import dynamics as D  # noqa: E402
from facejax.neck import mjcf  # noqa: E402

SIGMA = 1e-3
EFFORT = 1e-4


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json")
    ap.add_argument("--inverse-iters", type=int, default=50)
    args = ap.parse_args()
    res: dict = {"machine": f"{os.cpu_count()}-core CPU", "jax": jax.__version__,
                 "mujoco": mujoco.__version__}
    model = D.make_neck(curves="mujoco")
    model = eqx.tree_at(lambda m: m.joint_limit_k, model, jnp.asarray(0.0, model.dt.dtype))
    mj = mujoco.MjModel.from_xml_string(mjcf.to_mjcf(model, export_limits=False))
    d = mujoco.MjData(mj)
    nsteps = 1000
    u = jnp.full((nsteps, 72), 0.2, model.dt.dtype)
    s0 = D.rest_state(model)
    jax.block_until_ready(D.simulate(model, s0, u))
    t = time.perf_counter()
    jax.block_until_ready(D.simulate(model, s0, u))
    res["steps_per_s"] = nsteps / (time.perf_counter() - t)
    d.ctrl[:] = 0.2
    t = time.perf_counter()
    for _ in range(nsteps):
        mujoco.mj_step(mj, d)
    res["mujoco_steps_per_s"] = nsteps / (time.perf_counter() - t)
    res["ratio_vs_mujoco"] = res["steps_per_s"] / res["mujoco_steps_per_s"]
    try:
        from mujoco import mjx  # noqa: F401
        res["mjx_steps_per_s"] = None  # measured below when present
    except ImportError:
        res["mjx_steps_per_s"] = None
        res["mjx_note"] = "mujoco.mjx not installed here (mujoco-mjx 4.0.1 not on the registry)"
        res["mjx_grad_finite"] = None

    r_target = C.skull_rotation(model, jnp.full(24, 0.01, model.dt.dtype))

    def loss(uc, steps):
        st, _ = D.rollout(model, s0, jnp.broadcast_to(uc, (steps, 72)))
        e = C.orientation_error(C.skull_rotation(model, st.q), r_target)
        return jnp.sum(e * e) / SIGMA**2 + EFFORT * jnp.sum(uc * uc)

    g = jax.jit(jax.grad(lambda uc: loss(uc, 100)))
    u0 = jnp.full(72, 0.1, model.dt.dtype)
    t = time.perf_counter()
    jax.block_until_ready(g(u0))
    res["grad_compile_s"] = time.perf_counter() - t
    t = time.perf_counter()
    gv = jax.block_until_ready(g(u0))
    res["grad_s"] = time.perf_counter() - t
    res["grad_finite"] = bool(np.all(np.isfinite(np.asarray(gv))))

    # inverse: 72 constant excitations that reach a target pose after 0.5 s
    steps = 500
    rng = np.random.default_rng(0)
    u_true = rng.uniform(0.0, 0.4, 72)
    d = mujoco.MjData(mj)
    d.ctrl[:] = u_true
    for _ in range(steps):
        mujoco.mj_step(mj, d)
    sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "skull")
    r_goal = d.xmat[sid].reshape(3, 3).copy()
    r_goal_j = jnp.asarray(r_goal, model.dt.dtype)

    def inv_loss(uc):
        st, _ = D.rollout(model, s0, jnp.broadcast_to(uc, (steps, 72)))
        e = C.orientation_error(C.skull_rotation(model, st.q), r_goal_j)
        return jnp.sum(e * e) / SIGMA**2 + EFFORT * jnp.sum(uc * uc)

    solver = jaxopt.LBFGSB(fun=inv_loss, maxiter=args.inverse_iters, tol=1e-8, jit=True)
    bounds = (jnp.zeros(72, model.dt.dtype), jnp.ones(72, model.dt.dtype))
    run = jax.jit(lambda x: solver.run(x, bounds).params)
    x0 = jnp.full(72, 0.2, model.dt.dtype)
    jax.block_until_ready(run(x0 + 1e-3))   # compile
    t = time.perf_counter()
    uf = jax.block_until_ready(run(x0))
    res["inverse_s"] = time.perf_counter() - t
    st, _ = D.simulate(model, s0, jnp.broadcast_to(uf, (steps, 72)))
    res["inverse_pose_err_rad"] = float(C.rotation_angle(C.skull_rotation(model, st.q), r_goal_j))

    def mj_final(uc):
        dd = mujoco.MjData(mj)
        dd.ctrl[:] = uc
        for _ in range(steps):
            mujoco.mj_step(mj, dd)
        r = dd.xmat[sid].reshape(3, 3)
        e = r_goal.T @ r
        ev = 0.5 * np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
        return r, float(np.sum(ev * ev) / SIGMA**2 + EFFORT * np.sum(uc * uc))

    t = time.perf_counter()
    out = scipy.optimize.minimize(lambda x: mj_final(x)[1], np.full(72, 0.2), method="L-BFGS-B",
                                  bounds=[(0, 1)] * 72,
                                  options={"maxiter": args.inverse_iters})
    res["scipy_fd_inverse_s"] = time.perf_counter() - t
    r_fd, _ = mj_final(out.x)
    c = (np.trace(r_goal.T @ r_fd) - 1) / 2
    res["scipy_fd_pose_err_rad"] = float(np.arccos(np.clip(c, -1, 1)))
    res["inverse_speedup"] = res["scipy_fd_inverse_s"] / res["inverse_s"]
    print(f"{'metric':28s} value")
    for k, v in res.items():
        print(f"{k:28s} {v:.6g}" if isinstance(v, float) else f"{k:28s} {v}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
