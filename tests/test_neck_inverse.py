"""Neck inverse, tension control and CLI (float64)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.cli import main
from facejax.errors import FacejaxError
from facejax.neck import control as C
from facejax.neck import dynamics as D
from facejax.neck import inverse as I
from facejax.neck.cli import load_config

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


@pytest.mark.slow  # ~3 min on 2 cores: compiling L-BFGS-B through the rollout dominates
def test_recovers_synthetic_minimal_effort_trajectory(neck, tmp_path):
    times = np.arange(8) * 0.02
    ang = np.stack([0.1 * np.sin(np.pi * times / times[-1]), 0.02 * times / times[-1],
                    0.08 * times / times[-1]], 1)
    targets = np.stack([np.asarray(C.euler_to_matrix(*a)) for a in ang])
    truth = I.static_inverse(neck, times, targets)           # minimal-effort activations
    n = I.frame_steps(neck, times)
    s0 = D.NeckState(q=truth.q[0], qd=jnp.zeros(24), act=truth.act[0], t=jnp.zeros(()))
    frames = jax.jit(lambda u: I.simulate_frames(neck, s0, u, n))(truth.act)
    synth = np.asarray(jax.vmap(lambda q: C.skull_rotation(neck, q))(frames.q))
    res = I.fit_sequence(neck, times, synth, maxiter=25)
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


def test_config_validation(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[neck]\nduration = 0.5\nbogus = 1\n")
    with pytest.raises(FacejaxError, match=r"c.toml:neck.bogus: unknown key"):
        load_config(str(p))
    p.write_text("[neck]\ntone = 'high'\n")
    with pytest.raises(FacejaxError, match=r"neck.tone: expected float"):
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
