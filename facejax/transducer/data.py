"""Training data from the simulator: sampled controls and poses → 2D features, in resumable
chunks.

A dataset is a ``.npz`` with

  u         (N, NFIT) float32   fitted controls (FIT_CONTROLS order), within their bounds
  pose      (N, 6) float32      head pose: axis-angle rad, translation m
  uv        (N, n, 2) float32   features with noise, px
  uv_clean  (N, n, 2) float32   features without noise, px
  update_m  (N,) float32        the equilibrium solver's last update (convergence), m
  group     (N,) int32          which equilibrium the row views (rows of one group share u)

and a metadata JSON beside it (same name, ``.json``): the generator config, the seed, counts
(samples, points, non-finite and unconverged samples), the observer's identity (model hash,
camera, feature vertices) and the control names.

The equilibrium is the expensive part (~0.2–0.3 s per sample on level 0, 2 cores) and the
head pose enters only the projection, so each sampled control vector is solved once and seen
from ``views`` random head poses (rows of one ``group``; the validation split keeps groups
whole). Generation (:func:`generate_dataset`) samples chunk ``i`` from its own random streams
(``numpy.random.default_rng([seed, stream, i])``: controls, poses and noise apart), solves its
equilibria with one jitted, vmapped batch function (:func:`facejax.transducer.solve.
points_batch`) and writes ``chunk_iiiii.npz`` atomically into a chunk folder. Run again with
the same generator config and observer, it keeps the finished chunks and computes the rest, so
an interrupted generation resumes and gives the same arrays as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from facejax.atomic import atomic_path, write_json
from facejax.errors import FacejaxError
from facejax.face.reduced import model_key
from facejax.render.camera import camera_to_json
from facejax.transducer.sampling import TEST_SAMPLERS, control_names, sample_controls, sample_poses
from facejax.transducer.solve import BFGSSolver, neutral_stiffness_inv, points_batch, project_batch

DATASET_FORMAT = "facejax-transducer-dataset"
DATASET_VERSION = 1
ARRAYS = ("u", "pose", "uv", "uv_clean", "update_m", "group")
UNCONVERGED_M = 1e-3  # a sample whose last solver update exceeds this (~0.5 px) is flagged


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """How samples are drawn (see :mod:`facejax.transducer.sampling`) and solved.

    samples: rows; views: head poses per solved control vector; sampler: mixed, au, uniform,
    expressions (or au_heldout, the unseen AU pairs); pose_range_deg: rotation range;
    translation_m: (3,) translation range, m; feature_noise_px: Gaussian noise per coordinate,
    px; seed; chunk_size: equilibria per chunk file; batch_size: equilibria per jitted call;
    vmap_width: equilibria of a call solved together by ``vmap`` (0: :func:`auto_vmap_width`);
    iterations, tol (m): the BFGS equilibrium's budget.
    """

    samples: int = 20000
    views: int = 8
    sampler: str = "mixed"
    pose_range_deg: float = 15.0
    translation_m: tuple[float, float, float] = (0.01, 0.01, 0.03)
    feature_noise_px: float = 0.5
    seed: int = 0
    chunk_size: int = 32
    batch_size: int = 2
    vmap_width: int = 0
    iterations: int = 30
    tol: float = 1e-6

    def __post_init__(self):
        if self.sampler not in TEST_SAMPLERS:
            raise FacejaxError(f"transducer.sampler: expected one of {', '.join(TEST_SAMPLERS)}"
                               f", got {self.sampler!r}")
        for name in ("samples", "views", "chunk_size", "batch_size", "iterations"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise FacejaxError(f"generator.{name}: expected a positive integer, got {v!r}")
        if not (isinstance(self.vmap_width, int) and self.vmap_width >= 0):
            raise FacejaxError(f"transducer.vmap_width: expected an integer >= 0, got "
                               f"{self.vmap_width!r}")
        if not (self.feature_noise_px >= 0 and math.isfinite(self.feature_noise_px)):
            raise FacejaxError(f"transducer.feature_noise_px: expected a finite number >= 0, "
                               f"got {self.feature_noise_px!r}")
        object.__setattr__(self, "translation_m", tuple(float(x) for x in self.translation_m))

    @staticmethod
    def from_config(t, **changes) -> GeneratorConfig:
        """From a :class:`facejax.config.TransducerConfig` section (``changes`` override)."""
        g = GeneratorConfig(samples=t.samples, sampler=t.sampler,
                            pose_range_deg=t.pose_range_deg,
                            feature_noise_px=t.feature_noise_px, seed=t.seed,
                            vmap_width=t.vmap_width)
        return dataclasses.replace(g, **changes)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["translation_m"] = list(self.translation_m)
        return d

    @property
    def nequilibria(self) -> int:
        return -(-self.samples // self.views)

    @property
    def nchunk(self) -> int:
        return -(-self.nequilibria // self.chunk_size)

    def chunk_rows(self, i: int) -> tuple[int, int]:
        """(equilibria, rows) of chunk ``i``."""
        neq = min(self.chunk_size, self.nequilibria - i * self.chunk_size)
        return neq, min(neq * self.views, self.samples - i * self.chunk_size * self.views)


@dataclasses.dataclass
class Dataset:
    """The arrays of :data:`ARRAYS` and the metadata dict (see the module docstring)."""

    u: np.ndarray
    pose: np.ndarray
    uv: np.ndarray
    uv_clean: np.ndarray
    update_m: np.ndarray
    group: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.u.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ARRAYS}

    def valid(self) -> np.ndarray:
        """(N,) bool: samples with finite features."""
        return np.all(np.isfinite(self.uv_clean), axis=(1, 2))

    def subset(self, index) -> Dataset:
        return Dataset(**{k: v[index] for k, v in self.arrays().items()}, meta=dict(self.meta))


def observer_identity(obs) -> dict:
    """What the features depend on besides the samples: model hash, camera, feature vertices,
    basis rank and a hash of the basis."""
    h = hashlib.sha256()
    for a in (obs.basis.origin, obs.basis.basis):
        h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
    return {"model": model_key(obs.model), "basis": h.hexdigest()[:16],
            "rank": int(obs.basis.rank), "camera": camera_to_json(obs.camera),
            "vertices": [int(v) for v in np.asarray(obs.vertices)],
            "dtype": str(np.asarray(obs.basis.origin).dtype)}


def sample_chunk(gen: GeneratorConfig, i: int, npoint: int):
    """``(u, pose, noise, group)`` of chunk ``i``: the equilibria's controls (m, NFIT), and per
    row the pose (rows, 6), the noise (rows, npoint, 2) px and the equilibrium index (rows,)."""
    neq, rows = gen.chunk_rows(i)
    u = sample_controls(np.random.default_rng([gen.seed, 0, i]), neq, gen.sampler)
    pose = sample_poses(np.random.default_rng([gen.seed, 1, i]), rows, gen.pose_range_deg,
                        gen.translation_m)
    noise = np.random.default_rng([gen.seed, 2, i]).normal(0.0, 1.0, (rows, npoint, 2))
    group = (i * gen.chunk_size + np.arange(rows) // gen.views).astype(np.int32)
    return u, pose, gen.feature_noise_px * noise, group


# Equilibria vmapped together on an accelerator, where the lanes run in parallel.
ACCELERATOR_VMAP_WIDTH = 64


def auto_vmap_width() -> int:
    """1 on CPU, :data:`ACCELERATOR_VMAP_WIDTH` on a GPU or TPU.

    A vmapped batch of BFGS loops runs until its slowest lane stops, and on 2 CPU cores the
    lanes gain little from being batched: the default training (configs/transducer.toml) was
    still generating after 10.5 minutes vmapped in pairs, against ~5-7 minutes one after the
    other (``lax.map``). On an accelerator the lanes are what fills the device."""
    return 1 if jax.default_backend() == "cpu" else ACCELERATOR_VMAP_WIDTH


def _solve_chunk(obs, kinv, gen: GeneratorConfig, u: np.ndarray, tick):
    """(points (m, n, 3), update sizes (m,)) of the chunk's equilibria, in padded batches of
    ``batch_size`` (at least the vmap width) equilibria."""
    dtype = np.asarray(obs.basis.origin).dtype
    solver = BFGSSolver(iterations=gen.iterations, tol=gen.tol)
    width = gen.vmap_width or auto_vmap_width()
    B = max(gen.batch_size, width)
    pts, size = [], []
    for k in range(0, len(u), B):
        ub = u[k:k + B]
        m = len(ub)
        if m < B:  # pad to the one compiled batch shape
            ub = np.concatenate([ub, np.repeat(ub[-1:], B - m, 0)])
        p, s, _ = points_batch(obs, kinv, jnp.asarray(ub, dtype), solver, width)
        pts.append(np.asarray(p)[:m])
        size.append(np.asarray(s)[:m])
        if tick is not None:
            tick(m)
    return np.concatenate(pts), np.concatenate(size)


def _project(obs, pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    dtype = np.asarray(obs.basis.origin).dtype
    return np.asarray(project_batch(obs, jnp.asarray(pose, dtype), jnp.asarray(points, dtype)))


def _chunk_path(folder: Path, i: int) -> Path:
    return folder / f"chunk_{i:05d}.npz"


def _read_chunk(path: Path, m: int) -> dict | None:
    try:
        with np.load(path) as z:
            d = {k: z[k] for k in ARRAYS}
    except (OSError, KeyError, ValueError, EOFError):
        return None
    return d if all(len(v) == m for v in d.values()) else None


def _write_npz(path: Path, arrays: dict) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def generate_dataset(obs, gen: GeneratorConfig, chunk_dir: str | Path | None = None,
                     progress=None, on_chunk=None, description: str = "generating") -> Dataset:
    """Sample ``gen.samples`` controls and poses and compute their features through ``obs``.

    chunk_dir: where chunk files go (kept between runs: an interrupted generation resumes;
    default a temporary folder, removed). progress: a rich ``Progress`` (or anything with
    ``add_task``/``advance``). on_chunk(i): called after chunk ``i`` is on disk.
    """
    t0 = time.perf_counter()
    ident = observer_identity(obs)
    npoint = len(ident["vertices"])
    own = chunk_dir is None
    folder = Path(tempfile.mkdtemp(prefix="facejax-dataset-")) if own else Path(chunk_dir)
    stamp = {"format": DATASET_FORMAT, "version": DATASET_VERSION,
             "generator": gen.as_dict(), "observer": ident}
    try:
        marker = folder / "generator.json"
        if folder.is_dir():
            try:
                same = json.loads(marker.read_text()) == stamp
            except (OSError, ValueError):
                same = False
            if not same:
                shutil.rmtree(folder)
        folder.mkdir(parents=True, exist_ok=True)
        if not marker.exists():
            write_json(marker, stamp)
        rows = [gen.chunk_rows(i)[1] for i in range(gen.nchunk)]
        done = {i: c for i in range(gen.nchunk)
                if (c := _read_chunk(_chunk_path(folder, i), rows[i])) is not None}
        resumed = sum(len(c["u"]) for c in done.values())
        task = None
        if progress is not None:
            task = progress.add_task(f"{description}: {gen.nequilibria} equilibria x "
                                     f"{gen.views} views", total=gen.nequilibria)
            progress.advance(task, sum(gen.chunk_rows(i)[0] for i in done))
        kinv = neutral_stiffness_inv(obs) if len(done) < gen.nchunk else None
        for i in range(gen.nchunk):
            if i in done:
                continue
            u, pose, noise, group = sample_chunk(gen, i, npoint)
            tick = (lambda m: progress.advance(task, m)) if task is not None else None
            pts, size = _solve_chunk(obs, kinv, gen, u, tick)
            local = group - i * gen.chunk_size
            uv = _project(obs, pose, pts[local])
            c = {"u": u[local].astype(np.float32), "pose": pose.astype(np.float32),
                 "uv": (uv + noise).astype(np.float32), "uv_clean": uv.astype(np.float32),
                 "update_m": size[local].astype(np.float32), "group": group}
            _write_npz(_chunk_path(folder, i), c)
            done[i] = c
            if on_chunk is not None:
                on_chunk(i)
        arrays = {k: np.concatenate([done[i][k] for i in range(gen.nchunk)]) for k in ARRAYS}
    finally:
        if own:
            shutil.rmtree(folder, ignore_errors=True)
    ds = Dataset(**arrays)
    finite = ds.valid()

    ds.meta = {**stamp, "seed": gen.seed, "control_names": list(control_names()),
               "counts": {"samples": len(ds), "equilibria": gen.nequilibria,
                          "views": gen.views, "points": npoint,
                          "nonfinite": int(np.sum(~finite)),
                          "unconverged": int(np.sum(~(ds.update_m <= UNCONVERGED_M))),
                          "resumed_samples": int(resumed), "chunks": gen.nchunk},
               "seconds": round(time.perf_counter() - t0, 3)}
    return ds


def meta_path(path: str | Path) -> Path:
    return Path(path).with_suffix(".json")


def save_dataset(path: str | Path, ds: Dataset) -> None:
    """Write ``ds`` to ``path`` (.npz) and its metadata to ``path`` with ``.json``, atomically."""
    path = Path(path)
    if path.suffix != ".npz":
        raise FacejaxError(f"dataset {path}: expected a .npz file name")
    _write_npz(path, ds.arrays())
    write_json(meta_path(path), ds.meta)


def load_dataset(path: str | Path) -> Dataset:
    """Read a dataset written by :func:`save_dataset` (one-line errors for a missing or damaged
    file)."""
    path = Path(path)
    if not path.is_file():
        raise FacejaxError(f"dataset {path}: no such file")
    try:
        with np.load(path) as z:
            missing = [k for k in ARRAYS if k not in z.files]
            if missing:
                raise FacejaxError(f"dataset {path}: not a transducer dataset (missing "
                                   f"{', '.join(missing)})")
            arrays = {k: z[k] for k in ARRAYS}
    except (OSError, ValueError, EOFError) as err:
        raise FacejaxError(f"dataset {path}: cannot read ({err})") from None
    try:
        meta = json.loads(meta_path(path).read_text())
    except OSError:
        raise FacejaxError(f"dataset {path}: its metadata {meta_path(path).name} is "
                           "missing") from None
    except ValueError as err:
        raise FacejaxError(f"dataset {meta_path(path)}: invalid JSON ({err})") from None
    n = len(arrays["u"])
    if any(len(v) != n for v in arrays.values()) or arrays["uv"].ndim != 3:
        raise FacejaxError(f"dataset {path}: arrays of inconsistent shapes")
    return Dataset(**arrays, meta=meta)
