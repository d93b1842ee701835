"""Config-driven experiments: what ``facejax run CONFIG --out DIR`` runs and writes.

A config (:mod:`facejax.config`) names its kind in ``experiment.command``; :data:`KINDS` maps
each name to a function ``kind(cfg, out_dir, progress) -> metrics`` that writes its files
(plots, videos, tables) into ``out_dir`` (an existing, empty temporary folder) and returns a
JSON-able dict of deterministic figures: the same config and seed give the same metrics on
CPU. Wall times go under the metrics' ``"timings_s"`` key, which the runner moves into
``timings.json``. ``progress`` is a rich ``Progress`` (or :class:`NullProgress`): kinds add
their own tasks to it.

A results folder (written as :mod:`facejax.app.outputs` describes: whole or not at all)::

  config.toml        the resolved config (facejax.config.dump_toml): `facejax run` reruns it
  config.json        the same as JSON (facejax.config.config_to_dict; load_config reads it)
  environment.json   package versions, python, platform, jax backend and devices, git commit
  metrics.json       the kind's metrics; ``config_keys_not_read`` lists keys the config set
                     away from their default that the kind never read (they had no effect)
  timings.json       wall times, s (not reproducible, so kept out of metrics.json)
  ...                the kind's files (see each kind's docstring)

A config with a ``[sweep]`` table runs one point folder per point (``000_fps-15_level-0``:
index and values, filesystem-safe) with the files above except ``environment.json`` (written
once at the top), and writes ``summary.csv`` (one row per finished point: the folder, the
swept values, the flattened metrics) and ``points.json``. Each point is built under a hidden
temporary name and renamed into place with its ``metrics.json``; the whole sweep is built in
``.NAME.sweep-part`` beside ``--out`` and renamed onto it at the end. A run that is killed and
started again with the same config resumes there: finished points are skipped, half-built ones
are removed and rebuilt.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import io
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import cv2
import jax
import numpy as np

from facejax.app.commands.fit import fit_into, track_video
from facejax.app.commands.neck import fit_into as neck_fit_into
from facejax.app.commands.neck import simulate_into as neck_simulate_into
from facejax.app.commands.simulate import clip_summary, write_clip_media, write_clip_tables
from facejax.app.commands.synth import write_clip_folder
from facejax.app.commands.track import TrackOptions, check_inputs, track_into
from facejax.app.outputs import check_out, results_folder, versions
from facejax.app.progress import NullProgress, rollout_integrator
from facejax.atomic import atomic_folder, write_json, write_text
from facejax.config import (
    Config,
    apply_overrides,
    config_to_dict,
    dump_toml,
    recording_reads,
    unread_keys,
)
from facejax.config.choices import CLIP_PX, COMMANDS, IMAGE_PX, MAX_FRAMES
from facejax.errors import FacejaxError
from facejax.face.build import MuscleParams, build_from_config
from facejax.face.expressions import expression_timeline, load_timeline
from facejax.face.integrate import EquilibriumSolver
from facejax.face.simulation import (
    divergence_error,
    integrator_from_config,
    neutral_state,
    rollout_timeline,
)
from facejax.fit.frame import FitSettings
from facejax.neck.inverse import quat_to_matrix
from facejax.plotting import pyplot
from facejax.synth import MAX_NOISE, head_motion
from facejax.tissue.lattice import TissueParams
from facejax.transducer.compare import compare_into
from facejax.transducer.model import load_transducer
from facejax.transducer.pipeline import train_into
from facejax.vision.metrics import tracking_error
from facejax.vision.track import TrackerSettings

Kind = Callable[[Config, Path, Any], dict]

SWEEP_SUFFIX = ".sweep-part"
# Keys the runner itself reads (the kinds do not).
RUNNER_KEYS = ("experiment.command", "experiment.description", "output.dir", "output.force")


# ----------------------------------------------------------------------------- environment


def git_commit(path: str | os.PathLike | None = None) -> dict | None:
    """``{"commit", "dirty"}`` of the git checkout holding ``path`` (default: this package),
    or None when it is not in one (an installed wheel) or git is missing."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"],
                                capture_output=True, text=True, timeout=10)
        if commit.returncode != 0:
            return None
        status = subprocess.run(["git", "-C", str(where), "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True,
                                timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}


def environment() -> dict:
    """What ran: package versions, python, platform, jax backend and devices, git commit."""
    env = {"versions": versions(), "python": sys.version.split()[0],
           "platform": platform.platform(), "machine": platform.machine(),
           "jax_backend": jax.default_backend(),
           "devices": [f"{d.platform}:{d.id} {d.device_kind}" for d in jax.devices()],
           "device_count": jax.device_count(), "process_count": jax.process_count(),
           "x64": bool(jax.config.jax_enable_x64),
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "git": git_commit(),
           "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
    for name in ("optax", "optimistix", "lineax", "scipy", "matplotlib", "mujoco"):
        env["versions"].setdefault(name, _package_version(name))
    env["versions"]["opencv"] = cv2.__version__
    return env


def _package_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


# ----------------------------------------------------------------------------- running


def kind_of(cfg: Config, source: str = "config") -> Kind:
    """The registered function of ``cfg.experiment.command`` (a one-line error otherwise)."""
    name = cfg.experiment.command
    if name is None:
        raise FacejaxError(f"{source}: experiment.command: expected what to run ("
                           f"{', '.join(sorted(KINDS))}), got none")
    return KINDS[name]


def _jsonable(obj):
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _write_config(folder: Path, cfg: Config) -> None:
    write_text(folder / "config.toml", dump_toml(cfg))
    write_json(folder / "config.json", config_to_dict(cfg))


def run_one(cfg: Config, folder: Path, progress=None, source: str = "config") -> dict:
    """Run the kind of ``cfg`` (no sweep) into the existing, empty ``folder``: the kind's files,
    then config.toml/.json, metrics.json, timings.json. Returns the metrics."""
    kind = kind_of(cfg, source)
    t0 = time.perf_counter()
    with recording_reads() as reads:
        metrics = dict(kind(cfg, folder, progress or NullProgress()) or {})
    unread = unread_keys(cfg, reads, RUNNER_KEYS)
    if unread:  # set, but the kind never looked at them: say so rather than ignore silently
        metrics["config_keys_not_read"] = unread
    timings = dict(metrics.pop("timings_s", {}) or {})
    timings["total_s"] = time.perf_counter() - t0
    _write_config(folder, cfg)  # after the kind, whose own config files it replaces
    write_json(folder / "timings.json", _jsonable({k: round(float(v), 4)
                                                   for k, v in timings.items()}))
    metrics = _jsonable(metrics)
    write_json(folder / "metrics.json", metrics)
    return metrics


def run(cfg: Config, out: str | os.PathLike, force: bool = False, progress=None,
        source: str = "config") -> dict:
    """Run ``cfg`` into the results folder ``out`` (a sweep when ``cfg.sweep`` has axes).

    Returns the metrics (a sweep: ``{"points": n, "summary": [rows]}``). An existing ``out`` is
    replaced only when empty or an earlier facejax results folder, unless ``force``.
    """
    out = Path(out)
    if cfg.sweep.axes:
        return run_sweep(cfg, out, force, progress, source)
    kind_of(cfg, source)
    with results_folder(out, "run", force) as tmp:
        write_json(tmp / "environment.json", environment())
        return run_one(cfg, tmp, progress, source)


# ----------------------------------------------------------------------------- sweeps


def _value_text(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, tuple | list):
        return "_".join(_value_text(x) for x in v) or "empty"
    if isinstance(v, str) and ("/" in v or os.sep in v):
        v = Path(v).stem or v
    return str(v)


def _safe(text: str, limit: int = 40) -> str:
    s = re.sub(r"[^A-Za-z0-9.+-]+", "_", text).strip("._") or "x"
    return s[:limit]


def point_names(cfg: Config) -> list[str]:
    """The folder name of every sweep point: zero-padded index, then ``key-value`` per axis
    (the key's last part unless two axes share it), filesystem-safe."""
    keys = [k for k, _ in cfg.sweep.axes]
    last = [k.rsplit(".", 1)[1] for k in keys]
    short = {k: (s if last.count(s) == 1 else k.replace(".", "-")) for k, s in
             zip(keys, last, strict=True)}
    points = cfg.sweep.points()
    width = max(3, len(str(len(points) - 1)))
    return [f"{i:0{width}d}_" + "_".join(f"{_safe(short[k])}-{_safe(_value_text(v))}"
                                         for k, v in p.items())
            for i, p in enumerate(points)]


def sweep_configs(cfg: Config, source: str = "config") -> list[Config]:
    """The config of every point: the base without its sweep, with the point's values set
    (each validated as a whole; errors name the point)."""
    base = dataclasses.replace(cfg, sweep=type(cfg.sweep)())
    return [apply_overrides(base, point, f"{source} [sweep point {i}]")
            for i, point in enumerate(cfg.sweep.points())]


def _flat(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flat(v, key + "."))
        elif isinstance(v, list | tuple):
            out[key] = json.dumps(v)
        else:
            out[key] = v
    return out


def _summary_csv(rows: list[dict]) -> str:
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: "" if r.get(c) is None else r.get(c) for c in cols})
    return buf.getvalue()


def _finished(folder: Path) -> dict | None:
    try:
        return json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return None


def run_sweep(cfg: Config, out: Path, force: bool = False, progress=None,
              source: str = "config") -> dict:
    """Run every point of ``cfg.sweep`` (see the module docstring); resumes a killed run."""
    configs = sweep_configs(cfg, source)
    for c in configs:
        kind_of(c, source)
    names = point_names(cfg)
    points = cfg.sweep.points()
    out = Path(out)
    check_out(out, "run", force)
    work = out.parent / f".{out.name}{SWEEP_SUFFIX}"
    resumed = False
    if work.is_dir():
        try:
            resumed = json.loads((work / "config.json").read_text()) == _jsonable(
                config_to_dict(cfg))
        except (OSError, ValueError):
            resumed = False
        if not resumed:
            shutil.rmtree(work)
    if not resumed:
        work.mkdir(parents=True)
        write_json(work / "environment.json", environment())
        _write_config(work, cfg)  # marks the folder: a restart compares against it
    for stale in work.glob(".*.part*"):  # half-built points of a killed run
        shutil.rmtree(stale, ignore_errors=True) if stale.is_dir() else stale.unlink()
    rows, skipped = [], 0
    progress = progress or NullProgress()
    task = progress.add_task(f"sweep: {len(points)} points", total=len(points))
    for name, point, pcfg in zip(names, points, configs, strict=True):
        folder = work / name
        metrics = _finished(folder) if folder.is_dir() else None
        if metrics is None:
            if folder.exists():
                shutil.rmtree(folder)
            progress.update(task, description=f"sweep: {name}")
            try:
                with atomic_folder(folder) as tmp:
                    metrics = run_one(pcfg, tmp, progress, f"{source} [{name}]")
            except FacejaxError as err:
                raise FacejaxError(f"sweep point {name}: {err}") from None
        else:
            skipped += 1
        rows.append({"point": name, **{k: (json.dumps(list(v)) if isinstance(v, tuple) else v)
                                       for k, v in point.items()}, **_flat(metrics)})
        write_text(work / "summary.csv", _summary_csv(rows))
        progress.advance(task)
    write_json(work / "points.json", {"mode": cfg.sweep.mode, "points": [
        {"name": n, "values": _jsonable(p)} for n, p in zip(names, points, strict=True)],
        "skipped_finished": skipped})
    progress.update(task, description=f"sweep: {len(points)} points")
    with results_folder(out, "run", force) as tmp:
        os.rmdir(tmp)
        os.replace(work, tmp)
    return {"points": len(points), "skipped": skipped, "summary": rows}


# ----------------------------------------------------------------------------- kinds


def _path(key: str, value: str | None, what: str, kind: str) -> Path:
    if value is None:
        raise FacejaxError(f"{key}: expected {what} for the {kind} kind, got none")
    p = Path(value)
    if not p.exists():
        raise FacejaxError(f"{key}: {value}: no such file (relative paths are read from the "
                           "working directory)")
    return p


def _timeline(cfg: Config, kind: str):
    e = cfg.experiment
    if e.expression is not None:
        return expression_timeline(e.expression, 1.0, cfg.video.duration)
    if e.timeline is None:
        raise FacejaxError(f"experiment.expression: expected an expression or "
                           f"experiment.timeline for the {kind} kind, got none")
    return load_timeline(_path("experiment.timeline", e.timeline, "a timeline file", kind))


def _built_rollout(cfg: Config, tl, progress, kind: str):
    """``(built face, clip, timings)``: the config's face, and its rollout of ``tl``."""
    nframe = round(cfg.video.duration * cfg.video.fps)
    if nframe > MAX_FRAMES:
        raise FacejaxError(f"video.duration: {cfg.video.duration:g} s at video.fps "
                           f"{cfg.video.fps:g} is {nframe} frames; at most {MAX_FRAMES} are "
                           f"simulated for the {kind} kind")
    task = progress.add_task(f"{kind}: building face, lattice, muscles", total=1)
    b = build_from_config(cfg)
    timings = {"build_s": sum(b.times.values())}
    progress.advance(task)
    t = time.perf_counter()
    clip = _rollout(b, tl, cfg, progress, kind)
    timings["rollout_s"] = time.perf_counter() - t
    return b, clip, timings


def _rollout(b, tl, cfg: Config, progress, kind: str):
    """The rollout of ``tl`` with ``[integrator]``: its stepper, and its equilibrium options
    for the neutral start."""
    fps, duration = cfg.video.fps, cfg.video.duration
    nframe = int(round(duration * fps))
    integrator = rollout_integrator(
        progress, b.model, cfg.integrator.kind,
        lambda tick: integrator_from_config(cfg.integrator, b.model, fps, on_progress=tick),
        f"{kind}: ")
    task = progress.add_task(f"{kind}: rollout ({cfg.integrator.kind}), {nframe} frames",
                             total=nframe)
    try:
        start = neutral_state(b.model, EquilibriumSolver.from_config(cfg.integrator))
        return rollout_timeline(b.model, tl, fps, duration, integrator,
                                start=start, on_chunk=lambda n: progress.advance(task, n))
    except (RuntimeError, ValueError) as err:
        raise divergence_error(err) from None


def _clip_metrics(b, clip, fps: float) -> dict:
    s = clip_summary(b, clip, fps, "", {})
    fig = s.pop("model")
    for k in ("realtime_factor", "timings_s", "integrator"):
        s.pop(k, None)
    s["model"] = {k: fig[k] for k in ("face", "level", "surface_vertices", "nodes", "springs",
                                      "elements", "total_mass_kg") if k in fig}
    return s


def _plot_clip(path: Path, clip, model, title: str, dpi: int) -> None:
    """Skin displacement (max, mean) and the muscle activations over time."""
    plt = pyplot()

    d = np.linalg.norm(clip.skin - clip.skin[0], axis=2) * 1e3
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, layout="constrained")
    a.plot(clip.times, d.max(1), label="max")
    a.plot(clip.times, d.mean(1), label="mean")
    a.set_ylabel("skin displacement (mm)")
    a.legend()
    a.grid(alpha=0.3)
    a.set_title(title, fontsize=10)
    act = np.asarray(clip.activation)
    top = np.argsort(act.max(0))[::-1][:8]
    for j in top:
        if act[:, j].max() > 1e-3:
            b.plot(clip.times, act[:, j], label=model.muscles.names[j])
    b.set_xlabel("time (s)")
    b.set_ylabel("muscle activation")
    b.set_ylim(-0.02, 1.02)
    b.grid(alpha=0.3)
    if b.lines:
        b.legend(fontsize=7, ncol=2)
    fig.savefig(path, dpi=dpi, facecolor="white")
    plt.close(fig)


def _sheet_frames(tl, times, most: int = 8) -> list[int]:
    """Contact-sheet frames: the first, then each keyframed pose (mid-hold when a keyframe is
    held), else evenly spaced."""
    times = np.asarray(times)
    t = [0.0]
    vals, kt = np.asarray(tl.values), np.asarray(tl.times)
    for i in range(len(kt)):
        if not np.abs(vals[i]).max() > 0:
            continue
        if i + 1 < len(kt) and np.allclose(vals[i + 1], vals[i]):
            t.append(0.5 * (kt[i] + kt[i + 1]))
        elif i == 0 or not np.allclose(vals[i - 1], vals[i]):
            t.append(kt[i] if i + 1 < len(kt) else max(kt[i], times[-1]))
    idx = sorted({int(np.abs(times - x).argmin()) for x in t if x <= times[-1] + 1e-9})
    if len(idx) < 3 or len(idx) > most:
        idx = np.unique(np.linspace(0, len(times) - 1, min(most, len(times))).round()).tolist()
    return [int(i) for i in idx]


def kind_simulate(cfg: Config, out: Path, progress) -> dict:
    """Roll the face out under ``experiment.expression`` or ``experiment.timeline`` for
    ``video.duration`` s at ``video.fps`` (the timeline file's own fps and duration are not
    used) with ``[integrator]`` (kind, substeps, the implicit Newton/CG options, dtype; the
    neutral start solved with the ``equilibrium_*`` options), on the face, tissue and muscles
    of the config. Files (as ``facejax simulate``): activations.csv,
    muscle_activation.csv, landmarks3d.csv, summary.json; with ``output.video`` video.mp4
    (``camera.width`` pixels square, ``video.fourcc``, ``video.supersample``, the landmarks
    drawn with ``video.overlay_landmarks``); with ``output.contact_sheet`` contact_sheet.png;
    face_final.EXT for each of ``output.meshes``; with ``output.plots`` displacement.png."""
    tl = _timeline(cfg, "simulate")
    size = cfg.camera.width
    if (cfg.output.video or cfg.output.contact_sheet) and cfg.camera.height != size:
        raise FacejaxError(f"camera.height: expected camera.width ({size}) for the simulate "
                           f"kind (square frames), got {cfg.camera.height}")
    lo, hi = IMAGE_PX
    if (cfg.output.video or cfg.output.contact_sheet) and not lo <= size <= hi:
        raise FacejaxError(f"camera.width: expected {lo}-{hi} pixels for the simulate kind, got "
                           f"{size}")
    b, clip, timings = _built_rollout(cfg, tl, progress, "simulate")
    spec = b.spec
    fps = cfg.video.fps
    t = time.perf_counter()
    o, v = cfg.output, cfg.video
    if o.video or o.contact_sheet or o.meshes:
        task = progress.add_task("simulate: rendering", total=len(clip.times))
        pick = _sheet_frames(tl, clip.times)
        write_clip_media(out, b.face, clip, fps, size, lambda: progress.advance(task),
                         title=tl.source, sheet_frames=pick,
                         sheet_labels=[f"frame {i}  t = {clip.times[i]:.2f} s" for i in pick],
                         fourcc=v.fourcc, supersample=v.supersample,
                         landmarks=v.overlay_landmarks, video=o.video, sheet=o.contact_sheet,
                         meshes=o.meshes)
    write_clip_tables(out, b.model, b.face, clip)
    if cfg.output.plots:
        _plot_clip(out / "displacement.png", clip, b.model, f"simulate: {tl.source}",
                   cfg.output.dpi)
    timings["write_s"] = time.perf_counter() - t
    write_json(out / "summary.json", _jsonable(clip_summary(b, clip, fps, cfg.integrator.kind,
                                                            timings)))
    return {**_clip_metrics(b, clip, fps), "timeline": tl.source, "face_spec": spec,
            "timings_s": timings}


def kind_synth(cfg: Config, out: Path, progress) -> dict:
    """A synthetic clip with its ground truth, as ``facejax synth``: the timeline (or
    expression) of ``experiment``, ``camera.width`` x ``camera.height`` frames at
    ``video.fps`` for ``video.duration`` s, head motion ``video.head_motion`` of amplitude
    ``video.head_rotation_deg`` (random: translations up to ``video.head_translation_m``),
    image noise ``video.noise_sigma``, seed ``experiment.seed``, ``video.fourcc`` and
    ``video.supersample``, the rollout of ``[integrator]``. Files: video.mp4, camera.json,
    clip.json, face_neutral.ply, truth/, summary.json; with ``output.contact_sheet``
    contact_sheet.png."""

    tl = _timeline(cfg, "synth")
    v = cfg.video
    w, h = cfg.camera.width, cfg.camera.height
    lo, hi = CLIP_PX
    if not (lo <= w <= hi and lo <= h <= hi):
        raise FacejaxError(f"camera.width, camera.height: expected {lo}-{hi} pixels for the synth "
                           f"kind, got {w} x {h}")
    if v.noise_sigma > MAX_NOISE:
        raise FacejaxError(f"video.noise_sigma: expected at most {MAX_NOISE} for the synth "
                           f"kind, got {v.noise_sigma:g}")
    if v.head_rotation_deg > 60:
        raise FacejaxError(f"video.head_rotation_deg: expected 0-60 degrees for the synth kind, "
                           f"got {v.head_rotation_deg:g}")
    b, clip, timings = _built_rollout(cfg, tl, progress, "synth")
    spec = b.spec
    seed = cfg.experiment.seed
    poses = head_motion(v.head_motion, v.head_rotation_deg, clip.times, seed, v.duration)
    if v.head_motion == "random" and v.head_translation_m > 0 and v.head_rotation_deg > 0:
        poses[:, 3:] *= v.head_translation_m / (0.004 * v.head_rotation_deg / 15.0)
    task = progress.add_task("synth: rendering", total=len(clip.times))
    summary = write_clip_folder(out, b, clip, spec, v.fps, (w, h), poses, None,
                                  v.noise_sigma, seed, False,
                                  tick=lambda: progress.advance(task), fourcc=v.fourcc,
                                  supersample=v.supersample, sheet=cfg.output.contact_sheet,
                                  integrator=cfg.integrator.kind)
    timings.update(summary.pop("timings_s", {}))
    metrics = _clip_metrics(b, clip, v.fps)
    for k in ("size", "noise", "seed", "points", "head_motion", "truth_uv_range_px"):
        metrics[k] = summary.get(k)
    metrics["timeline"] = tl.source
    metrics["timings_s"] = timings
    return metrics


def kind_track(cfg: Config, out: Path, progress) -> dict:
    """Track ``experiment.input`` (a video) as ``facejax track``: ``tracking.init`` (auto: the
    camera.json beside the video, else the Haar box; camera; facemark with
    ``tracking.landmark_model``; file with ``tracking.landmarks_file``), the tracker settings
    of ``[tracking]`` (:meth:`facejax.config.TrackingConfig.tracker_settings`),
    ``tracking.extra_points`` skin points (without a clip.json), ``camera.file`` and
    ``camera.fov_deg`` (nominal camera), the face of ``face``. With a synthetic clip's
    truth/landmarks2d.csv beside the video, the metrics add the pixel error. Files:
    features.csv, head_pose.csv, features.json, overlay.mp4, confidence.png."""
    video = _path("experiment.input", cfg.experiment.input, "a video file", "track")
    t = cfg.tracking
    if t.window_size < 5 or t.window_size % 2 == 0 or t.window_size > 61:
        raise FacejaxError(f"tracking.window_size: expected an odd number of pixels in 5-61 "
                           f"for the track kind, got {t.window_size}")
    if t.extra_points > 400:
        raise FacejaxError(f"tracking.extra_points: expected 0-400 for the track kind, got "
                           f"{t.extra_points}")
    if t.init == "camera" and cfg.camera.file is None and not (video.parent /
                                                                "camera.json").is_file():
        raise FacejaxError("tracking.init: expected camera.file or a camera.json beside "
                           f"{video} with init = 'camera', got neither")
    if not 1.0 <= cfg.camera.fov_deg <= 170.0:
        raise FacejaxError(f"camera.fov_deg: expected 1-170 degrees for the track kind, got "
                           f"{cfg.camera.fov_deg:g}")
    f = cfg.face
    f = cfg.face
    opts = TrackOptions(
        video=str(video), camera=cfg.camera.file,
        landmark_model=t.landmark_model if t.init == "facemark" else None,
        landmarks=t.landmarks_file if t.init == "file" else None, fov=cfg.camera.fov_deg,
        level=f.level if f.mesh is None else None, mesh=f.mesh, landmarks_3d=f.landmarks,
        units=f.units, skin_points=t.extra_points, window=t.window_size,
        no_shape_prior=not t.shape_prior,
        init=t.init if t.init in ("detector", "haar") else "auto")
    meta = track_into(out, opts, check_inputs(opts), progress,
                      settings=TrackerSettings.from_config(t))
    metrics = {k: v for k, v in meta["summary"].items() if k != "track_fps"}
    metrics.update(frames=meta["frames"], points=meta["points"], init=meta["init"]["method"])
    truth = video.parent / "truth" / "landmarks2d.csv"
    if truth.is_file():
        metrics["error_px"] = _track_error(out / "features.csv", truth, meta["points"])
    return {**metrics, "timings_s": meta.get("timings_s", {})}


def _track_error(features: Path, truth: Path, npoint: int) -> dict:
    """Pixel error of tracked points (confidence > 0) against a synthetic clip's truth."""
    def table(path, cols):
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        nframe = max(int(r["frame"]) for r in rows) + 1
        a = np.full((nframe, npoint, len(cols)), np.nan)
        for r in rows:
            i = int(r["landmark"])
            if i < npoint:
                a[int(r["frame"]), i] = [float(r[c]) for c in cols]
        return a

    tr = table(features, ("u", "v", "confidence"))
    gt = table(truth, ("u", "v"))
    n = min(len(tr), len(gt))
    return tracking_error(tr[:n, :, :2], gt[:n], tr[:n, :, 2] > 0)


def _neck_metrics(summary: dict, keys) -> dict:
    return {k: summary[k] for k in keys if k in summary}


def kind_fit(cfg: Config, out: Path, progress) -> dict:
    """Fit as ``facejax fit``: ``experiment.input`` (a video, a ``facejax track`` folder or its
    features.csv); without an input, a clip is first synthesized from the experiment's timeline
    or expression (as the synth kind: clip/) and tracked (tracking/), so the fit's errors
    against the hidden truth are measured (tracked with ``[tracking]``'s settings). Reads
    ``[fit]`` (mode, method, transducer, solver, max_steps, sequence_steps, the tolerances and
    weights, pose, warm_start, batch_frames, level). Files: fit/ (activations.csv,
    activations_std.csv, aus.csv, head_pose.csv, summary.json, identifiability.json, plots,
    resynthesis.mp4)."""
    f = cfg.fit
    feats = None
    if cfg.experiment.input is not None:
        inp = _path("experiment.input", cfg.experiment.input,
                    "a video, features folder or features.csv", "fit")
    elif cfg.experiment.timeline is None and cfg.experiment.expression is None:
        raise FacejaxError("experiment.input: expected a video, features folder or features.csv "
                           "(or experiment.expression / experiment.timeline to synthesize a "
                           "clip) for the fit kind, got none")
    else:
        kind_synth(cfg, out / "clip", progress)
        feats = track_video(out / "clip" / "video.mp4", out / "tracking", progress,
                            TrackerSettings.from_config(cfg.tracking))
        feats.clip_folder = out / "clip"
        inp = out / "tracking"
    transducer = load_transducer(f.transducer) if f.method != "gradient" else None
    (out / "fit").mkdir(parents=True, exist_ok=True)
    # The clip's model options: the fit's model is the one that made a synthesized clip.
    s = fit_into(out / "fit", inp, progress, feats=feats, settings=FitSettings.from_config(f),
                 method=f.method, mode=f.mode, transducer=transducer,
                 face=None if f.level is None else {"level": f.level},
                 tissue=TissueParams.from_config(cfg.tissue),
                 muscles=MuscleParams.from_config(cfg.muscles))
    keep = ("frames", "mode", "solver", "mean_residual_px", "seconds_per_frame",
            "frames_not_converged", "errors_vs_truth", "unidentifiable", "reduced_rank")
    metrics = {k: s[k] for k in keep}
    for k in ("sequence", "frame_mode"):
        if k in s:
            metrics[k] = {kk: v for kk, v in s[k].items() if kk != "residual_px"}
    return {**metrics, "timings_s": s["timings_s"]}


def kind_neck_simulate(cfg: Config, out: Path, progress) -> dict:
    """Simulate the neck of ``[neck]`` as ``facejax neck simulate``. Files: bodies.csv,
    activations.csv, summary.json; with ``output.video`` neck.mp4; with ``output.plots``
    skull.png (skull rotation and mean activation over time)."""

    neck = cfg.neck.as_dict()
    task = progress.add_task("neck simulate", total=3 + cfg.output.video)
    t = time.perf_counter()
    summary = neck_simulate_into(out, neck, video=cfg.output.video,
                            stage=lambda what: progress.advance(task))
    progress.update(task, completed=3 + cfg.output.video)
    elapsed = time.perf_counter() - t
    if cfg.output.plots:
        _plot_neck(out, cfg.output.dpi)
    return {**_neck_metrics(summary, (
        "steps", "dt", "duration", "nmuscle", "skull_final_position_m", "skull_displacement_m",
        "skull_max_rotation_deg", "joint_angle_max_rad", "mean_activation",
        "target_pose_error_deg", "target_residual_torque_max_Nm")),
        "timings_s": {"neck_simulate_s": elapsed}}


def _plot_neck(out: Path, dpi: int) -> None:
    plt = pyplot()


    with open(out / "bodies.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["body"] == "skull"]
    t = np.array([float(r["time"]) for r in rows])
    q = np.array([[float(r[k]) for k in ("qw", "qx", "qy", "qz")] for r in rows])
    rot = quat_to_matrix(q)
    rel = np.einsum("ji,tjk->tik", rot[0], rot)
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    with open(out / "activations.csv", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        act = np.array([[float(x) for x in r] for r in reader])
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True, layout="constrained")
    a.plot(t, ang)
    a.set_ylabel("skull rotation from t = 0 (deg)")
    a.grid(alpha=0.3)
    a.set_title("neck: skull motion and muscle activation", fontsize=10)
    ti = header.index("time") if "time" in header else 0
    acts = np.delete(act, ti, axis=1)
    b.plot(act[:, ti], acts.mean(1), label="mean")
    b.plot(act[:, ti], acts.max(1), label="max")
    b.set_xlabel("time (s)")
    b.set_ylabel("activation")
    b.grid(alpha=0.3)
    b.legend()
    fig.savefig(out / "skull.png", dpi=dpi, facecolor="white")
    plt.close(fig)


def kind_neck_fit(cfg: Config, out: Path, progress) -> dict:
    """Fit the 72 neck activations to the head poses of ``experiment.input`` (facejax track's
    head_pose.csv, or time + skull orientation columns) as ``facejax neck fit`` (poses relative
    to the first frame). Files: activations/excitations/forces CSV and .sto, residuals.csv,
    summary.json."""

    poses = _path("experiment.input", cfg.experiment.input, "a head-pose CSV", "neck_fit")
    task = progress.add_task("neck fit: static optimisation", total=2)

    def stage(what: str) -> None:
        progress.advance(task)
        progress.update(task, description=f"neck fit: {what}")

    t = time.perf_counter()
    summary = neck_fit_into(out, cfg.neck.as_dict(), poses, stage=stage, source=poses)
    progress.update(task, completed=2)
    return {**_neck_metrics(summary, (
        "frames", "dynamic", "static_pose_error_deg_max", "static_residual_torque_max_Nm",
        "sim_pose_rmse_deg", "sim_pose_error_deg_max", "unreachable_frames",
        "mean_activation", "missing_pose_frames")),
        "timings_s": {"neck_fit_s": time.perf_counter() - t}}


def kind_train(cfg: Config, out: Path, progress) -> dict:
    """Train a transducer as ``facejax transducer train`` (the [transducer] section; face,
    tissue, muscles, camera). Files: the transducer folder's (transducer.eqx/.json,
    dataset.npz/.json, history.csv, training_curve.png, summary.json)."""
    return train_into(out, cfg, progress)


def kind_compare(cfg: Config, out: Path, progress) -> dict:
    """Transducer vs gradient vs hybrid fitting on in- and out-of-distribution clips
    (facejax.transducer.compare). Files: comparison.csv, comparison.md, comparison.png,
    the trained transducer in transducer/."""
    return compare_into(out, cfg, progress)


KINDS: dict[str, Kind] = {
    "simulate": kind_simulate, "synth": kind_synth, "track": kind_track, "fit": kind_fit,
    "train": kind_train, "compare": kind_compare, "neck_simulate": kind_neck_simulate,
    "neck_fit": kind_neck_fit}
if tuple(KINDS) != COMMANDS:  # the schema's experiment.command names are these kinds
    raise ImportError(f"facejax.app.experiments.KINDS {tuple(KINDS)} differ from "
                      f"facejax.config.choices.COMMANDS {COMMANDS}")
