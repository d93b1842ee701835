"""The learned baseline (facejax.transducer): data generation, training, checkpoints, CLI.

A cheap observer stands in for the real one: the level-0 face with a 4-mode reduced basis
(rigid translations and one smooth mode) and 24 feature points, so a sample costs milliseconds
and the whole file runs in well under a minute. Training tests use a random linear map.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from facejax.errors import FacejaxError

pytestmark = pytest.mark.heavy(2)

NPOINT = 24


@pytest.fixture(scope="module")
def obs():
    import facejax.face.reduced as R
    from facejax.face.build import build
    from facejax.fit.observe import Observer
    from facejax.render.camera import orbit_camera
    from facejax.vision.points import default_landmark_vertices

    b = build({"level": 0})
    m = b.model
    x = np.asarray(m.rest, np.float64)
    modes = np.zeros((m.nfree, 3, 4))
    modes[:, 0, 0] = modes[:, 1, 1] = modes[:, 2, 2] = 1.0
    modes[:, 2, 3] = x[:, 1] - x[:, 1].mean()
    q, _ = np.linalg.qr(modes.reshape(-1, 4))
    basis = jnp.asarray(q.reshape(m.nfree, 3, 4), jnp.float32)
    ones = jnp.ones(4, jnp.float32)
    rb = R.with_stiffness(m, m.rest, basis, ones)
    cam = orbit_camera(480, 480, 0.0, 0.0, 0.6, 30.0, (0.0, 0.0, 0.08))
    return Observer(m, rb, cam, jnp.asarray(default_landmark_vertices(b.face)[:NPOINT]))


@pytest.fixture(scope="module")
def ref(obs):
    from facejax.transducer.features import neutral_jit

    return neutral_jit(obs)


def _gen(**kw):
    from facejax.transducer import GeneratorConfig

    base = dict(samples=18, views=3, chunk_size=2, batch_size=2, iterations=6)
    return GeneratorConfig(**{**base, **kw})


def _same(a, b):
    return all(np.array_equal(a.arrays()[k], b.arrays()[k], equal_nan=True) for k in a.arrays())


# ----------------------------------------------------------------------------- sampling


def test_samplers_stay_in_bounds_and_are_seeded():
    from facejax.fit.observe import NFIT, fit_bounds
    from facejax.transducer.sampling import TEST_SAMPLERS, sample_controls, sample_poses

    lo, hi = fit_bounds()
    for kind in TEST_SAMPLERS:
        u = sample_controls(np.random.default_rng(3), 60, kind)
        assert u.shape == (60, NFIT)
        assert np.all(u >= lo) and np.all(u <= hi), kind
        assert np.any(u > 0), kind
        again = sample_controls(np.random.default_rng(3), 60, kind)
        assert np.array_equal(u, again)
    p = sample_poses(np.random.default_rng(0), 100, 15.0)
    assert np.all(np.abs(p[:, :2]) <= np.radians(15.0) + 1e-12)
    assert np.all(np.abs(p[:, 2]) <= np.radians(7.5) + 1e-12)
    with pytest.raises(FacejaxError, match="transducer.sampler"):
        sample_controls(np.random.default_rng(0), 1, "gaussian")


# ----------------------------------------------------------------------------- data


def test_tiny_dataset_regenerates_identically(obs, tmp_path):
    from facejax.transducer import generate_dataset, load_dataset, save_dataset

    a = generate_dataset(obs, _gen())
    b = generate_dataset(obs, _gen())
    assert len(a) == 18 and a.uv.shape == (18, NPOINT, 2)
    assert _same(a, b)
    assert np.all(np.isfinite(a.uv))
    # rows of one group share controls and differ in pose; noise is on uv only
    assert np.array_equal(a.u[0], a.u[2]) and not np.array_equal(a.pose[0], a.pose[1])
    assert np.allclose(a.uv, a.uv_clean, atol=5.0) and not np.array_equal(a.uv, a.uv_clean)
    c = generate_dataset(obs, _gen(seed=1))
    assert not np.array_equal(a.u, c.u)
    # The same equilibria vmapped in pairs (as on an accelerator): the same samples.
    v = generate_dataset(obs, _gen(vmap_width=2))
    assert np.array_equal(v.u, a.u) and np.array_equal(v.pose, a.pose)
    np.testing.assert_allclose(v.uv_clean, a.uv_clean, atol=1e-3)
    save_dataset(tmp_path / "d.npz", a)
    d = load_dataset(tmp_path / "d.npz")
    assert _same(a, d) and d.meta["counts"]["samples"] == 18
    assert d.meta["generator"]["seed"] == 0


def test_interrupted_generation_resumes_to_the_same_dataset(obs, tmp_path):
    from facejax.transducer import generate_dataset

    gen = _gen()
    full = generate_dataset(obs, gen)

    class Stop(Exception):
        pass

    def stop_after_two(i):
        if i == 1:
            raise Stop

    chunks = tmp_path / "chunks"
    with pytest.raises(Stop):
        generate_dataset(obs, gen, chunks, on_chunk=stop_after_two)
    assert len(list(chunks.glob("chunk_*.npz"))) == 2
    (chunks / "chunk_00001.npz").write_bytes(b"half a file")  # a damaged chunk is redone
    resumed = generate_dataset(obs, gen, chunks)
    assert resumed.meta["counts"]["resumed_samples"] == 6
    assert _same(full, resumed)
    # another generator config in the same folder starts over
    other = generate_dataset(obs, _gen(feature_noise_px=1.0), chunks)
    assert other.meta["counts"]["resumed_samples"] == 0


def test_dataset_errors(tmp_path):
    from facejax.transducer import load_dataset

    with pytest.raises(FacejaxError, match="no such file"):
        load_dataset(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(FacejaxError, match="bad.npz"):
        load_dataset(bad)


# ----------------------------------------------------------------------------- features


def test_neutral_features_are_zero_at_any_pose(obs, ref):
    import equinox as eqx

    from facejax.fit.observe import project_points
    from facejax.transducer.features import displacements

    displacements = eqx.filter_jit(displacements)
    assert 0.02 < float(ref.scale) < 0.1  # a face is a few centimetres across
    for pose in (np.zeros(6), np.array([0.2, -0.3, 0.1, 0.01, -0.01, 0.02])):
        pose = jnp.asarray(pose, jnp.float32)
        uv0 = project_points(obs, pose, ref.points)
        assert float(jnp.max(jnp.abs(displacements(obs, ref, uv0, pose)))) < 1e-4
        # a face-frame shift of 1 mm in x reads as 1 mm / scale at any pose, to first order
        uv1 = project_points(obs, pose, ref.points + jnp.array([1e-3, 0.0, 0.0]))
        d = displacements(obs, ref, uv1, pose)
        assert np.allclose(np.asarray(d[:, 0]) * float(ref.scale), 1e-3, rtol=0.05)
        # lost points (NaN) count as unmoved
        d = displacements(obs, ref, uv1.at[0].set(jnp.nan), pose)
        assert np.all(np.isfinite(np.asarray(d))) and float(jnp.abs(d[0]).max()) == 0.0


# ----------------------------------------------------------------------------- training


def _linear_data(n=240, nin=20, nout=6, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, nin))
    w = rng.normal(size=(nin, nout)) / np.sqrt(nin)
    return x, 1.0 / (1.0 + np.exp(-2.0 * x @ w))


SMALL = dict(hidden=(16,), epochs=15, batch_size=32, patience=5, learning_rate=1e-2)


def test_training_lowers_validation_loss():
    from facejax.transducer import TrainSettings, fit_mlp

    x, y = _linear_data()
    res = fit_mlp(x, y, TrainSettings(**SMALL))
    assert res.best_val_loss < 0.5 * res.initial_val_loss
    assert res.history["val_loss"][0] == res.initial_val_loss
    assert len(set(res.train_index) & set(res.val_index)) == 0
    r = fit_mlp(x, y, TrainSettings(**{**SMALL, "epochs": 3, "schedule": "warmup_cosine"}))
    assert r.best_val_loss < r.initial_val_loss
    from facejax.transducer.train import SCHEDULES, schedule

    for name in SCHEDULES:
        lr = schedule(TrainSettings(schedule=name, learning_rate=1e-2), 100)
        assert 0 < float(lr(99)) <= 1e-2 + 1e-12 and float(lr(50)) <= 1e-2 + 1e-12


def test_groups_stay_on_one_side_of_the_split():
    from facejax.transducer.train import split

    groups = np.repeat(np.arange(30), 4)
    tr, va = split(len(groups), 0.2, 0, groups)
    assert not set(groups[tr]) & set(groups[va])
    assert len(set(groups[va])) == 6


def test_fixed_seed_gives_identical_weights():
    from facejax.transducer import TrainSettings, fit_mlp

    x, y = _linear_data()
    s = TrainSettings(**{**SMALL, "epochs": 4})
    a, b = fit_mlp(x, y, s), fit_mlp(x, y, s)
    la, lb = jax.tree_util.tree_leaves(a.mlp), jax.tree_util.tree_leaves(b.mlp)
    assert all(np.array_equal(p, q) for p, q in zip(la, lb, strict=True))
    c = fit_mlp(x, y, TrainSettings(**{**SMALL, "epochs": 4, "seed": 1}))
    lc = jax.tree_util.tree_leaves(c.mlp)
    assert not all(np.array_equal(p, q) for p, q in zip(la, lc, strict=True))


# ----------------------------------------------------------------------------- model


def _random_transducer(obs, scale=30.0, seed=0):
    from facejax.fit.observe import NFIT
    from facejax.transducer import MLP, make_transducer
    from facejax.transducer.features import ninput

    nin = ninput(obs.npoint)
    mlp = MLP(nin, (8,), NFIT, "tanh", jax.random.PRNGKey(seed))
    mlp = jax.tree_util.tree_map(lambda a: a * scale, mlp)  # saturate the outputs
    return make_transducer(mlp, np.zeros(nin), np.full(nin, 0.01), np.asarray(obs.vertices))


def test_predictions_stay_within_bounds(obs, ref):
    from facejax.fit.observe import NFIT, fit_bounds
    from facejax.transducer import predict

    lo, hi = fit_bounds()
    tr = _random_transducer(obs)
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 480, (4, NPOINT, 2))
    uv[0, :3] = np.nan
    pose = rng.uniform(-0.3, 0.3, (4, 6)) * [1, 1, 1, 0.03, 0.03, 0.03]
    u = predict(tr, obs, uv, pose, ref=ref)
    assert u.shape == (4, NFIT) and np.all(np.isfinite(u))
    assert np.all(u >= lo) and np.all(u <= hi)
    assert np.any(u < lo + 0.01 * (hi - lo)) and np.any(u > hi - 0.01 * (hi - lo))
    with pytest.raises(FacejaxError, match="expected features"):
        predict(tr, obs, uv[:, :5], pose, ref=ref)


def test_checkpoint_round_trips_and_bad_folders_fail(obs, ref, tmp_path):
    from facejax.transducer import load_transducer, predict, save_transducer

    tr = _random_transducer(obs, scale=1.0, seed=3)
    save_transducer(tmp_path / "t", tr, {"training": {"note": "test"}})
    back = load_transducer(tmp_path / "t")
    for p, q in zip(jax.tree_util.tree_leaves(tr), jax.tree_util.tree_leaves(back), strict=True):
        assert np.array_equal(np.asarray(p), np.asarray(q))
    assert back.vertices == tr.vertices and back.mlp.activation == "tanh"
    rng = np.random.default_rng(1)
    uv, pose = rng.uniform(100, 300, (4, NPOINT, 2)), np.zeros((4, 6))
    assert np.array_equal(predict(tr, obs, uv, pose, ref=ref),
                          predict(back, obs, uv, pose, ref=ref))

    with pytest.raises(FacejaxError, match="no such folder"):
        load_transducer(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FacejaxError, match="not a transducer folder"):
        load_transducer(tmp_path / "empty")
    meta = json.loads((tmp_path / "t" / "transducer.json").read_text())
    (tmp_path / "t" / "transducer.eqx").write_bytes(b"\0" * 10)
    with pytest.raises(FacejaxError, match="damaged"):
        load_transducer(tmp_path / "t")
    meta["hyper"]["hidden"] = "wide"
    save_transducer(tmp_path / "u", tr)
    (tmp_path / "u" / "transducer.json").write_text(json.dumps(meta))
    with pytest.raises(FacejaxError, match="not a valid transducer"):
        load_transducer(tmp_path / "u")
    (tmp_path / "u" / "transducer.json").write_text("{")
    with pytest.raises(FacejaxError, match="not valid JSON"):
        load_transducer(tmp_path / "u")


def test_train_transducer_on_a_tiny_dataset(obs, ref, tmp_path):
    from facejax.transducer import (
        TrainSettings,
        generate_dataset,
        load_transducer,
        plot_history,
        predict,
        save_transducer,
        train_transducer,
    )

    ds = generate_dataset(obs, _gen(samples=30))
    tr, res = train_transducer(obs, ds, TrainSettings(**{**SMALL, "epochs": 3}))
    assert res.best_val_loss < res.initial_val_loss
    save_transducer(tmp_path / "t", tr)
    plot_history(tmp_path / "curve.png", res)
    assert (tmp_path / "curve.png").stat().st_size > 1000
    u = predict(load_transducer(tmp_path / "t"), obs, ds.uv[:4], ds.pose[:4], ref=ref)
    assert np.array_equal(u, predict(tr, obs, ds.uv[:4], ds.pose[:4], ref=ref))


# ----------------------------------------------------------------------------- CLI


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    from facejax.app.cli import main

    assert main(["transducer", "train", "--config", str(tmp_path / "none.toml"), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.toml" in err[0]
    cfg = tmp_path / "c.toml"
    cfg.write_text('[transducer]\nsampler = "gaussian"\n')
    assert main(["transducer", "generate", "--config", str(cfg), "--out",
                 str(tmp_path / "d.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "transducer.sampler" in err[0]
    assert main(["transducer", "generate", "--config", str(cfg), "--out",
                 str(tmp_path / "d.txt")]) == 2
