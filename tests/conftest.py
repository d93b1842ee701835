"""Test configuration: float64 (the library never enables x64 itself), the XLA:CPU flags, a
compilation cache and a facejax cache of the test run's own, and the order of the test files."""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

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
        path = tempfile.mkdtemp(prefix="facejax-test-xla-")
        atexit.register(shutil.rmtree, path, ignore_errors=True)
        os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    return os.environ["JAX_COMPILATION_CACHE_DIR"]


jax.config.update("jax_compilation_cache_dir", _shared_compilation_cache())


def _own_facejax_cache() -> str:
    """The tests' reduced bases and other cached artifacts go to a folder of the run's own,
    never the user's ``~/.cache/facejax``: ``$FACEJAX_TEST_CACHE`` when set (to keep them
    between local runs), else a temporary folder the xdist workers and the CLI and notebook
    subprocesses share (the controller makes it before it starts them, and they inherit it)."""
    path = os.environ.get("FACEJAX_TEST_CACHE") or os.environ.get("_FACEJAX_RUN_CACHE")
    if not path:
        path = tempfile.mkdtemp(prefix="facejax-test-cache-")
        atexit.register(shutil.rmtree, path, ignore_errors=True)
        os.environ["_FACEJAX_RUN_CACHE"] = path
    os.environ["FACEJAX_CACHE"] = path
    return path


_own_facejax_cache()

# Files marked ``pytestmark = pytest.mark.heavy(minutes)`` (their rough time on 2 cores) run
# first, longest first, by the durations the last run recorded in pytest's cache where there
# are some, else by the mark: xdist (``--dist loadfile --no-loadscope-reorder`` in
# pyproject.toml) hands each worker whole files in this order, so the long ones do not start
# late and leave one worker alone at the end.
DURATIONS_KEY = "facejax/file_durations"
_DURATIONS: dict[str, float] = {}


def pytest_configure(config):
    config.addinivalue_line("markers", "heavy(minutes): a test file that takes minutes")


def pytest_collection_modifyitems(config, items):
    cache = getattr(config, "cache", None)  # None with -p no:cacheprovider
    recorded = cache.get(DURATIONS_KEY, {}) if cache is not None else {}

    def rank(item):
        mark = item.get_closest_marker("heavy")
        if mark is None:
            return (1, 0.0)
        return (0, -recorded.get(item.path.name, 60.0 * (mark.args[0] if mark.args else 1)))

    items.sort(key=rank)  # stable: files stay whole


def pytest_runtest_logreport(report):
    if report.when == "call":
        name = Path(report.fspath).name
        _DURATIONS[name] = _DURATIONS.get(name, 0.0) + report.duration


def pytest_sessionfinish(session):
    # The controller sees every worker's reports; a full run's figures replace older ones.
    cache = getattr(session.config, "cache", None)
    if _DURATIONS and cache is not None and not hasattr(session.config, "workerinput"):
        cache.set(DURATIONS_KEY, {**cache.get(DURATIONS_KEY, {}), **_DURATIONS})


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
