"""Test configuration: float64 and strict promotion, as the library never sets them itself."""

import os

from facejax.xla_flags import set_xla_cpu_flags

set_xla_cpu_flags()  # before jax is imported anywhere (see facejax/xla_flags.py)

import warnings  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

warnings.filterwarnings("ignore", message=".*JAXopt.*")
jax.config.update("jax_enable_x64", True)


def _shared_compilation_cache() -> str:
    """One persistent XLA compilation cache for the whole run: the xdist workers and the
    notebook and CLI subprocesses the tests start compile many of the same programs (the
    level-0 face's equilibrium and fit, ~30 s each), so each is compiled once. The controller
    makes the folder before it starts the workers, which inherit the variable."""
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        import atexit
        import shutil
        import tempfile

        path = tempfile.mkdtemp(prefix="facejax-test-xla-")
        atexit.register(shutil.rmtree, path, ignore_errors=True)
        os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    return os.environ["JAX_COMPILATION_CACHE_DIR"]


jax.config.update("jax_compilation_cache_dir", _shared_compilation_cache())

# The test files by their time on 2 cores, longest first (measured 2026-12-21: test_tissue.py
# ~290 s down to test_cli_face.py ~35 s; the rest take seconds). pytest-xdist hands each worker
# whole files in collection order (``--no-loadscope-reorder`` in pyproject.toml; its default
# order is by test count, which starts some long files late), so longest-first keeps both
# workers busy to the end (a clean clone: 15:58 against 16:33 in the same hour).
LONGEST_FIRST = ("test_tissue.py", "test_fit.py", "test_muscles.py", "test_synth.py",
                 "test_reduced_dynamics.py", "test_stiffness.py", "test_neck_inverse.py",
                 "test_transducer.py", "test_fit_accuracy.py", "test_neck.py",
                 "test_notebooks.py", "test_track.py", "test_parallel.py", "test_run.py",
                 "test_cli_face.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files stay whole


# check_grads modes through the implicit solves: reverse mode linearises through their custom
# JVP rules and transposes their linear solves, so it checks both against finite differences;
# a forward check compiled a third program of each tight solve (~30-60 % of those tests' time).
REVERSE_THROUGH_SOLVES = ("rev",)

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "reference")


def _patch_face(n: int = 7, radius: float = 0.1, size: float = 0.04, thickness: float = 0.006):
    """A small spherical-cap surface (n×n grid) standing in for a face in unit tests."""
    from facejax.mesh.facemesh import FaceMesh

    s = np.linspace(-size / 2, size / 2, n)
    gx, gy = np.meshgrid(s, s)
    z = np.sqrt(radius**2 - gx**2 - gy**2) - radius + 0.09
    v = np.stack([gx.ravel(), gy.ravel(), z.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                            np.stack([a, d, c], -1).reshape(-1, 3)])
    nv = v.shape[0]
    langer = np.tile([1.0, 0.0, 0.0], (nv, 1))
    return FaceMesh(
        vertices=v, faces=faces, uv=(v[:, :2] - v[:, :2].min(0)) / size, landmarks={},
        thickness=np.full(nv, thickness), mandible=np.zeros(nv),
        hinge=np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]]), langer=langer,
        texture=np.full((4, 4, 3), 200, np.uint8), name="patch")


def _jaw_patch(n: int = 5, nmode: int = 4, seed: int = 0):
    """(face, model, basis): an n×n patch whose lower half hangs on the jaw, its float64 model
    without muscles, and a reduced basis of ``nmode`` random orthonormal modes."""
    import dataclasses

    import jax.numpy as jnp

    from facejax.face import reduced as R
    from facejax.face.model import build_face_model

    face = _patch_face(n)
    face = dataclasses.replace(face, mandible=(face.vertices[:, 1] < 0).astype(float))
    model = build_face_model(face, with_muscles=False, dtype=np.float64)
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3 * model.nfree, nmode)))
    rb = R.with_stiffness(model, model.rest, jnp.asarray(q.reshape(model.nfree, 3, nmode)),
                          jnp.ones(nmode))
    return face, model, rb


def _jaw_patch_observer():
    """An :class:`~facejax.fit.observe.Observer` of a 5×5 patch without muscles whose lower
    half hangs on the jaw (float64, 4 random modes, every vertex a feature): frame fits whose
    only identifiable control is ``jaw_open``."""
    import jax.numpy as jnp

    from facejax.fit.observe import Observer
    from facejax.render.camera import Camera

    _, model, rb = _jaw_patch()
    cam = Camera(2000.0, 2000.0, 127.5, 127.5, np.eye(3), [0.0, 0.0, 0.3], 256, 256)
    return Observer(model, rb, cam, jnp.arange(model.nvert))


@pytest.fixture
def patch_face():
    return _patch_face()


@pytest.fixture
def shared_reference():
    path = os.path.abspath(SHARED)
    if not os.path.isdir(path):
        pytest.skip("../shared/data/reference is not present")
    return path
