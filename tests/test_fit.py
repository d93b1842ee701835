"""The reduced equilibrium, the observation model's pieces, fit inputs and uncertainty."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.errors import FacejaxError
from facejax.face import reduced as R
from facejax.face.integrate import EquilibriumSolver, equilibrium
from facejax.face.model import Controls, build_face_model

pytestmark = pytest.mark.heavy(4)


@pytest.fixture(scope="module")
def patch_model():
    from conftest import _patch_face

    return build_face_model(_patch_face(6), with_muscles=False, dtype=np.float64)


def _load(model, scale):
    """A smooth downward push on the skin nodes, N."""
    f = np.zeros((model.nfree, 3))
    f[: model.nvert, 2] = -0.02
    f[: model.nvert, 0] = 0.01 * np.linspace(-1, 1, model.nvert)
    return scale * jnp.asarray(f)


def _patch_basis(model, extra=6, loads=(1.0, 2.0)):
    """A basis spanning the exact equilibria of two ``loads``, plus random directions."""
    # 100 updates: the two-level solve of the large push backtracks through ~60.
    tight = EquilibriumSolver(newton_steps=100, tol=1e-12, cg_rtol=1e-10, cg_max_steps=2000)
    origin = equilibrium(model, Controls.zeros(model), solver=tight).x
    cols = []
    for s in loads:
        c = Controls.zeros(model).replace(external=_load(model, s))
        cols.append(np.asarray(equilibrium(model, c, x0=origin, solver=tight).x - origin).ravel())
    rng = np.random.default_rng(0)
    cols += list(rng.normal(size=(extra, 3 * model.nfree)) * 1e-4)
    q, _ = np.linalg.qr(np.stack(cols, 1))
    return R.with_stiffness(model, origin, jnp.asarray(q.reshape(model.nfree, 3, -1)),
                            jnp.ones(q.shape[1])), tight


def test_reduced_equilibrium_matches_the_full_solve_in_its_span(patch_model):
    # Loads of a quarter of the other tests': under the full push this 6 mm patch has several
    # equilibria 2-3 mm apart (measured), and which one each solve finds depends on rounding.
    rb, tight = _patch_basis(patch_model, loads=(0.25, 0.5))
    c = Controls.zeros(patch_model).replace(external=_load(patch_model, 0.5))
    solver = R.ReducedSolver(newton_steps=200, tol=1e-13)
    q = R.solve_reduced(patch_model, rb, c, solver=solver)
    x_red = R.positions(patch_model, rb, c, q)
    x_full = equilibrium(patch_model, c, x0=rb.origin, solver=tight).x
    # The full solve's answer lies in the span; the two differ by the full solve's skull
    # projection and tolerance.
    assert float(R.stationarity(patch_model, rb, c, q)) < 1e-6
    assert float(jnp.max(jnp.abs(x_red - x_full))) < 1e-6
    assert float(jnp.max(jnp.abs(x_full - rb.origin))) > 4e-4


def test_reduced_equilibrium_gradient_matches_finite_differences(patch_model):
    rb, _ = _patch_basis(patch_model)
    solver = R.ReducedSolver(newton_steps=200, tol=1e-13, cg_steps=60, cg_rtol=1e-12)
    w = jnp.asarray(np.random.default_rng(1).normal(size=rb.rank))

    def objective(s):
        c = Controls.zeros(patch_model).replace(external=_load(patch_model, s))
        return jnp.dot(w, R.solve_reduced(patch_model, rb, c, solver=solver))

    s0, h = 1.3, 1e-4
    fd = (objective(s0 + h) - objective(s0 - h)) / (2 * h)
    # The solve's force residual (~1e-7 N, rounding in its back-tracking) limits the finite
    # difference itself to a few 1e-4.
    assert float(jax.grad(objective)(s0)) == pytest.approx(float(fd), rel=1e-3)
    assert float(jax.jvp(objective, (s0,), (1.0,))[1]) == pytest.approx(float(fd), rel=1e-3)


@pytest.mark.slow  # a solver-speed property with 200-step tight solves: about a minute on 2 cores
def test_tangent_stiffness_speeds_up_a_warm_started_solve(patch_model):
    rb, _ = _patch_basis(patch_model)
    tight = R.ReducedSolver(newton_steps=200, tol=1e-13)
    near_c = Controls.zeros(patch_model).replace(external=_load(patch_model, 1.8))
    c = Controls.zeros(patch_model).replace(external=_load(patch_model, 2.0))
    q_near = R.solve_reduced(patch_model, rb, near_c, solver=tight)
    kinv = R.tangent_stiffness_inv(patch_model, rb, near_c, q_near)
    h = jax.hessian(R.reduced_energy)(q_near, (patch_model, rb, near_c))
    assert np.allclose(np.asarray(kinv @ h), np.eye(rb.rank), atol=1e-6)
    # The next state of a sequence, warm-started from this one: with this state's stiffness
    # 6 steps reach 1e-9 N; with the neutral one, 2e-5 N (measured 4e-10 vs 2e-5).
    local = eqx.tree_at(lambda b: b.stiffness_inv, rb, kinv)
    six = R.ReducedSolver(newton_steps=6, tol=0.0)
    q_local = R.solve_reduced(patch_model, local, c, q_near, six)
    q_neutral = R.solve_reduced(patch_model, rb, c, q_near, six)
    assert float(R.stationarity(patch_model, local, c, q_local)) < 1e-8
    assert float(R.stationarity(patch_model, rb, c, q_neutral)) > 1e-6
    assert np.allclose(q_local, R.solve_reduced(patch_model, rb, c, solver=tight), atol=1e-9)


def test_coarse_preconditioner_leaves_the_full_equilibrium_unchanged(patch_model):
    rb, tight = _patch_basis(patch_model)
    c = Controls.zeros(patch_model).replace(external=_load(patch_model, 2.0))
    plain = equilibrium(patch_model, c, x0=rb.origin, solver=tight).x
    two_level = equilibrium(patch_model, c, x0=rb.origin, solver=tight,
                            coarse=R.coarse_space(rb)).x
    assert float(jnp.max(jnp.abs(two_level - plain))) < 1e-8


def test_concurrent_requests_for_an_uncached_basis_build_it_once(tmp_path, monkeypatch):
    """Two callers (test workers, parallel runs) asking for the same face's basis at once:
    one builds it, the other waits and loads the first one's file."""
    import threading
    import time

    class Tiny(eqx.Module):
        rest: jax.Array

    builds = []

    def slow_build(model, on_snapshot=None):
        builds.append(threading.get_ident())
        time.sleep(0.5)
        return R.ReducedBasis(model.rest, jnp.ones((2, 3, 1)), jnp.ones(1), jnp.eye(1))

    monkeypatch.setenv("FACEJAX_CACHE", str(tmp_path))
    monkeypatch.setattr(R, "build_basis", slow_build)
    model, got = Tiny(jnp.arange(6.0).reshape(2, 3)), []
    workers = [threading.Thread(target=lambda: got.append(R.load_or_build_basis(model)))
               for _ in range(2)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert len(builds) == 1 and len(got) == 2
    assert all(np.array_equal(b.origin, model.rest) and b.rank == 1 for b in got)
    assert (tmp_path / "reduced" / f"{R.model_key(model)}.npz").is_file()


def test_uncarry_inverts_carry_with_jaw_and_lids():
    from facejax.mesh import generic_face

    model = build_face_model(generic_face(0), dtype=np.float64)
    y = model.rest + 1e-3
    pose = jnp.asarray([0.3, 0.7, 0.2])
    back = R.uncarry(model, R.carry(model, y, pose), pose)
    assert float(jnp.max(jnp.abs(back - y))) < 1e-12
    from facejax.face.model import kinematic_guess

    c = Controls.zeros(model).replace(jaw=0.3, eyelid=[0.7, 0.2])
    assert np.allclose(R.carry(model, model.rest, pose), kinematic_guess(model, c), atol=1e-12)


# ----------------------------------------------------------------------------- inputs


def _features_folder(tmp_path, n=70, frames=2, scheme="ibug68+skin", conf=0.9, nan=False,
                     camera_size=(512, 512)):
    from facejax.render.camera import camera_to_json, frontal_camera

    d = tmp_path / "feat"
    d.mkdir()
    rows = ["frame,landmark,u,v,confidence"]
    for f in range(frames):
        for i in range(n):
            u = "nan" if (nan and f == 1 and i == 3) else f"{100 + i:.1f}"
            rows.append(f"{f},{i},{u},{200 + f:.1f},{conf}")
    (d / "features.csv").write_text("\n".join(rows) + "\n")
    meta = {"scheme": scheme, "point_ids": list(range(n)),
            "landmark_vertices": list(range(10, 10 + n)), "width": 512, "height": 512,
            "fps": 30.0, "face": {"level": 0},
            "camera": camera_to_json(frontal_camera(*camera_size))}
    (d / "features.json").write_text(json.dumps(meta))
    return d


def test_read_features_maps_ids_to_vertices(tmp_path):
    from facejax.fit.io import read_features

    f = read_features(_features_folder(tmp_path))
    assert f.uv.shape == (2, 70, 2) and f.vertices[5] == 15 and f.fps == 30.0


@pytest.mark.parametrize("kw, match", [
    ({"scheme": "dlib5"}, "unknown point scheme"),
    ({"nan": True}, "NaN"),
    ({"conf": 0.05}, "fewer than"),
])
def test_read_features_rejects_bad_input(tmp_path, kw, match):
    from facejax.fit.io import read_features

    with pytest.raises(FacejaxError, match=match):
        read_features(_features_folder(tmp_path, **kw))


def test_read_features_rejects_a_wrong_point_count(tmp_path):
    from facejax.fit.io import read_features

    d = _features_folder(tmp_path)
    meta = json.loads((d / "features.json").read_text())
    meta["point_ids"] = meta["point_ids"][:60]
    meta["landmark_vertices"] = meta["landmark_vertices"][:60]
    (d / "features.json").write_text(json.dumps(meta))
    with pytest.raises(FacejaxError, match="70 points, but"):
        read_features(d)


def test_camera_that_does_not_match_the_features_is_refused(tmp_path):
    from facejax.fit.io import check_camera, read_features

    f = read_features(_features_folder(tmp_path, camera_size=(640, 480)))
    with pytest.raises(FacejaxError, match="does not match"):
        check_camera(f.camera, f.width, f.height, "features")


def test_fit_command_reports_a_missing_input(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "facejax.app.cli", "fit", str(tmp_path / "none.mp4"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode != 0
    assert "none.mp4" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("extra", "needles"), [
    (["--retarget", "9"], ("--retarget 9", "0-3")),
    (["--retarget", "none.obj"], ("--retarget none.obj", "no such file")),
    (["--retarget", "{mesh}"], ("--retarget-landmarks FILE",)),
    (["--retarget", "{mesh}", "--retarget-landmarks", "none.json"], ("none.json",)),
    (["--retarget", "{mesh}", "--retarget-landmarks", "{mesh}", "--retarget-units", "ft"],
     ("--retarget-units", "'ft'")),
    (["--retarget", "1", "--retarget-units", "cm"], ("generic-face level",)),
    (["--retarget-landmarks", "{mesh}"], ("--retarget MESH",)),
])
def test_fit_command_refuses_a_bad_retarget_face_before_any_work(tmp_path, capsys, extra,
                                                                 needles):
    from facejax.app.cli import main

    feats = tmp_path / "features.csv"
    feats.write_text("frame,landmark,u,v,confidence\n")
    mesh = tmp_path / "head.obj"
    mesh.write_text("v 0 0 0\n")
    argv = ["fit", str(feats), "--out", str(tmp_path / "o"),
            *(a.format(mesh=mesh) for a in extra)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and all(n in err for n in needles), err
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- outputs


def test_retarget_plays_recovered_controls_on_an_imported_face(tmp_path):
    """``--retarget MESH``: the controls on another face, here the generic face widened 12 %
    and written out as an OBJ with its landmarks, then imported: the smile's frame moves the
    skin by millimetres, and the video holds every frame."""
    import dataclasses

    import cv2

    from facejax.app.commands.fit import write_retarget
    from facejax.face.build import build
    from facejax.face.controls import CONTROL_NAMES
    from facejax.mesh import generic_face
    from facejax.mesh.io import save_face

    face = generic_face(0)
    wide = dataclasses.replace(face, vertices=face.vertices * [1.12, 1.0, 1.0], name="wide")
    mesh, lms = save_face(wide, tmp_path / "wide" / "wide.obj")
    b = build({"mesh": str(mesh), "landmarks": str(lms), "units": None})
    u = np.zeros((2, len(CONTROL_NAMES)))
    for side in "lr":
        u[1, CONTROL_NAMES.index(f"zygomaticus_major_{side}")] = 0.7
    out = tmp_path / "rt"
    out.mkdir()
    figures = write_retarget(out, b, u, 10.0, 128)
    assert figures["face"] == "wide" and figures["frames"] == 2
    assert figures["max_skin_displacement_mm"] > 2.0, figures
    cap = cv2.VideoCapture(str(out / "retarget.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 2
    cap.release()
    assert cv2.imread(str(out / "retarget_face.png")).shape == (128, 128, 3)


def test_au_intensities_recover_an_action_unit():
    from facejax.face.expressions import au_controls
    from facejax.fit.clip import au_intensities
    from facejax.fit.observe import FIT_INDEX

    u = au_controls({"AU12": 0.6, "AU1": 0.3})[FIT_INDEX]
    names, aus = au_intensities(u[None])
    assert aus[0, names.index("AU12")] == pytest.approx(0.6, abs=1e-6)
    assert aus[0, names.index("AU1")] == pytest.approx(0.3, abs=1e-6)


def test_identifiability_names_controls_the_features_cannot_tell_apart():
    from facejax.fit.observe import FIT_CONTROLS, NFIT
    from facejax.fit.uncertainty import control_covariance, identifiability

    rng = np.random.default_rng(0)
    j = rng.normal(size=(200, NFIT + 6))
    j[:, 1] = j[:, 0]  # two controls that move the features identically
    j[:, 5] = 0.0  # a control the features do not see
    fisher = j.T @ j
    rep = identifiability(fisher, sigma_px=0.5)
    assert FIT_CONTROLS[5] in rep["unidentifiable"]
    assert [FIT_CONTROLS[0], FIT_CONTROLS[1]] in [p[:2] for p in rep["confused_pairs"]]
    # the covariance of a well-posed block is σ² F⁻¹
    cov = control_covariance(np.eye(NFIT + 6) * 4.0, 0.5)
    assert np.allclose(np.diag(cov), 0.25 / 4.0, rtol=1e-4)


def test_control_std_does_not_depend_on_the_pose_units():
    """The ridge that keeps F invertible is relative to each parameter's own information: the
    head translation in metres (~10⁸ px²/m² of information) must not hide a weak direction
    among the muscles, which it did with a ridge relative to F's mean diagonal."""
    from facejax.fit.observe import NFIT
    from facejax.fit.uncertainty import control_covariance

    rng = np.random.default_rng(1)
    j = rng.normal(size=(300, NFIT + 6))
    j[:, 1] = j[:, 0] + 0.03 * rng.normal(size=300)  # nearly confused: σ ~ 30× the others
    exact = np.sqrt(np.diag(np.linalg.inv(j.T @ j))[:NFIT])
    for scale in (1.0, 1e4):  # translation columns in other units (px per m against per cm)
        js = j.copy()
        js[:, NFIT + 3:] *= scale
        std = np.sqrt(np.diag(control_covariance(js.T @ js, 1.0)))
        assert np.allclose(std, exact, rtol=1e-2), (scale, std[:2], exact[:2])


def test_identifiability_judges_each_frame_at_its_own_solution():
    """A pair the features tell apart in one frame of four and confuse in the other three is
    named, with the number of frames; averaging the frames' information would hide it."""
    from facejax.fit.observe import FIT_CONTROLS, NFIT
    from facejax.fit.uncertainty import identifiability

    rng = np.random.default_rng(2)
    fishers = []
    for k in range(4):
        j = rng.normal(size=(200, NFIT + 6))
        if k > 0:
            j[:, 3] = j[:, 2] + 1e-4 * rng.normal(size=200)
        fishers.append(j.T @ j)
    rep = identifiability(np.stack(fishers), np.full(4, 0.5))
    assert FIT_CONTROLS[2] in rep["unidentifiable"] and FIT_CONTROLS[3] in rep["unidentifiable"]
    assert rep["frames_unidentifiable"][FIT_CONTROLS[2]] == 3
    assert [FIT_CONTROLS[2], FIT_CONTROLS[3]] == rep["confused_pairs"][0][:2]
    assert rep["weakest_frame"] in (1, 2, 3)
    assert not identifiability(np.mean(fishers, axis=0), 0.5)["unidentifiable"]


def test_bounded_std_is_the_truncated_normals_spread():
    """Against closed forms (well inside, the half-normal at a bound, the uniform of a box
    much narrower than the spread) and a quadrature of the truncated density."""
    from facejax.fit.uncertainty import bounded_std

    assert bounded_std(0.5, 0.01, 0.0, 1.0) == pytest.approx(0.01, rel=1e-9)
    assert bounded_std(0.0, 0.05, 0.0, 1.0) == pytest.approx(0.05 * np.sqrt(1 - 2 / np.pi),
                                                             rel=1e-9)
    assert bounded_std(0.0, 1e9, 0.0, 0.5) == pytest.approx(0.5 / np.sqrt(12), rel=1e-4)
    x = np.linspace(0.0, 1.0, 200001)
    p = np.exp(-0.5 * ((x - 0.1) / 0.2) ** 2)
    mean = np.trapezoid(x * p, x) / np.trapezoid(p, x)
    exact = np.sqrt(np.trapezoid((x - mean) ** 2 * p, x) / np.trapezoid(p, x))
    assert bounded_std(0.1, 0.2, 0.0, 1.0) == pytest.approx(exact, rel=1e-6)


@pytest.fixture(scope="module")
def jaw_observer():
    from conftest import _jaw_patch_observer

    return _jaw_patch_observer()


def test_reported_std_is_the_posterior_of_the_fits_cost(jaw_observer):
    """The standard deviations a fit reports come from the Gauss–Newton Hessian of the cost it
    minimises: it must equal the total confidence times JᵀJ of the fit's own residual vector
    (robust weights and priors included), differentiated through the implicit equilibrium. A
    control the features do not see (the patch has no muscles or lids) is unidentifiable by
    the features' σ, and reports the spread its priors alone give it at its bound."""
    from facejax.fit.frame import (
        SPARSITY_EPS,
        FitSettings,
        FrameData,
        FrameFit,
        residual_at,
        symmetric_pairs,
    )
    from facejax.fit.observe import NFIT, equilibrium_q, fit_bounds, observe
    from facejax.fit.uncertainty import (
        STD_LIMIT,
        feature_jacobian,
        frame_std,
        objective_information,
    )

    obs = jaw_observer
    # A strong temporal prior keeps the unseen controls' spread well inside their box.
    s = FitSettings(robust_px=0.5, symmetry_weight=1e-2, temporal_weight=200.0)
    u = np.zeros((2, NFIT))
    u[:, 35] = [0.04, 0.09]
    pose = np.tile([0.02, -0.03, 0.01, 0.001, -0.002, 0.0], (2, 1))
    observe_jit = eqx.filter_jit(observe)
    seen = [observe_jit(obs, jnp.asarray(a), jnp.asarray(p)) for a, p in zip(u, pose, strict=True)]
    qs = [q for _, q in seen]
    rng = np.random.default_rng(3)
    uv = np.stack([np.asarray(f) for f, _ in seen]) + rng.normal(0, 0.05, (2, 25, 2))
    uv[:, :3] += 3.0  # outliers, which the robust weights discount
    conf = rng.uniform(0.5, 1.0, (2, 25))
    fit = FrameFit(u=u, pose=pose, q=np.stack(qs), residual_px=np.zeros(2),
                   converged=np.ones(2, bool), iterations=np.ones(2, int), seconds=np.zeros(2))
    unc = frame_std(obs, fit, uv, conf, s)

    k = 1  # its temporal prior is frame 0's answer
    d = FrameData(jnp.asarray(uv[k]), jnp.asarray(conf[k]), jnp.asarray(u[0]), jnp.zeros(6),
                  qs[k])

    def residual(theta):
        q = equilibrium_q(obs, theta[:NFIT], qs[k])
        return residual_at(obs, s, theta[:NFIT], theta[NFIT:], q, d, linear=True)

    jac = np.asarray(jax.jit(jax.jacfwd(residual))(jnp.concatenate([jnp.asarray(u[k]),
                                                                   jnp.asarray(pose[k])])))
    jf, uv_fit = feature_jacobian(obs, jnp.asarray(u[k]), jnp.asarray(pose[k]), qs[k])
    a = objective_information(s, jf, uv_fit, uv[k], conf[k], u[k], u[0])
    np.testing.assert_allclose(a, conf[k].sum() * jac.T @ jac, rtol=1e-6,
                               atol=1e-9 * np.abs(a).max())

    unseen = np.flatnonzero(np.all(np.asarray(jf)[..., :NFIT] == 0, axis=(0, 1)))
    assert 35 not in unseen and len(unseen) >= 35
    assert np.all(unc.feature_std[k, unseen] > STD_LIMIT)
    lo, hi = fit_bounds()
    prior = s.l2_weight + s.sparsity_weight / SPARSITY_EPS + s.temporal_weight
    # (A left/right pair shares the symmetry prior, which ties their difference.)
    single = np.setdiff1d(unseen, symmetric_pairs())
    assert len(single)
    expect = np.sqrt(1 - 2 / np.pi) * unc.sigma[k] / np.sqrt(conf[k].sum() * prior)
    np.testing.assert_allclose(unc.std[k, single], expect, rtol=1e-4)
    assert np.all(unc.std[k] <= (hi - lo) / np.sqrt(12) + 1e-9)


@pytest.mark.slow
def test_inverse_demo_synthesizes_tracks_and_fits_a_clip(tmp_path):
    """The demo's main job end to end: synth -> track -> fit, with the outputs of `facejax fit`
    and errors against the hidden truth (minutes: it builds the level-0 reduced basis)."""
    from facejax.app.commands.fit import inverse_demo
    from facejax.app.progress import NullProgress

    s = inverse_demo(tmp_path, NullProgress(), size=256, max_steps=15)
    fit = tmp_path / "fit"
    for name in ("activations.csv", "activations_std.csv", "aus.csv", "head_pose.csv",
                 "summary.json", "identifiability.json", "activations.png", "residuals.png",
                 "resynthesis.mp4", "config.json"):
        assert (fit / name).is_file(), name
    assert len(s["converged"]) == s["frames"] == 9
    assert np.isfinite(s["errors_vs_truth"]["rmse_activation"])
    assert s["mean_residual_px"] < 3.0


# ----------------------------------------------------------------------------- gradients


@pytest.fixture(scope="module")
def small_observer():
    """Level 0 in float64 with a 6-mode basis (random smooth modes about the rest lattice)."""
    from facejax.fit.observe import Observer
    from facejax.mesh import generic_face
    from facejax.render.scene import framing_camera

    face = generic_face(0)
    model = build_face_model(face, dtype=np.float64)
    rng = np.random.default_rng(3)
    xs = np.asarray(model.rest)
    modes = [np.sin(xs @ rng.normal(size=3) * 40.0 + rng.uniform(0, 6)) [:, None] *
             rng.normal(size=3) for _ in range(6)]
    q, _ = np.linalg.qr(np.stack([m.ravel() for m in modes], 1))
    rb = R.with_stiffness(model, model.rest, jnp.asarray(q.reshape(model.nfree, 3, -1)),
                          jnp.ones(6))
    cam = framing_camera(face, 256, 256)
    solver = R.ReducedSolver(newton_steps=100, tol=1e-12, cg_steps=20, cg_rtol=1e-13)
    return Observer(model, rb, cam, jnp.asarray(face.ibug68), solver)


@pytest.mark.slow  # level 0 in float64: minutes of compilation and solves on 2 cores
def test_frame_cost_gradient_matches_finite_differences(small_observer):
    from facejax.fit.frame import FitSettings, FrameData, residual_vector
    from facejax.fit.observe import NFIT, observe

    obs = small_observer
    u_true = np.zeros(NFIT)
    u_true[[2, 9, 35]] = [0.4, 0.3, 0.1]
    pose = jnp.asarray([0.05, -0.1, 0.02, 0.003, -0.002, 0.01])
    target = observe(obs, jnp.asarray(u_true), pose)[0] + 0.3
    d = FrameData(target, jnp.ones(68), jnp.zeros(NFIT), pose, jnp.zeros(6))
    s = FitSettings(symmetry_weight=0.01)

    def cost(theta):
        return jnp.sum(residual_vector(obs, s, theta[:NFIT], theta[NFIT:], d) ** 2)

    theta = jnp.concatenate([jnp.full(NFIT, 0.2).at[35].set(0.05), pose])
    g = jax.grad(cost)(theta)
    for i, h in ((2, 1e-5), (35, 1e-6), (NFIT + 1, 1e-6), (NFIT + 5, 1e-7)):
        e = jnp.zeros_like(theta).at[i].set(h)
        fd = (cost(theta + e) - cost(theta - e)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-4, abs=1e-6), i


@pytest.mark.slow
def test_sequence_jacobian_matches_finite_differences(small_observer):
    """The rollout's explicit forward sensitivities against central differences of the
    converged rollout's residual, for a muscle, the jaw and a lid at three frames."""
    from facejax.fit.frame import FitSettings
    from facejax.fit.observe import NFIT
    from facejax.fit.sequence import reduced_dynamics, sequence_jacobian, sequence_residual

    obs = small_observer
    dyn = reduced_dynamics(obs, 1 / 30)
    carry0 = (jnp.zeros(6), jnp.zeros(6), jnp.zeros(obs.model.muscles.nmuscle))
    rng = np.random.default_rng(4)
    exc = jnp.asarray(rng.uniform(0.02, 0.1, (3, NFIT))).at[:, 35].set(0.02)
    poses = jnp.zeros((3, 6))
    target = jnp.asarray(rng.uniform(100, 150, (3, 68, 2)))
    args = (obs, dyn, carry0, FitSettings(), target, jnp.ones((3, 68)), poses)
    r, jac = sequence_jacobian(exc, *args)
    assert np.allclose(r, sequence_residual(exc, *args), atol=1e-12)
    for k, i, h in ((0, 2, 1e-5), (2, 9, 1e-5), (1, 35, 1e-6), (1, 37, 1e-6)):
        e = jnp.zeros_like(exc).at[k, i].set(h)
        fd = (sequence_residual(exc + e, *args) - sequence_residual(exc - e, *args)) / (2 * h)
        col = jac[:, k * NFIT + i]
        assert float(jnp.max(jnp.abs(col - fd))) <= 1e-5 * float(jnp.max(jnp.abs(fd))), (k, i)


def test_fit_solver_names_agree_with_the_config_schema():
    from facejax.config import FIT_SOLVERS
    from facejax.fit.frame import SOLVERS

    assert tuple(SOLVERS) == tuple(FIT_SOLVERS)


@pytest.mark.parametrize(("window_px", "robust_px"), [(0.0, 0.0), (8.0, 0.0), (0.0, 2.0)])
def test_frame_cost_pose_gradient_matches_finite_differences_on_the_patch(patch_model,
                                                                          window_px, robust_px):
    """The observation and frame cost differentiated with respect to the head pose (fast: the
    patch has no muscles, so the pose is what moves its points), with the points as vertices,
    as a tracker's window averages (:func:`facejax.fit.observe.with_window`) and with the
    robust (pseudo-Huber) error."""
    from conftest import _patch_face

    from facejax.fit.frame import FitSettings, FrameData, residual_vector
    from facejax.fit.observe import NFIT, Observer, with_window
    from facejax.render.camera import frontal_camera

    rb, _ = _patch_basis(patch_model)
    obs = Observer(patch_model, rb, frontal_camera(256, 256), jnp.arange(patch_model.nvert),
                   R.ReducedSolver(newton_steps=200, tol=1e-13, cg_steps=40, cg_rtol=1e-12))
    if window_px:
        obs = with_window(obs, _patch_face(6).faces, np.zeros(6), window_px)
        assert obs.stencil is not None and float(jnp.max(obs.stencil[1][:, 1])) > 0.05
    rng = np.random.default_rng(2)
    target = jnp.asarray(rng.uniform(100, 150, (patch_model.nvert, 2)))
    d = FrameData(target, jnp.ones(patch_model.nvert), jnp.zeros(NFIT), jnp.zeros(6),
                  jnp.zeros(rb.rank))
    s = FitSettings(robust_px=robust_px)
    u = jnp.full(NFIT, 0.1)

    def cost(pose):
        return jnp.sum(residual_vector(obs, s, u, pose, d) ** 2)

    pose = jnp.asarray([0.05, -0.1, 0.02, 0.003, -0.002, 0.01])
    g = jax.grad(cost)(pose)
    for i, h in ((0, 1e-6), (1, 1e-6), (3, 1e-7), (5, 1e-7)):
        e = jnp.zeros(6).at[i].set(h)
        fd = (cost(pose + e) - cost(pose - e)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-6), i


def test_reweighted_robust_residual_has_the_robust_costs_gradient(patch_model):
    """Box Gauss–Newton steps on the reweighted (IRLS) form of the pseudo-Huber error: its
    Jacobian times itself is the gradient of the robust cost, which the line search
    minimises, so the steps descend the cost that is reported."""
    from facejax.fit.frame import FitSettings, FrameData, residual_at
    from facejax.fit.observe import NFIT, Observer
    from facejax.render.camera import frontal_camera

    rb, _ = _patch_basis(patch_model)
    obs = Observer(patch_model, rb, frontal_camera(256, 256), jnp.arange(patch_model.nvert),
                   R.ReducedSolver(newton_steps=200, tol=1e-13, cg_steps=40, cg_rtol=1e-12))
    rng = np.random.default_rng(5)
    target = jnp.asarray(rng.uniform(100, 150, (patch_model.nvert, 2)))
    d = FrameData(target, jnp.asarray(rng.uniform(0.2, 1.0, patch_model.nvert)),
                  jnp.zeros(NFIT), jnp.zeros(6), jnp.zeros(rb.rank))
    s = FitSettings(robust_px=2.0)
    u, q = jnp.full(NFIT, 0.1), jnp.zeros(rb.rank)
    pose = jnp.asarray([0.05, -0.1, 0.02, 0.003, -0.002, 0.01])
    robust = residual_at(obs, s, u, pose, q, d)
    lin = residual_at(obs, s, u, pose, q, d, linear=True)
    assert float(jnp.max(jnp.abs(robust - lin))) > 1e-3  # the points are far: ρ is not e²
    grad = jax.grad(lambda p: 0.5 * jnp.sum(residual_at(obs, s, u, p, q, d) ** 2))(pose)
    jac = jax.jacfwd(lambda p: residual_at(obs, s, u, p, q, d, linear=True))(pose)
    np.testing.assert_allclose(np.asarray(jac.T @ lin), np.asarray(grad), rtol=1e-9,
                               atol=1e-12 * float(jnp.max(jnp.abs(grad))))


def test_cold_start_fits_each_frame_as_if_alone(jaw_observer):
    """``warm_start = false``: with no temporal prior, each frame of a clip is fitted exactly
    as it would be on its own (from neutral, the given pose), not from its predecessor."""
    from facejax.fit.frame import FitSettings, fit_frames
    from facejax.fit.observe import NFIT, observe

    obs = jaw_observer
    truth = np.zeros((2, NFIT))
    truth[:, 35] = [0.02, 0.08]  # the patch's lower half hangs on the jaw
    pose = np.zeros((2, 6))
    uv = np.stack([np.asarray(observe(obs, jnp.asarray(u), jnp.asarray(p))[0])
                   for u, p in zip(truth, pose, strict=True)])
    conf = np.ones(uv.shape[:2])
    s = FitSettings(pose="given", max_steps=4, temporal_weight=0.0, warm_start=False)
    cold = fit_frames(obs, uv, conf, pose, s)
    alone = fit_frames(obs, uv[1:], conf[1:], pose[1:], s)
    np.testing.assert_array_equal(cold.u[1], alone.u[0])
    assert cold.iterations[1] == alone.iterations[0]
    np.testing.assert_allclose(cold.u[:, 35], truth[:, 35], atol=2e-3)


def test_pseudo_huber_error_is_quadratic_near_zero_and_linear_far_out():
    from facejax.fit.frame import pseudo_huber_error

    delta = 0.5
    err = jnp.asarray([[1e-4, 0.0], [0.0, 3e-4], [30.0, 40.0], [0.0, 0.0]], jnp.float64)
    cost = jnp.sum(pseudo_huber_error(err, delta) ** 2, axis=1)
    norm = jnp.linalg.norm(err, axis=1)
    exact = 2 * delta**2 * (jnp.sqrt(1 + (norm / delta) ** 2) - 1)
    assert np.allclose(cost, exact, rtol=1e-6, atol=1e-20)  # exact cancels for small |e|
    assert np.allclose(cost[:2], norm[:2] ** 2, rtol=1e-6)  # least squares for small errors
    assert float(cost[2]) == pytest.approx(2 * delta * 50.0, rel=0.02)  # linear: 2 δ |e|
    g = jax.grad(lambda e: jnp.sum(pseudo_huber_error(e, delta) ** 2))(err)
    assert np.all(np.isfinite(g)) and np.allclose(g[3], 0.0)
