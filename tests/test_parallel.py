"""facejax.parallel: a batch sharded over 4 CPU devices gives the unsharded vmap's results."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.heavy(1)

ROOT = Path(__file__).resolve().parents[1]
TOL = 1e-6  # sharded vs unsharded, float64 (the items are independent: in practice exact)

SCRIPT = textwrap.dedent("""
    import os, sys, json
    sys.path.insert(0, {tests!r})
    from facejax.xla_flags import set_xla_cpu_flags
    set_xla_cpu_flags()
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from conftest import _patch_face
    from facejax.face.model import Controls, build_face_model
    from facejax.face.integrate import EquilibriumSolver, equilibrium
    from facejax.parallel import batch_mesh, padded_size, sharded_vmap

    assert jax.device_count() == 4, jax.devices()
    model = build_face_model(_patch_face(5), with_muscles=False, dtype=np.float64)
    solver = EquilibriumSolver(newton_steps=12, tol=1e-13, cg_rtol=1e-10, cg_max_steps=300)
    base = Controls.zeros(model)
    push = jnp.linspace(-2e-3, 3e-3, 6)  # N per node along z: 6 items, padded to 8

    def rest(p, model):
        c = base.replace(external=jnp.zeros((model.nfree, 3)).at[:, 2].set(p))
        return equilibrium(model, c, solver=solver).x

    sharded = sharded_vmap(rest, push, model, in_axes=(0, None))
    plain = jax.jit(jax.vmap(rest, in_axes=(0, None)))(push, model)
    shards = {{int(s.device.id) for s in sharded.addressable_shards}}
    # a cheap face function too: the conservative force at perturbed positions
    rng = np.random.default_rng(0)
    x0 = np.asarray(rest(0.0, model))
    xs = x0 + 1e-4 * rng.standard_normal((5, *x0.shape))
    from facejax.face.model import conservative_force
    def grad_e(x, model):
        return conservative_force(model, x, base)
    g1 = sharded_vmap(grad_e, xs, model, in_axes=(0, None))
    g0 = jax.vmap(grad_e, in_axes=(0, None))(xs, model)
    print(json.dumps({{
        "shape": list(sharded.shape), "plain_shape": list(plain.shape),
        "err": float(jnp.abs(sharded - plain).max()),
        "moved": float(jnp.abs(plain[-1] - plain[0]).max()),
        "grad_err": float(jnp.abs(g1 - g0).max()), "grad_scale": float(jnp.abs(g0).max()),
        "devices": sorted(shards), "spec": str(sharded.sharding.spec),
        "padded": padded_size(6, 4), "mesh": dict(batch_mesh().shape)}}))
""")


def _run_on_4_cpu_devices(tmp_path, script: str, timeout: int) -> dict:
    """Run ``script`` (formatted with the tests folder) in a fresh process that sees 4 CPU
    devices; its last stdout line is JSON."""
    import json

    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
                        ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    path = tmp_path / "on_4_devices.py"
    path.write_text(script.format(tests=str(ROOT / "tests")))
    r = subprocess.run([sys.executable, str(path)], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_sharded_equals_unsharded_on_4_cpu_devices(tmp_path):
    out = _run_on_4_cpu_devices(tmp_path, SCRIPT, 300)
    assert out["shape"] == out["plain_shape"] and out["shape"][0] == 6
    assert out["moved"] > 1e-5, out  # the pushes really differ
    assert out["err"] <= TOL, out
    assert out["grad_err"] <= TOL * max(1.0, out["grad_scale"]), out
    assert out["padded"] == 8 and out["mesh"] == {"batch": 4}
    assert len(out["devices"]) == 4, out  # the work really was spread over the devices


def test_in_process_single_device_and_errors():
    import jax.numpy as jnp

    from facejax.parallel import padded_size, sharded_vmap

    x = jnp.arange(10.0).reshape(5, 2)
    y = sharded_vmap(lambda a, s: (a * s).sum(), x, 3.0, in_axes=(0, None))
    np.testing.assert_allclose(np.asarray(y), np.asarray((x * 3).sum(1)))
    assert padded_size(5, 4) == 8 and padded_size(8, 4) == 8 and padded_size(0, 2) == 2
    with pytest.raises(ValueError, match="disagree"):
        sharded_vmap(lambda a, b: a + b, jnp.ones(3), jnp.ones(4))
    with pytest.raises(ValueError, match="no batched"):
        sharded_vmap(lambda a: a, jnp.ones(3), in_axes=None)
    with pytest.raises(ValueError, match="in_axes"):
        sharded_vmap(lambda a: a, jnp.ones(3), in_axes=1)


FIT_SCRIPT = textwrap.dedent("""
    import sys, json
    sys.path.insert(0, {tests!r})
    from facejax.xla_flags import set_xla_cpu_flags
    set_xla_cpu_flags()
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from conftest import _jaw_patch_observer
    from facejax.fit.frame import FitSettings, fit_frames
    from facejax.fit.observe import NFIT, observe
    from facejax.parallel import batch_mesh

    assert jax.device_count() == 4, jax.devices()
    obs = _jaw_patch_observer()
    jaw = 35  # the patch has no muscles; its lower half hangs on the jaw
    truth = np.zeros((4, NFIT))
    truth[:, jaw] = np.linspace(0.02, 0.08, 4)
    pose = np.zeros((4, 6))
    uv = np.stack([np.asarray(observe(obs, jnp.asarray(u), jnp.asarray(p))[0])
                   for u, p in zip(truth, pose)])
    s = FitSettings(pose="given", batch_frames=4, max_steps=4)
    four = fit_frames(obs, uv, np.ones(uv.shape[:2]), pose, s)
    one = fit_frames(obs, uv, np.ones(uv.shape[:2]), pose, s,
                     mesh=batch_mesh(jax.devices()[:1]))
    print(json.dumps({{"err": float(np.abs(four.u - one.u).max()),
                      "jaw_err": float(np.abs(four.u[:, jaw] - truth[:, jaw]).max()),
                      "residual_px": float(four.residual_px.max())}}))
""")


@pytest.mark.slow  # two compilations of the batched frame fit: about a minute on 2 cores
def test_batched_fit_sharded_over_4_cpu_devices_equals_one_device(tmp_path):
    out = _run_on_4_cpu_devices(tmp_path, FIT_SCRIPT, 600)
    assert out["err"] <= TOL, out
    assert out["jaw_err"] < 1e-3 and out["residual_px"] < 0.05, out  # the fits are real
