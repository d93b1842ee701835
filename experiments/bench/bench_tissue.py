"""Tissue benchmark: the face lattice's explicit and implicit steps, gradients and equilibrium.

    python experiments/bench/bench_tissue.py [--json PATH] [--level N] [--quick]

All on the generic face's tissue at ``DEFAULT_LEVEL`` (or ``--level``), without muscles
(``with_muscles=False``: this benchmark is the tissue step that the numpy baseline also does;
``bench_expressions.py`` times the muscle-driven face), float32 (``build_face_model``'s
default), on whatever jax backend is active. Every time is measured after compilation: jitted
programs are lowered and compiled ahead of time (``jax.jit(f).lower(...).compile()``, the
compile time reported beside), then run.

- ``steps_per_s``: explicit Euler at the stable step (``stable_time_step``), a gravity drop from
  rest through ``simulate`` with many substeps per frame; median of a few repeats.
  ``spring_updates_per_s`` = steps_per_s × springs; ``realtime_factor_explicit`` = simulated
  seconds per wall second at that step.
- ``numpy_steps_per_s``: the same step in plain numpy (``numpy_tissue.py``: analytic forces,
  ``np.bincount`` scatters), same scenario, checked against one jax step from a perturbed state
  (every force stage active, nodes inside the skull, jaw open, external load) before timing;
  ``ratio_vs_numpy`` = steps_per_s / numpy_steps_per_s. ``numpy_sparse_steps_per_s`` is a
  stronger variant whose scatters are ``scipy.sparse`` CSR products.
- ``realtime_factor_implicit``: implicit Euler at 1/30 s steps (``simulate``, substeps = 1) over
  ``implicit_frames`` (30) frames of the same gravity drop. Its accuracy (``implicit_error_*``) is
  against a float64 explicit rollout at the stable step of the same scenario over
  ``implicit_error_horizon_s`` (3 frames, 0.1 s), on level ``implicit_error_level``
  (``--accuracy-level``, 0 by default: the explicit reference costs ~16× more per level).
- ``grad_*``: ``jax.grad`` of the summed skin displacement at the end of an explicit rollout with
  respect to a constant external force, through 200 (10 frames × 20 substeps) and 1000
  (50 × 20) steps, with and without ``checkpoint=True``; peak memory from XLA's compiled memory
  analysis (``memory_method``). A variant whose estimated peak does not fit in half the
  available RAM is not run: its time is ``null`` with the reason, and an extrapolation from the
  200-step time is given beside.
- ``equilibrium_s``: one ``equilibrium`` solve under gravity, and the largest sag it finds.

``--quick`` (the smoke test) shrinks repeats, horizons and step counts (one gradient, through
100 checkpointed steps; implicit steps of 1/300 s); the JSON says which. Times are wall clock
on a possibly shared machine: ``loadavg_*`` and the process-CPU figures (``*_cpu_s_per_step``)
say how busy it was.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

from facejax.xla_flags import set_xla_cpu_flags

set_xla_cpu_flags()  # before jax is imported
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from numpy_tissue import NumpyTissue  # noqa: E402

from facejax.atomic import write_json  # noqa: E402
from facejax.face import integrate as I  # noqa: E402
from facejax.face.model import Controls, FaceState, build_face_model, total_force  # noqa: E402
from facejax.mesh import DEFAULT_LEVEL, generic_face  # noqa: E402
from facejax.tissue.lattice import build_lattice  # noqa: E402

FRAME_DT = 1.0 / 30.0
TARGETS = {"ratio_vs_numpy": 3.0, "realtime_factor_implicit": 1.0}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def aot(fn, *args):
    """(compiled, compile seconds): ``jax.jit(fn)`` lowered and compiled for ``args``."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t


def timed(fn, *args):
    """(result, seconds) of one blocking call."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t


def memory_bytes(compiled) -> int | None:
    """Peak device memory of a compiled program by XLA: temporaries + arguments + outputs."""
    ma = compiled.memory_analysis()
    if ma is None:
        return None
    return int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
               - ma.alias_size_in_bytes)


def available_ram_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def peak_rss_mb() -> float | None:
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except (ImportError, OSError):
        return None


def cpu_name() -> str:
    name = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return name


def git_state() -> dict:
    """The commit and the uncommitted library files the numbers were measured on."""
    import subprocess

    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "facejax"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"git_commit": head, "git_dirty": [d[3:] for d in dirty if d.strip()]}


def gravity_drop(model, nframe: int) -> tuple[FaceState, Controls]:
    return FaceState.rest(model), I.constant_controls(Controls.zeros(model), nframe)


def max_node_distance(a, b) -> float:
    return float(np.max(np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64),
                                       axis=-1)))


# ----------------------------------------------------------------------------- sections


def bench_explicit(res, model, dt, cfg):
    nframe, sub, repeats = cfg["explicit_frames"], cfg["explicit_substeps"], cfg["repeats"]
    s0, c = gravity_drop(model, nframe)
    integ = I.ExplicitEuler(dt)
    run, res["explicit_compile_s"] = aot(
        lambda m, s, u: I.simulate(m, s, u, integ, substeps=sub), model, s0, c)
    walls, cpus = [], []
    for _ in range(repeats):
        cpu = time.process_time()
        (final, _), wall = timed(run, model, s0, c)
        walls.append(wall)
        cpus.append(time.process_time() - cpu)
    nstep = nframe * sub
    res["explicit_cpu_s_per_step"] = statistics.median(cpus) / nstep
    res["explicit_steps_per_call"] = nstep
    res["explicit_wall_s"] = walls
    res["steps_per_s"] = nstep / statistics.median(walls)
    res["spring_updates_per_s"] = res["steps_per_s"] * res["springs"]
    res["realtime_factor_explicit"] = res["steps_per_s"] * dt
    return final, nstep


def check_numpy_step(res, model, nt, dt):
    """Max |numpy − jax| of the force and of one explicit step from a perturbed state."""
    rng = np.random.default_rng(0)
    rest = np.asarray(model.rest)
    h = 0.1 * float(np.median(np.asarray(model.spring_rest)))
    x = (rest + rng.normal(0.0, h, rest.shape)).astype(rest.dtype)
    v = rng.normal(0.0, 0.01, rest.shape).astype(rest.dtype)
    ext = rng.normal(0.0, 1e-4, rest.shape).astype(rest.dtype)
    jaw = np.asarray(0.05, rest.dtype)
    # push a few of the deepest free nodes 0.1 mm into the bone, moving inward: the contact
    # penalty and both branches of the skull projection are then exercised
    bone, normal = nt.bone_pose(jaw)
    deep = np.arange(model.nfree - model.nvert, model.nfree, max(1, model.nvert // 16))
    col = nt.node_vertex[deep]
    x[deep] = bone[col] - 1e-4 * normal[col]
    v[deep] = -0.05 * normal[col]
    state = FaceState.rest(model).replace(x=jnp.asarray(x), v=jnp.asarray(v))
    ctl = Controls.zeros(model).replace(external=ext, jaw=jaw)
    f_jax = np.asarray(jax.jit(total_force)(model, state, ctl))
    f_np = nt.force(x, v, ext, jaw)
    step = jax.jit(I.ExplicitEuler(dt).step)(model, state, ctl)
    x_np, v_np = nt.step(x, v, ext, jaw, dt)
    fscale = float(np.abs(f_jax).max())
    dv_step = float(np.abs(np.asarray(step.v) - v).max())  # the velocity change of the step
    chk = {
        "numpy_check_force_max_abs_n": float(np.abs(f_jax - f_np).max()),
        "numpy_check_force_rel": float(np.abs(f_jax - f_np).max()) / fscale,
        "numpy_check_x_max_abs_m": float(np.abs(np.asarray(step.x) - x_np).max()),
        "numpy_check_v_max_abs_m_s": float(np.abs(np.asarray(step.v) - v_np).max()),
        "numpy_check_v_rel": float(np.abs(np.asarray(step.v) - v_np).max()) / dv_step,
    }
    gap = np.einsum("ij,ij->i", x_np - bone[nt.node_vertex], normal[nt.node_vertex])
    chk["numpy_check_inside_skull"] = int(np.sum(
        np.einsum("ij,ij->i", x - bone[nt.node_vertex], normal[nt.node_vertex]) < 0))
    # projected onto the bone up to float32 rounding of ~0.1 m coordinates (ulp 7e-9 m)
    chk["numpy_check_inside_after_step"] = int(np.sum(gap < -1e-7))
    res.update(chk)
    log("numpy vs jax, one step from a perturbed state: "
        f"max|ΔF| {chk['numpy_check_force_max_abs_n']:.3g} N "
        f"(rel {chk['numpy_check_force_rel']:.2g}), "
        f"max|Δx| {chk['numpy_check_x_max_abs_m']:.3g} m, "
        f"max|Δv| {chk['numpy_check_v_max_abs_m_s']:.3g} m/s (rel to the step's Δv "
        f"{chk['numpy_check_v_rel']:.2g}), "
        f"{chk['numpy_check_inside_skull']} nodes started inside the skull")
    # float32 with a different summation order: agreement to a few hundred ulps of the largest
    assert chk["numpy_check_force_rel"] < 1e-4, chk
    assert chk["numpy_check_v_rel"] < 1e-4, chk
    assert chk["numpy_check_x_max_abs_m"] < 1e-6, chk
    assert chk["numpy_check_inside_after_step"] == 0, chk


def bench_numpy(res, model, dt, cfg, jax_final, jax_nstep):
    nt = NumpyTissue(model)
    check_numpy_step(res, model, nt, dt)
    x0 = np.asarray(model.rest)
    v0 = np.zeros_like(x0)
    ext = np.zeros_like(x0)
    nstep = cfg["numpy_steps"]
    for key, tissue in (("numpy_steps_per_s", nt), ("numpy_sparse_steps_per_s",
                                                    NumpyTissue(model, scatter="sparse"))):
        tissue.rollout(x0, v0, ext, 0.0, dt, 2)  # warm caches
        walls, cpus = [], []
        for _ in range(cfg["repeats"]):
            t, cpu = time.perf_counter(), time.process_time()
            tissue.rollout(x0, v0, ext, 0.0, dt, nstep)
            walls.append(time.perf_counter() - t)
            cpus.append(time.process_time() - cpu)
        res[key] = nstep / statistics.median(walls)
        res[key.replace("steps_per_s", "cpu_s_per_step")] = statistics.median(cpus) / nstep
    # the numpy rollout and the jax one agree over the whole jax timing horizon too
    xn, _ = nt.rollout(x0, v0, ext, 0.0, dt, jax_nstep)
    res["numpy_check_rollout_steps"] = jax_nstep
    res["numpy_check_rollout_x_max_abs_m"] = float(np.abs(np.asarray(jax_final.x) - xn).max())
    res["numpy_steps_timed"] = nstep
    res["ratio_vs_numpy"] = res["steps_per_s"] / res["numpy_steps_per_s"]
    res["ratio_vs_numpy_sparse"] = res["steps_per_s"] / res["numpy_sparse_steps_per_s"]


def bench_grad(res, model, dt, cfg):
    integ = I.ExplicitEuler(dt)
    s0 = FaceState.rest(model)
    nv = model.nvert
    avail = available_ram_bytes()
    res["memory_method"] = (
        "xla: compiled.memory_analysis() of the jitted gradient, temp + argument + output - alias "
        "bytes (the model is an argument); rss: this process's ru_maxrss high-water mark after "
        "the run (cumulative over the whole benchmark, so an upper bound)")
    res["ram_available_mb"] = None if avail is None else avail / 2**20

    def make(nframe, sub, ckpt):
        def loss(ext, m):
            ctl = I.constant_controls(Controls.zeros(m).replace(external=ext), nframe)
            st, _ = I.simulate(m, s0, ctl, integ, substeps=sub, checkpoint=ckpt)
            return jnp.sum(st.x[:nv] - m.rest[:nv])
        return jax.grad(loss)

    ext = jnp.zeros_like(model.rest)
    (f_short, s_short), (f_long, s_long) = cfg["grad_short"], cfg["grad_long"]
    res["grad_short_steps"], res["grad_long_steps"] = f_short * s_short, f_long * s_long
    res["grad_substeps_per_frame"] = [s_short, s_long]
    grads = {}
    # small-memory runs first, so the cumulative RSS high-water mark still says something
    for name, (nframe, sub), ckpt in (("grad_200_ckpt", cfg["grad_short"], True),
                                      ("grad_1000_ckpt", cfg["grad_long"], True),
                                      ("grad_200", cfg["grad_short"], False),
                                      ("grad_1000", cfg["grad_long"], False)):
        if name not in cfg["grad_variants"]:
            res[f"{name}_s"] = res[f"{name}_mb"] = None
            res[f"{name}_skipped"] = "--quick"
            continue
        fn, res[f"{name}_compile_s"] = aot(make(nframe, sub, ckpt), ext, model)
        mem = memory_bytes(fn)
        res[f"{name}_mb"] = None if mem is None else mem / 2**20
        if mem is not None and avail is not None and mem > 0.5 * avail:
            res[f"{name}_s"] = None
            res[f"{name}_skipped"] = (f"XLA estimates {mem / 2**30:.1f} GiB peak, more than half "
                                      f"the {avail / 2**30:.1f} GiB RAM available")
            log(f"{name}: skipped ({res[f'{name}_skipped']})")
            continue
        g, res[f"{name}_s"] = timed(fn, ext, model)
        grads[name] = np.asarray(g)
        res[f"{name}_rss_mb"] = peak_rss_mb()
        log(f"{name}: {res[f'{name}_s']:.2f} s, {res[f'{name}_mb']:.0f} MB (XLA)")
    for name in ("grad_200", "grad_1000"):
        if name in grads and f"{name}_ckpt" in grads:
            a, b = grads[name], grads[f"{name}_ckpt"]
            res[f"{name}_ckpt_max_rel_diff"] = float(np.abs(a - b).max() / np.abs(a).max())
    res["grad_finite"] = bool(all(np.all(np.isfinite(g)) for g in grads.values()))
    if res.get("grad_1000_s") is None and res.get("grad_200_s"):
        res["grad_1000_s_extrapolated"] = (res["grad_200_s"] * res["grad_long_steps"]
                                           / res["grad_short_steps"])


def bench_implicit(res, model, cfg):
    nframe, idt = cfg["implicit_frames"], cfg["implicit_dt"]
    s0, c = gravity_drop(model, nframe)
    integ = I.ImplicitEuler(idt)
    run, res["implicit_compile_s"] = aot(lambda m, s, u: I.simulate(m, s, u, integ), model, s0, c)
    (_, traj), wall = timed(run, model, s0, c)
    res["implicit_frames"] = nframe
    res["implicit_dt_s"] = idt
    res["implicit_wall_s"] = wall
    res["implicit_s_per_step"] = wall / nframe
    res["realtime_factor_implicit"] = nframe * idt / wall
    return traj


def implicit_accuracy(res, model, lattice, level, dt_stable, traj, cfg):
    """Implicit Euler (float32, 1/30 s) vs a float64 explicit rollout at the stable step."""
    nframe, idt = cfg["accuracy_frames"], cfg["implicit_dt"]
    res["implicit_error_level"] = level
    res["implicit_error_dt_s"] = idt
    res["implicit_error_horizon_s"] = nframe * idt
    if traj is None or traj.x.shape[0] < nframe:
        s0, c = gravity_drop(model, nframe)
        integ = I.ImplicitEuler(idt)
        traj = I.simulate(model, s0, c, integ)[1]
    x_imp = np.asarray(traj.x[:nframe], np.float64)
    rest32 = np.asarray(model.rest, np.float64)
    # float64 reference (float32 at µs steps would round away most of each step's increment)
    jax.config.update("jax_enable_x64", True)
    m64 = build_face_model(generic_face(level), lattice=lattice, dtype=np.float64,
                           with_muscles=False)
    sub = int(np.ceil(idt / dt_stable))  # the float32 model's stable step, rounded down
    s0, c = gravity_drop(m64, nframe)
    ref, wall = timed(lambda: I.simulate(m64, s0, c, I.ExplicitEuler(idt / sub), substeps=sub))
    x_ref = np.asarray(ref[1].x)
    jax.config.update("jax_enable_x64", False)
    err = np.linalg.norm(x_imp - x_ref, axis=-1)  # (nframe, nfree)
    disp = np.linalg.norm(x_ref - np.asarray(m64.rest), axis=-1)
    res["implicit_error_reference"] = (f"float64 explicit Euler, {nframe * sub} steps of "
                                       f"{idt / sub:.3g} s (incl. compile {wall:.0f} s)")
    res["implicit_error_max_m"] = float(err.max())
    res["implicit_error_final_m"] = float(err[-1].max())
    res["implicit_reference_disp_max_m"] = float(disp.max())
    res["implicit_error_rel"] = float(err.max() / disp.max())
    res["implicit_disp_max_m"] = float(np.linalg.norm(x_imp - rest32, axis=-1).max())


def bench_equilibrium(res, model):
    ctl = Controls.zeros(model)
    run, res["equilibrium_compile_s"] = aot(lambda m, u: I.equilibrium(m, u), model, ctl)
    eq, res["equilibrium_s"] = timed(run, model, ctl)
    d = np.asarray(eq.x) - np.asarray(model.rest)
    res["equilibrium_sag_max_m"] = float(np.linalg.norm(d, axis=1).max())
    res["equilibrium_skin_sag_y_min_m"] = float(d[: model.nvert, 1].min())
    res["equilibrium_residual_n"] = float(np.abs(np.asarray(
        jax.jit(total_force)(model, eq, ctl))).max())


# ----------------------------------------------------------------------------- report


def fmt(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3e}"
    return str(v)


ROWS = [
    ("model", ["level", "surface_vertices", "free_nodes", "springs", "elements", "stable_dt_s"]),
    ("explicit (jax)", ["steps_per_s", "spring_updates_per_s", "realtime_factor_explicit",
                        "explicit_compile_s"]),
    ("numpy baseline", ["numpy_steps_per_s", "ratio_vs_numpy", "numpy_sparse_steps_per_s",
                        "ratio_vs_numpy_sparse", "numpy_check_force_rel",
                        "numpy_check_x_max_abs_m", "numpy_check_v_max_abs_m_s",
                        "numpy_check_rollout_x_max_abs_m"]),
    ("implicit", ["realtime_factor_implicit", "implicit_frames", "implicit_s_per_step",
                  "implicit_compile_s", "implicit_error_level", "implicit_error_horizon_s",
                  "implicit_error_max_m", "implicit_error_rel", "implicit_reference_disp_max_m"]),
    ("gradient", ["grad_short_steps", "grad_long_steps", "grad_200_s", "grad_200_ckpt_s",
                  "grad_1000_s", "grad_1000_s_extrapolated", "grad_1000_ckpt_s", "grad_200_mb",
                  "grad_200_ckpt_mb", "grad_1000_mb", "grad_1000_ckpt_mb",
                  "grad_200_ckpt_max_rel_diff"]),
    ("equilibrium", ["equilibrium_s", "equilibrium_compile_s", "equilibrium_sag_max_m",
                     "equilibrium_residual_n"]),
]


def print_table(res) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"facejax tissue benchmark — level {res['level']}, float32, "
                        f"{res['backend']} ({res['cpu_count']} cores, {res['processor']})")
    table.add_column("section")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("target")
    for section, keys in ROWS:
        for i, k in enumerate(keys):
            if k not in res:
                continue
            target = ""
            if k in TARGETS:
                ok = res[k] is not None and res[k] >= TARGETS[k]
                target = f"≥ {TARGETS[k]:g}  " + ("[green]PASS[/]" if ok else "[red]MISS[/]")
            table.add_row(section if i == 0 else "", k, fmt(res[k]), target)
    Console().print(table)
    for k in ("grad_1000_skipped", "implicit_error_reference"):
        if k in res:
            print(f"{k}: {res[k]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--level", type=int, default=DEFAULT_LEVEL)
    ap.add_argument("--quick", action="store_true", help="tiny horizons (smoke test)")
    ap.add_argument("--implicit-frames", type=int, default=None,
                    help="frames of 1/30 s in the implicit timing (default 30, quick 1)")
    ap.add_argument("--accuracy-level", type=int, default=0,
                    help="level of the implicit-accuracy check (default 0: its float64 "
                         "explicit reference costs ~16x more per level)")
    args = ap.parse_args(argv)
    if args.quick:
        cfg = dict(repeats=2, explicit_frames=2, explicit_substeps=10, numpy_steps=5,
                   grad_short=(2, 10), grad_long=(5, 20), implicit_frames=1,
                   grad_variants=("grad_1000_ckpt",),
                   implicit_dt=1.0 / 300.0, accuracy_frames=1)
    else:
        cfg = dict(repeats=3, explicit_frames=3, explicit_substeps=100, numpy_steps=50,
                   grad_short=(10, 20), grad_long=(50, 20), implicit_frames=30,
                   grad_variants=("grad_200_ckpt", "grad_1000_ckpt", "grad_200", "grad_1000"),
                   implicit_dt=FRAME_DT, accuracy_frames=3)
    if args.implicit_frames:
        cfg["implicit_frames"] = args.implicit_frames
    t_start = time.perf_counter()
    res: dict = {
        "level": args.level, "dtype": "float32", "quick": args.quick,
        "processor": cpu_name(), "platform_processor": platform.processor(),
        "machine": platform.machine(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
        "numpy": np.__version__, "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()], "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "loadavg_start": list(os.getloadavg()), **git_state(),
    }
    log(f"building the level-{args.level} face model")
    face = generic_face(args.level)
    lattice = build_lattice(face)
    model = build_face_model(face, lattice=lattice, with_muscles=False)
    res.update(surface_vertices=face.nvert, free_nodes=model.nfree,
               springs=int(model.spring_ij.shape[0]), elements=int(model.prism_nodes.shape[0]))
    dt = I.stable_time_step(model)
    res["stable_dt_s"] = dt
    log(f"{res['surface_vertices']} surface vertices, {res['free_nodes']} free nodes, "
        f"{res['springs']} springs, {res['elements']} prisms; stable dt {dt:.3g} s")

    final, nstep = bench_explicit(res, model, dt, cfg)
    log(f"explicit: {res['steps_per_s']:.1f} steps/s")
    bench_numpy(res, model, dt, cfg, final, nstep)
    log(f"numpy: {res['numpy_steps_per_s']:.1f} steps/s (sparse "
        f"{res['numpy_sparse_steps_per_s']:.1f}); ratio {res['ratio_vs_numpy']:.2f}")
    bench_grad(res, model, dt, cfg)
    traj = bench_implicit(res, model, cfg)
    log(f"implicit: {res['implicit_s_per_step']:.2f} s per {res['implicit_dt_s']:.3g} s step, "
        f"realtime factor {res['realtime_factor_implicit']:.3g}")
    bench_equilibrium(res, model)
    log(f"equilibrium: {res['equilibrium_s']:.2f} s, sag {res['equilibrium_sag_max_m']:.3g} m")
    # last: it switches jax to float64 for the reference
    acc_level = args.accuracy_level
    if acc_level == args.level:
        implicit_accuracy(res, model, lattice, acc_level, dt, traj, cfg)
    else:
        face = generic_face(acc_level)
        lattice = build_lattice(face)
        m32 = build_face_model(face, lattice=lattice, with_muscles=False)
        implicit_accuracy(res, m32, lattice, acc_level, I.stable_time_step(m32), None, cfg)
    log(f"implicit accuracy (level {acc_level}, {res['implicit_error_horizon_s']:.3g} s): max "
        f"error {res['implicit_error_max_m']:.3g} m = {res['implicit_error_rel']:.2g} of the "
        f"displacement")
    res["total_wall_s"] = time.perf_counter() - t_start
    res["process_cpu_s"] = time.process_time()
    res["loadavg_end"] = list(os.getloadavg())
    res["targets"] = {k: {"target": v, "value": res.get(k),
                          "pass": res.get(k) is not None and res[k] >= v}
                      for k, v in TARGETS.items()}
    print_table(res)
    if args.json:
        write_json(args.json, res)
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
