"""Inputs of ``facejax fit``: features (from ``facejax track`` or a clip folder), camera, truth.

A *features folder* is what ``facejax track`` writes (``features.csv``, ``features.json``,
``head_pose.csv``); a bare ``features.csv`` (or imported tracks) works when its points are the
iBUG-68 ids 0-67 or a ``features.json`` beside it maps ids to mesh vertices. Checks (one-line
errors naming the file): unknown scheme, points the map does not know, point count, NaN
coordinates of confident points, every point at low confidence, a camera whose image size
differs from the features'.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from facejax.errors import FacejaxError
from facejax.jsonfile import read_json
from facejax.render.camera import camera_from_json
from facejax.vision import tracks_io as io

MIN_CONFIDENCE = 0.2  # below this a point does not enter the fit
MIN_POINTS = 12


@dataclasses.dataclass
class Features:
    uv: np.ndarray  # (nframe, n, 2) px
    confidence: np.ndarray  # (nframe, n); 0 where a point is not used
    vertices: np.ndarray  # (n,) mesh vertex of each point
    ids: np.ndarray  # (n,) point ids (0-67 iBUG-68, >= 68 skin points)
    head_pose: np.ndarray | None  # (nframe, 6) or None
    camera: object | None  # facejax.render.camera.Camera
    width: int
    height: int
    fps: float
    face: dict | None  # face spec of the tracker ({"level": N}, ...)
    source: Path
    clip_folder: Path | None  # a synth clip folder (with truth/) when known
    video: Path | None = None  # the video the features came from, when known
    window_sigma_px: float | None = None  # the tracker's template window σ (facejax track)
    # (nframe,) the video frame of each row (None: 0, 1, ...); frames without a face, or with
    # fewer than MIN_POINTS confident points, have no row and are listed in frames_skipped.
    frames: np.ndarray | None = None
    frames_skipped: tuple[int, ...] = ()
    init: str | None = None  # how the tracker placed the points (features.json init.method)

    @property
    def real_person(self) -> bool:
        """Features of a face other than the model's own: not a synthetic clip's (a synth
        folder's truth, or points placed through its known camera and model)."""
        return self.clip_folder is None and self.init not in ("camera+model", "truth")
    @property
    def frame_index(self) -> np.ndarray:
        """(nframe,) the video frame of each row."""
        return np.arange(len(self.uv)) if self.frames is None else np.asarray(self.frames)


def _json(path: Path) -> dict:
    d = read_json(path)
    if not isinstance(d, dict):
        raise FacejaxError(f"{path}: expected a JSON object")
    return d


def read_clip_features(folder: Path) -> Features:
    """The noise-free features of a ``facejax synth`` clip folder: its projected ground-truth
    points (``truth/landmarks2d.csv``, confidence 1), camera and head poses — what a perfect
    tracker would report (accuracy studies, tests)."""
    meta = io.read_clip_json(folder / "clip.json")
    csv = folder / "truth" / "landmarks2d.csv"
    table = io.read_tracks(csv)
    keys = list(table.keys)
    if sorted(keys) != list(range(len(meta.landmark_vertices))):
        raise FacejaxError(f"{csv}: point ids must be 0..{len(meta.landmark_vertices) - 1} "
                           f"(one per landmark vertex of {folder / 'clip.json'})")
    if np.any(~np.isfinite(table.uv)):
        raise FacejaxError(f"{csv}: every frame needs every point")
    pose_path = folder / "truth" / "head_pose.csv"
    pose = io.read_head_pose_csv(pose_path) if pose_path.is_file() else None
    return Features(uv=table.uv, confidence=table.confidence,
                    vertices=meta.landmark_vertices[keys], ids=np.asarray(keys),
                    head_pose=pose, camera=io.read_camera_json(folder / "camera.json"),
                    width=meta.width, height=meta.height, fps=meta.fps, face=meta.face,
                    source=csv, clip_folder=folder, video=folder / "video.mp4")


def read_features(path, face=None) -> Features:
    """Features from a ``facejax track`` folder, its ``features.csv``, a track file, or a
    ``facejax synth`` clip folder (its noise-free ground truth, :func:`read_clip_features`).

    A bare table (no ``features.json`` beside it) holds iBUG-68 ids, placed on ``face`` (a
    :class:`~facejax.mesh.facemesh.FaceMesh`); its image is taken to span its points."""
    p = Path(path)
    if not p.exists():
        raise FacejaxError(f"{p}: no such features folder or file")
    if p.is_dir() and (p / "clip.json").is_file() and not (p / "features.csv").is_file():
        return read_clip_features(p)
    folder = p if p.is_dir() else p.parent
    csv = folder / "features.csv" if p.is_dir() else p
    if not csv.is_file():
        raise FacejaxError(f"{folder}: no features.csv (expected a `facejax track` results "
                           "folder, a features.csv or a video)")
    meta_path = folder / "features.json"
    meta = _json(meta_path) if meta_path.is_file() else {}
    scheme = meta.get("scheme", io.SCHEME)
    if scheme != io.SCHEME:
        raise FacejaxError(f"{meta_path}: unknown point scheme {scheme!r}; expected "
                           f"{io.SCHEME!r} (ids 0-67 iBUG-68, then skin points)")
    table = io.read_tracks(csv)
    keys = list(table.keys)
    if not all(isinstance(k, int) for k in keys):
        bad = next(k for k in keys if not isinstance(k, int))
        raise FacejaxError(f"{csv}: point {bad!r} is not a numeric id of the {io.SCHEME} "
                           "scheme (import named points with `facejax track --import-tracks "
                           "--correspondence`)")
    if "landmark_vertices" in meta:
        lv = list(meta["landmark_vertices"])
        pid = list(meta.get("point_ids", range(len(lv))))
        if len(pid) != len(lv):
            raise FacejaxError(f"{meta_path}: point_ids and landmark_vertices differ in length")
        if len(keys) != len(pid):
            raise FacejaxError(f"{csv}: {len(keys)} points, but {meta_path} lists {len(pid)}")
        where = {k: i for i, k in enumerate(pid)}
        unknown = [k for k in keys if k not in where]
        if unknown:
            raise FacejaxError(f"{csv}: point id {unknown[0]} is not in {meta_path}'s point_ids")
        vertices = np.array([lv[where[k]] for k in keys], np.int64)
    else:
        if any(k >= io.NIBUG or k < 0 for k in keys):
            raise FacejaxError(f"{csv}: points beyond the iBUG-68 ids need a features.json "
                               "beside it that maps ids to mesh vertices (landmark_vertices)")
        if face is None:
            raise FacejaxError(f"{csv}: no features.json beside it, so its iBUG-68 points need "
                               "the face they are on: give --level or --mesh")
        vertices = np.asarray(face.ibug68, np.int64)[keys]
    uv, conf = table.uv, np.where(table.confidence >= MIN_CONFIDENCE, table.confidence, 0.0)
    if np.any(~np.isfinite(uv) & (conf[..., None] > 0)):
        f, j = np.argwhere(np.any(~np.isfinite(uv), -1) & (conf > 0))[0]
        raise FacejaxError(f"{csv}: frame {f}, point {keys[j]}: coordinate is NaN with "
                           f"confidence {conf[f, j]:g} > 0")
    uv = np.where(np.isfinite(uv), uv, 0.0)
    used = np.sum(conf > 0, axis=1)
    if np.all(used < MIN_POINTS):
        raise FacejaxError(f"{csv}: every frame has fewer than {MIN_POINTS} points with "
                           f"confidence >= {MIN_CONFIDENCE} (the most: {int(used.max())}); "
                           "nothing to fit")
    nframe = len(uv)
    if meta.get("frames"):
        nframe = max(nframe, int(meta["frames"]))
        pad = nframe - len(uv)
        uv = np.concatenate([uv, np.zeros((pad, *uv.shape[1:]))])
        conf = np.concatenate([conf, np.zeros((pad, conf.shape[1]))])
        used = np.sum(conf > 0, axis=1)
    pose_path = folder / "head_pose.csv"
    pose = io.read_head_pose_csv(pose_path, nframe) if pose_path.is_file() else None
    keep = np.flatnonzero(used >= MIN_POINTS)
    camera = None
    if "camera" in meta:
        camera = camera_from_json(meta["camera"], where=f"{meta_path}:camera")
    width = int(meta.get("width", camera.size[0] if camera is not None else 0))
    height = int(meta.get("height", camera.size[1] if camera is not None else 0))
    if not (width and height):  # a bare table: an image that holds its points
        seen = uv[conf > 0]
        width, height = (int(np.ceil(v)) + 1 for v in seen.max(0)) if len(seen) else (640, 480)
    clip = meta.get("clip")
    clip_folder = Path(clip).parent if clip else None
    video = Path(meta["video"]) if meta.get("video") else None
    sigma = (meta.get("tracker") or {}).get("sigma")
    if sigma is not None and not (isinstance(sigma, int | float) and sigma >= 0):
        raise FacejaxError(f"{meta_path}: tracker.sigma must be a non-negative number of "
                           f"pixels, got {sigma!r}")
    return Features(uv=uv[keep], confidence=conf[keep], vertices=vertices,
                    ids=np.asarray(keys), head_pose=None if pose is None else pose[keep],
                    camera=camera, width=width, height=height,
                    fps=float(meta.get("fps", 30.0)), face=meta.get("face"), source=csv,
                    clip_folder=clip_folder, video=video,
                    window_sigma_px=None if sigma is None else float(sigma),
                    frames=keep, frames_skipped=tuple(int(k) for k in np.flatnonzero(
                        used < MIN_POINTS)), init=(meta.get("init") or {}).get("method"))


def check_camera(camera, width: int, height: int, where: str) -> None:
    """A camera must have the features' image size."""
    if width and height and tuple(camera.size) != (width, height):
        raise FacejaxError(f"{where}: camera image size {camera.size[0]}x{camera.size[1]} does "
                           f"not match the features' {width}x{height}")


def read_truth(folder: Path | None, frames):
    """(excitations (nframe, ncontrol), activations (nframe, nmuscle)) of a synth clip folder's
    ``truth/`` at ``frames`` (the first ``frames`` when an int, else those frame numbers), or
    None."""
    if folder is None:
        return None
    t = Path(folder) / "truth"
    if not (t / "activations.csv").is_file():
        return None

    def table(p):
        a = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
        if isinstance(frames, int | np.integer):
            return a[:frames, 2:]
        return a[np.asarray(frames)[np.asarray(frames) < len(a)], 2:]

    act = t / "muscle_activation.csv"
    return table(t / "activations.csv"), (table(act) if act.is_file() else None)
