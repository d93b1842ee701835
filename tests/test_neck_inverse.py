"""Neck inverse, tension control and CLI (float64)."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.app.cli import main
from facejax.app.commands.neck import load_config
from facejax.errors import FacejaxError
from facejax.neck import control as C
from facejax.neck import dynamics as D
from facejax.neck import inverse as I

pytestmark = pytest.mark.heavy(2)

jax.config.update("jax_enable_x64", True)  # harmless if conftest already did it

POSE_RMSE_DEG = 0.5   # issue requirement for the recovered activations


@pytest.fixture(scope="module")
def neck():
    return D.make_neck()


def test_tension_control_holds_pose(neck):
    r = C.euler_to_matrix(0.1, 0.02, 0.15)
    sol = C.tension_control(neck, r, 0.0)
    assert float(sol.pose_error) < 1e-5
    assert float(jnp.abs(sol.residual).max()) < 1e-2
    assert 0 <= float(sol.act.min()) and float(sol.act.max()) <= 1


def test_higher_tone_smaller_deflection(neck):
    r = C.euler_to_matrix(0.1, 0.0, 0.1)
    defl = []
    for tone in (0.0, 0.4):
        sol = C.tension_control(neck, r, tone)
        d, _ = C.impulse_response_jit(neck, sol, steps=400)
        defl.append(float(d))
    assert defl[1] < 0.8 * defl[0], defl


def test_unreachable_pose_reported(neck):
    r = C.euler_to_matrix(0.0, 0.0, 1.2)   # 69° of axial rotation at once: beyond the muscles
    st = I.static_inverse(neck, np.arange(3) * 0.02, np.stack([np.asarray(r)] * 3))
    assert len(I.unreachable_frames(st)) == 3


def _synthetic(neck, nframe):
    """Head orientations simulated from minimal-effort activations: static optimisation of a
    nod with a turn, then the forward simulation of those activations (with activation
    dynamics and inertia, so the static answer is not the exact inverse any more)."""
    times = np.arange(nframe) * 0.02
    s = times / times[-1]
    ang = np.stack([0.1 * np.sin(np.pi * s), 0.02 * s, 0.08 * s], 1)
    targets = np.stack([np.asarray(C.euler_to_matrix(*a)) for a in ang])
    truth = I.static_inverse(neck, times, targets)           # minimal-effort activations
    synth = np.asarray(_simulated_rotations(neck, times, truth))
    return times, synth, truth


def _simulated_rotations(neck, times, sol):
    """Skull rotations (T, 3, 3) at the frames, simulating ``sol.act`` from ``sol``'s first
    posture (one compiled program for every call with the same frame count)."""
    n = I.frame_steps(neck, times)
    s0 = D.NeckState(q=sol.q[0], qd=jnp.zeros(24), act=sol.act[0], t=jnp.zeros(()))
    return _simulate_rotations(neck, s0, sol.act, n)


@eqx.filter_jit
def _simulate_rotations(neck, s0, u, n):
    frames = I.simulate_frames(neck, s0, u, n)
    return jax.vmap(lambda q: C.skull_rotation(neck, q))(frames.q)


def _check_recovery(neck, times, synth, truth, res, tmp_path):
    err = np.degrees(np.asarray(res.sim_pose_error))
    assert np.sqrt(np.mean(err**2)) < POSE_RMSE_DEG
    # activations near the minimal-effort truth
    assert np.sqrt(np.mean((np.asarray(res.excitation) - np.asarray(truth.act)) ** 2)) < 0.15
    summary = I.write_outputs(tmp_path, neck, times, res)
    assert summary["sim_pose_rmse_deg"] < POSE_RMSE_DEG
    sto = (tmp_path / "activations.sto").read_text().splitlines()
    assert sto[0] == "neck_activations" and "endheader" in sto
    header = sto[sto.index("endheader") + 1].split("\t")
    assert header[0] == "time" and len(header) == 73
    return err


def test_recovers_synthetic_minimal_effort_trajectory(neck, tmp_path):
    # 6 frames 20 ms apart (100 steps): Levenberg–Marquardt through the rollout (auto method)
    times, synth, truth = _synthetic(neck, 6)
    assert 3 * (len(times) - 1) <= I.LM_MAX_RESIDUALS
    static = I.static_inverse(neck, times, synth)
    res = I.dynamic_inverse(neck, times, synth, static, maxiter=8)
    err = _check_recovery(neck, times, synth, truth, res, tmp_path)
    # a real check: the static answer alone, simulated, misses the poses by much more
    rs = _simulated_rotations(neck, times, static)
    static_err = np.degrees(np.asarray(jax.vmap(C.rotation_angle)(rs, jnp.asarray(synth))))
    assert np.sqrt(np.mean(static_err**2)) > 3 * np.sqrt(np.mean(err**2))


@pytest.mark.slow  # ~3 min on 2 cores: compiling jaxopt's L-BFGS-B through the rollout
def test_recovers_synthetic_trajectory_lbfgsb(neck, tmp_path):
    times, synth, truth = _synthetic(neck, 8)
    res = I.fit_sequence(neck, times, synth, maxiter=25, method="lbfgsb")
    _check_recovery(neck, times, synth, truth, res, tmp_path)


def test_box_levenberg_marquardt_matches_bounded_least_squares():
    scipy_opt = pytest.importorskip("scipy.optimize")
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 3))
    b = rng.normal(size=5) * 3
    lo, hi = np.array([0.0, -0.5, 0.0]), np.array([1.0, 0.5, 0.2])
    ref = scipy_opt.lsq_linear(a, b, bounds=(lo, hi), tol=1e-12).x
    lm = jax.jit(lambda x0: I.box_levenberg_marquardt(
        lambda x: jnp.asarray(a) @ x - jnp.asarray(b), x0, jnp.asarray(lo), jnp.asarray(hi),
        maxiter=50, rtol=1e-14))(jnp.zeros(3))
    np.testing.assert_allclose(lm.x, ref, atol=1e-6)
    assert bool(lm.converged)
    with pytest.raises(FacejaxError, match="unknown dynamic inverse method"):
        I.dynamic_inverse(D.make_neck(), np.arange(3) * 0.02, np.stack([np.eye(3)] * 3),
                          None, method="newton")


def test_secant_jacobians_reach_the_exact_levenberg_marquardt_solution():
    """Broyden-updated Jacobians after the first exact one: same bounded minimiser of a
    nonlinear least-squares problem (3 residuals, 6 unknowns, one bound active)."""
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.normal(size=(3, 6)))
    x_true = jnp.asarray([0.3, 0.8, 0.1, 0.5, 0.9, 0.2])
    b = a @ jnp.tanh(2.0 * x_true) + jnp.asarray([0.0, 0.0, 0.3])

    def solve(exact):
        return jax.jit(lambda x0: I.box_levenberg_marquardt(
            lambda x: a @ jnp.tanh(2.0 * x) - b, x0, jnp.zeros(6), jnp.ones(6), effort=1e-3,
            maxiter=60, rtol=1e-15, exact_jacobians=exact))(jnp.full(6, 0.5))

    exact, secant = solve(None), solve(1)
    assert bool(exact.converged) and bool(secant.converged)
    np.testing.assert_allclose(secant.x, exact.x, atol=1e-5)
    assert float(secant.cost) == pytest.approx(float(exact.cost), rel=1e-6)


def test_pose_residual_has_no_false_minimum_at_half_turn():
    # ‖sin θ n‖ falls back towards 0 past 90° (a false minimum at π); ‖2 sin(θ/2) n‖ keeps rising
    theta = np.linspace(0.05, 0.98 * np.pi, 40)
    rho = [float(jnp.linalg.norm(I.pose_residual(C.euler_to_matrix(0.0, 0.0, t), jnp.eye(3))))
           for t in theta]
    np.testing.assert_allclose(rho, 2 * np.sin(theta / 2), rtol=1e-9)
    assert np.all(np.diff(rho) > 0)
    e = float(jnp.linalg.norm(C.orientation_error(C.euler_to_matrix(0.0, 0.0, 0.98 * np.pi),
                                                  jnp.eye(3))))
    assert e < 0.07
    small = C.euler_to_matrix(0.01, 0.02, -0.03)
    np.testing.assert_allclose(I.pose_residual(small, jnp.eye(3)),
                               C.orientation_error(small, jnp.eye(3)), atol=1e-5)


def test_read_head_pose_formats(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text("time,qw,qx,qy,qz\n0,1,0,0,0\n0.1,1,0,0,0\n0.2,0.9998,0,0.02,0\n")
    t, r = I.read_head_pose(p)
    assert r.shape == (3, 3, 3) and np.allclose(r[0], np.eye(3))
    p.write_text("time,pitch_deg,yaw_deg,roll_deg\n0,0,0,0\n0.1,5,0,0\n0.2,10,0,0\n")
    _, r = I.read_head_pose(p)
    np.testing.assert_allclose(r[2], np.asarray(C.euler_to_matrix(np.radians(10), 0, 0)))
    p.write_text("time,a\n0,1\n")
    with pytest.raises(FacejaxError, match="orientation columns"):
        I.read_head_pose(p)
    q = np.array([[0.9, 0.1, 0.3, -0.2]])
    q /= np.linalg.norm(q)
    np.testing.assert_allclose(I.matrix_to_quat(I.quat_to_matrix(q)), q, atol=1e-12)


def test_read_facejax_track_head_pose(tmp_path):
    # facejax track's head_pose.csv: face-frame axis-angle (+x subject's left, +y up), frames,
    # fps from the features.json beside it, a NaN frame, and a camera that is not the torso
    (tmp_path / "features.json").write_text(json.dumps({"fps": 50.0}))
    p = tmp_path / "head_pose.csv"
    cam = I._rotvec_to_matrix(np.array([0.3, -0.2, 2.0]))   # camera ≠ torso frame
    rows = []
    for k, (nod, turn) in enumerate([(0.0, 0.0), (0.05, 0.02), (np.nan, np.nan), (0.15, 0.06)]):
        if np.isnan(nod):
            rows.append(f"{k},nan,nan,nan,nan,nan,nan")
            continue
        rel = I._rotvec_to_matrix(np.array([nod, 0.0, 0.0])) @ I._rotvec_to_matrix(
            np.array([0.0, turn, 0.0]))
        rv = _matrix_to_rotvec(cam @ rel)
        rows.append(f"{k},{rv[0]:.12g},{rv[1]:.12g},{rv[2]:.12g},0.01,0,0.5")
    p.write_text("frame,rx,ry,rz,tx,ty,tz\n" + "\n".join(rows) + "\n")
    poses = I.load_head_pose(p)
    np.testing.assert_allclose(poses.times, [0.0, 0.02, 0.04, 0.06])
    assert poses.missing == (2,) and "facejax track" in poses.source
    # a nod about the face's +x is neck flexion, a turn about the face's +y axial rotation
    np.testing.assert_allclose(poses.rotations[3], C.euler_to_matrix(0.15, 0.0, 0.06),
                               atol=1e-9)
    np.testing.assert_allclose(poses.rotations[0], np.eye(3), atol=1e-9)
    ang = float(C.rotation_angle(jnp.asarray(poses.rotations[2]),
                                 C.euler_to_matrix(0.1, 0.0, 0.04)))
    assert ang < 2e-3   # interpolated between its neighbours
    (tmp_path / "features.json").unlink()
    with pytest.raises(FacejaxError, match="pass --fps"):
        I.load_head_pose(p)
    assert len(I.load_head_pose(p, fps=25.0).times) == 4


def _matrix_to_rotvec(r):
    q = I.matrix_to_quat(r)
    s = np.linalg.norm(q[1:])
    return 2 * np.arctan2(s, q[0]) * q[1:] / s


def test_config_validation(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[neck]\nduration = 0.5\nbogus = 1\n")
    with pytest.raises(FacejaxError,
                       match=r"c.toml:neck.bogus: expected a key of \[neck\].*unknown key 'bogus'"):
        load_config(str(p))
    p.write_text("[neck]\ntone = 'high'\n")
    with pytest.raises(FacejaxError, match=r"neck.tone: expected a number in \[0, 1\), got 'high'"):
        load_config(str(p))
    p.write_text("[neck]\ndt = 1\n")
    with pytest.raises(FacejaxError, match=r"neck.dt"):
        load_config(str(p))
    p.write_text("[neck]\nduration = 2\n")
    assert load_config(str(p))["duration"] == 2.0


def test_cli_export_simulate_fit(tmp_path, capsys):
    xml = tmp_path / "neck.xml"
    assert main(["neck", "export-mjcf", "--out", str(xml)]) == 0
    assert "<mujoco" in xml.read_text()
    out = tmp_path / "sim"
    assert main(["neck", "simulate", "--duration", "0.05", "--out", str(out)]) == 0
    lines = (out / "bodies.csv").read_text().splitlines()
    assert lines[0] == "time,body,px,py,pz,qw,qx,qy,qz"
    assert lines[8].split(",")[1] == "skull" and len(lines) == 1 + 8 * 51
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bodies"][-1] == "skull" and (out / "neck.mp4").stat().st_size > 0
    assert (out / "activations.csv").exists()
    poses = tmp_path / "poses.csv"
    poses.write_text("time,flex,lat,axial\n" + "".join(
        f"{0.02 * k:.2f},{0.01 * k:.4f},0,0\n" for k in range(4)))
    fit = tmp_path / "fit"
    assert main(["neck", "fit", str(poses), "--out", str(fit), "--static-only"]) == 0
    assert (fit / "activations.sto").exists() and (fit / "residuals.csv").exists()
    assert main(["neck", "fit", str(tmp_path / "missing.csv"), "--out", str(fit)]) == 2
    assert "no such file" in capsys.readouterr().err


def test_reach_pose_float32_start_then_float64_refinement():
    """Constant excitations that reach a pose: float32 iterations then float64 refinement reach
    float64 accuracy (far below float32's ~1e-7 rad), and the recovered excitations reproduce
    the target through an independent rollout."""
    model = D.make_neck(dtype=jnp.float64)
    s0 = D.rest_state(model)
    steps = 60
    u_true = jnp.asarray(np.random.default_rng(2).uniform(0.0, 0.3, model.nmuscle))
    r_goal = C.skull_rotation(model, D.final_state(model, s0, u_true, steps).q)
    x0 = jnp.full(model.nmuscle, 0.1)
    # Exact Jacobians throughout: half the compilation (the secant path has its own test).
    kw = dict(sigma=1e-3, effort=1e-4, maxiter=30, pose_tol=1e-9, exact_jacobians=None)
    out = I.reach_pose(model, s0, r_goal, steps, x0, float32_tol=1e-4, **kw)
    assert bool(out.lm.converged) and out.excitation.dtype == jnp.float64
    reached = C.skull_rotation(model, D.final_state(model, s0, out.excitation, steps).q)
    angle = float(jnp.linalg.norm(I.pose_residual(reached, r_goal)))
    assert angle < 1e-9 and float(out.pose_error) < 1e-9
    assert float(jnp.min(out.excitation)) >= 0.0 and float(jnp.max(out.excitation)) <= 1.0
