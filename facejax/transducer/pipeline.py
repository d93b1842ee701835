"""Config-driven transducer work: the observer of a config, dataset generation and training
into a results folder (what ``facejax transducer`` and the ``train`` run kind call).

A training folder (also a transducer folder, :func:`facejax.transducer.load_transducer`)::

  transducer.eqx, transducer.json   the network and its description (+ training figures)
  dataset.npz, dataset.json         the generated training data (unless transducer.dataset)
  history.csv                       epoch, train_loss, val_loss, lr
  training_curve.png                the losses and the learning rate per epoch
  summary.json                      counts, losses, validation RMSE per control, timings
  config.toml, config.json          the resolved config

Generation chunks live in ``<cache>/transducer-chunks/<key>/`` (see
:func:`facejax.face.reduced.cache_dir`; the key hashes the generator config and the observer) until
the dataset is complete, so an interrupted ``train`` or ``generate`` resumes there.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import shutil
import time
from pathlib import Path

import numpy as np

from facejax.atomic import write_json, write_text
from facejax.config import config_to_dict, dump_toml
from facejax.errors import FacejaxError
from facejax.face.build import build_from_config, reduced_basis
from facejax.face.reduced import cache_dir, snapshot_count
from facejax.fit.observe import FIT_CONTROLS, fit_bounds, make_observer
from facejax.render.camera import camera_from_config
from facejax.transducer.data import (
    GeneratorConfig,
    generate_dataset,
    load_dataset,
    observer_identity,
    save_dataset,
)
from facejax.transducer.model import predict, save_transducer
from facejax.transducer.train import TrainSettings, plot_history, train_transducer
from facejax.vision.points import default_landmark_vertices

SKIN_POINTS = 80  # skin points beyond the 68 landmarks (default_landmark_vertices)


def build_observer(cfg, progress=None, description: str = "transducer"):
    """``(built, observer)`` of ``cfg``: the face/tissue/muscles sections' model, its reduced
    basis (cached on disk; building it the first time takes minutes on level 0), the camera of
    the camera section, and the 68 iBUG + 98 skin feature points (80 spread, 18 on muscles)."""
    task = progress.add_task(f"{description}: building the face", total=1) \
        if progress is not None else None
    b = build_from_config(cfg)
    if task is not None:
        progress.advance(task)
        task = progress.add_task(f"{description}: reduced basis (cached after the first run)",
                                 total=snapshot_count(b.model))
    rb = reduced_basis(b, (lambda: progress.advance(task)) if task is not None else None)
    if task is not None:
        progress.update(task, completed=snapshot_count(b.model))
    verts = default_landmark_vertices(b.face, SKIN_POINTS)
    return b, make_observer(b.model, rb, camera_from_config(cfg.camera), verts, b.face.nvert)


def chunk_folder(gen, obs) -> Path:
    """Where the chunks of ``gen`` through ``obs`` are kept until the dataset is complete."""
    stamp = json.dumps({"generator": gen.as_dict(), "observer": observer_identity(obs)},
                       sort_keys=True)
    return cache_dir() / "transducer-chunks" / hashlib.sha256(stamp.encode()).hexdigest()[:20]


def generate(obs, gen, progress=None, description: str = "generating"):
    """:func:`facejax.transducer.generate_dataset` with the resumable cache chunk folder
    (removed once the dataset is complete)."""
    folder = chunk_folder(gen, obs)
    ds = generate_dataset(obs, gen, folder, progress=progress, description=description)
    shutil.rmtree(folder, ignore_errors=True)
    return ds


def generator_of(cfg, **changes):
    return GeneratorConfig.from_config(cfg.transducer, **changes)


def dataset_for(cfg, obs, progress=None, source: str = "config"):
    """``(dataset, generated)``: ``transducer.dataset`` when set (checked against the
    observer), else a new one from the ``[transducer]`` generator keys."""
    path = cfg.transducer.dataset
    if path is None:
        return generate(obs, generator_of(cfg), progress), True
    ds = load_dataset(path)
    ident, theirs = observer_identity(obs), ds.meta.get("observer", {})
    for key, what in (("vertices", "feature points"), ("model", "face model"),
                      ("camera", "camera")):
        if theirs.get(key) != ident[key]:
            raise FacejaxError(f"{source}: transducer.dataset {path}: generated with another "
                               f"{what} than this config's (regenerate it or match the face "
                               "and camera sections)")
    return ds, False


def _history_csv(res) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    h = res.history
    w.writerow(["epoch", "train_loss", "val_loss", "lr"])
    for row in zip(h["epoch"], h["train_loss"], h["val_loss"], h["lr"], strict=True):
        w.writerow([row[0], *(f"{v:.6g}" for v in row[1:])])
    return buf.getvalue()


def validation_errors(tr, obs, ds, index) -> dict:
    """RMSE per control (control units) and overall (muscles; all controls / range) on rows
    ``index`` of ``ds``, for the noisy and the clean features."""
    lo, hi = fit_bounds()
    sub = ds.subset(index)
    out = {}
    for name, uv in (("noisy", sub.uv), ("clean", sub.uv_clean)):
        u = predict(tr, obs, uv, sub.pose)
        err = u - sub.u
        per = np.sqrt(np.mean(err**2, 0))
        out[name] = {"rmse_muscles": float(np.sqrt(np.mean(err[:, :35] ** 2))),
                     "rmse_scaled": float(np.sqrt(np.mean((err / (hi - lo)) ** 2))),
                     "rmse_per_control": {n: float(v) for n, v in
                                          zip(FIT_CONTROLS, per, strict=True)}}
    return out


def train_into(out: Path, cfg, progress=None, source: str = "config") -> dict:
    """Generate (or read) the data, train, and write a training folder into the existing
    folder ``out`` (see the module docstring). Returns the metrics."""
    timings = {}
    t = time.perf_counter()
    settings = TrainSettings.from_config(cfg.transducer)
    b, obs = build_observer(cfg, progress)
    timings["build_s"] = time.perf_counter() - t
    t = time.perf_counter()
    ds, generated = dataset_for(cfg, obs, progress, source)
    timings["dataset_s"] = time.perf_counter() - t
    if generated:
        save_dataset(out / "dataset.npz", ds)
    t = time.perf_counter()
    tr, res = train_transducer(obs, ds, settings, progress)
    timings["train_s"] = time.perf_counter() - t
    valid = ds.subset(ds.valid())
    t = time.perf_counter()
    errors = validation_errors(tr, obs, valid, res.val_index)
    counts = dict(ds.meta.get("counts", {}))
    figures = {
        "samples": len(ds), "valid_samples": len(valid), "train_rows": len(res.train_index),
        "validation_rows": len(res.val_index), "epochs_run": res.steps,
        "best_epoch": res.best_epoch, "stopped_early": res.stopped_early,
        "initial_val_loss": res.initial_val_loss, "best_val_loss": res.best_val_loss,
        "final_train_loss": res.history["train_loss"][-1],
        "val_rmse_muscles": errors["noisy"]["rmse_muscles"],
        "val_rmse_scaled": errors["noisy"]["rmse_scaled"],
        "val_rmse_muscles_clean": errors["clean"]["rmse_muscles"],
        "dataset_unconverged": counts.get("unconverged"),
        "dataset_nonfinite": counts.get("nonfinite"),
    }
    save_transducer(out, tr, {"training": {**figures, "settings": settings.as_dict(),
                                           "generator": ds.meta.get("generator"),
                                           "dataset": "dataset.npz" if generated
                                           else str(cfg.transducer.dataset)}})
    write_text(out / "history.csv", _history_csv(res))
    if cfg.output.plots:
        plot_history(out / "training_curve.png", res,
                     f"transducer: {len(res.train_index)} train / {len(res.val_index)} "
                     f"validation rows, {settings.hidden} {settings.activation}",
                     cfg.output.dpi)
    timings["evaluate_s"] = time.perf_counter() - t
    write_json(out / "summary.json", {
        **figures, "validation_errors": errors, "dataset": ds.meta.get("counts"),
        "dataset_seconds": ds.meta.get("seconds"), "face": cfg.face.spec(),
        "timings_s": {k: round(v, 3) for k, v in timings.items()}})
    write_text(out / "config.toml", dump_toml(cfg))
    write_json(out / "config.json", config_to_dict(cfg))
    return {**figures, "timings_s": timings}
