"""File formats of the tracking side: feature tracks, head poses, clip metadata, landmark files.

Point ids ("scheme" ``ibug68+skin``): ids 0-67 are the iBUG 300-W 68 landmarks, ids >= 68 extra
skin points; each id is tied to one mesh vertex by a ``landmark_vertices`` list (id i <-> vertex
``landmark_vertices[i]``).

``features.csv`` (also ``truth/landmarks2d.csv`` of ``facejax synth``, without confidence)::

    frame,landmark,u,v,confidence      one row per frame and point; pixels, pixel centres at
    0,0,183.412,243.918,0.973          integer (u, v) (column, row) as in OpenCV

``head_pose.csv``::

    frame,rx,ry,rz,tx,ty,tz            axis-angle rad and m, x_world = R(r) x_face + t
                                       (facejax.render.camera.head_pose_transform); NaN where
                                       a frame's pose could not be solved

``clip.json`` (written by ``facejax synth`` beside ``video.mp4`` and ``camera.json``)::

    {
      "format": "facejax-clip", "version": 1,
      "scheme": "ibug68+skin",
      "landmark_vertices": [v0, ..., v67, v68, ...],   ids 0-67 iBUG-68, then extra skin points
      "width": 512, "height": 512, "fps": 30.0,
      "frames": 60,                                    optional
      "face": {"level": 1},                            or {"mesh", "landmarks", "units"}; optional
      "head_pose0": [rx, ry, rz, tx, ty, tz]           optional frame-0 head pose (else identity)
    }

First-frame landmark files (``--landmarks``): CSV with header ``landmark,u,v`` and one row per
iBUG-68 point, or JSON: a list of 68 ``[u, v]`` pairs, an object ``{"0": [u, v], ...}``, or
either of those under the key ``"landmarks"``.

Imported tracks (``--import-tracks``): CSV ``frame,landmark,u,v[,confidence]`` (``landmark`` an
iBUG id 0-67, a facejax id, or a point name listed in a correspondence map), or JSON: a list of
row objects with those keys, or ``{"landmarks": [id or name, ...], "frames": [[[u, v], ...],
...], "confidence": [[c, ...], ...]}``. Frames absent for a point are carried as confidence 0.

Correspondence maps (``--correspondence``): JSON ``{"point_name": vertex_index, ...}``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from facejax.atomic import atomic_path, write_json
from facejax.errors import FacejaxError
from facejax.jsonfile import parse_json
from facejax.render.camera import camera_from_json

SCHEME = "ibug68+skin"
NIBUG = 68
CLIP_FORMAT = "facejax-clip"
CLIP_VERSION = 1
FEATURES_HEADER = ("frame", "landmark", "u", "v", "confidence")
POSE_HEADER = ("frame", "rx", "ry", "rz", "tx", "ty", "tz")


# ----------------------------------------------------------------------------- helpers


def _readable(path, what: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise FacejaxError(f"{p}: no such {what}")
    if p.is_dir():
        raise FacejaxError(f"{p}: is a directory, expected a {what}")
    if not os.access(p, os.R_OK):
        raise FacejaxError(f"{p}: {what} is not readable (permissions)")
    return p


def _load_json(path: Path, what: str):
    try:
        return parse_json(path.read_text(), f"{path}: {what}")
    except UnicodeDecodeError:
        raise FacejaxError(f"{path}: {what} is not a text (UTF-8) file") from None
    except json.JSONDecodeError as e:
        raise FacejaxError(f"{path}: {what} is not valid JSON ({e.msg}, line {e.lineno})") from None
    except OSError as e:
        raise FacejaxError(f"{path}: cannot read {what} ({e.strerror})") from None


def _read_csv(path: Path, what: str) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """Header and (line number, cells) rows of a CSV file; blank lines skipped."""
    try:
        with open(path, newline="") as fh:
            rows = [(i + 1, r) for i, r in enumerate(csv.reader(fh)) if r and any(c.strip()
                                                                                for c in r)]
    except UnicodeDecodeError:
        raise FacejaxError(f"{path}: {what} is not a text (UTF-8) CSV file") from None
    except (OSError, csv.Error) as e:
        raise FacejaxError(f"{path}: cannot read {what} ({e})") from None
    if not rows:
        raise FacejaxError(f"{path}: {what} is empty")
    header = [c.strip().lower() for c in rows[0][1]]
    return header, rows[1:]


def _number(text, path: Path, line, col: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise FacejaxError(f"{path}: line {line}: {col} must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise FacejaxError(f"{path}: line {line}: {col} is {text!r}; every coordinate must be a "
                           "finite number (no NaN or inf)")
    return v


def _int(text, path: Path, line, col: str) -> int:
    try:
        f = float(text)
    except (TypeError, ValueError):
        raise FacejaxError(f"{path}: line {line}: {col} must be an integer, got {text!r}") from None
    if not math.isfinite(f) or f != int(f):
        raise FacejaxError(f"{path}: line {line}: {col} must be an integer, got {text!r}")
    return int(f)


def _landmark_key(text) -> int | str:
    """An integer id when the cell reads as one, else the stripped name."""
    s = str(text).strip()
    try:
        return int(s)
    except ValueError:
        return s


# ----------------------------------------------------------------------------- features.csv


def write_features_csv(path, uv, confidence, ids) -> None:
    """Write ``frame,landmark,u,v,confidence`` rows atomically; a point without a position
    (NaN: not placed, or a frame without a face) has no row.

    Args:
      uv: (T, n, 2) pixels. confidence: (T, n) in [0, 1]. ids: (n,) integer point ids.
    """
    uv = np.asarray(uv, dtype=float)
    conf = np.asarray(confidence, dtype=float)
    ids = np.asarray(ids, dtype=np.int64)
    T, n = conf.shape
    frame = np.repeat(np.arange(T), n)
    lm = np.tile(ids, T)
    table = np.column_stack([frame, lm, uv.reshape(-1, 2), conf.reshape(-1)])
    table = table[np.isfinite(table).all(1)]
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            fh.write(",".join(FEATURES_HEADER) + "\n")
            fh.writelines(f"{int(r[0])},{int(r[1])},{r[2]:.4f},{r[3]:.4f},{r[4]:.4f}\n"
                          for r in table)


@dataclasses.dataclass(frozen=True, eq=False)
class TrackTable:
    """Tracks read from a file: ``keys`` (n,) point ids or names in first-seen order,
    ``uv`` (T, n, 2) pixels (NaN where a frame has no row for a point), ``confidence`` (T, n)
    (0 where absent; 1 where the file has no confidence column)."""

    keys: tuple
    uv: np.ndarray
    confidence: np.ndarray
    source: str

    @property
    def nframe(self) -> int:
        return int(self.uv.shape[0])


def _table_from_rows(rows, path: Path, has_conf: bool) -> TrackTable:
    """rows: (line, frame, key, u, v, conf)."""
    if not rows:
        raise FacejaxError(f"{path}: no track rows (expected frame,landmark,u,v[,confidence])")
    keys: dict = {}
    for r in rows:
        keys.setdefault(r[2], len(keys))
    frames = [r[1] for r in rows]
    if min(frames) < 0:
        raise FacejaxError(f"{path}: frame numbers must be >= 0, got {min(frames)}")
    T, n = max(frames) + 1, len(keys)
    uv = np.full((T, n, 2), np.nan)
    conf = np.zeros((T, n))
    seen = np.zeros((T, n), bool)
    for line, f, key, u, v, c in rows:
        j = keys[key]
        if seen[f, j]:
            raise FacejaxError(f"{path}: line {line}: frame {f} has point {key!r} twice")
        seen[f, j] = True
        uv[f, j] = (u, v)
        conf[f, j] = c if has_conf else 1.0
    if np.any((conf < 0) | (conf > 1)):
        raise FacejaxError(f"{path}: confidence must be in [0, 1]")
    return TrackTable(tuple(keys), uv, conf, str(path))


def read_tracks(path) -> TrackTable:
    """Read tracks (``features.csv``, ``truth/landmarks2d.csv``, imported CSV/JSON tracks).

    See the module docstring for the formats. Raises FacejaxError naming the file (and line)
    for a missing/unreadable file, a missing column, a non-number or NaN coordinate, a
    duplicate (frame, point) row or an empty table.
    """
    p = _readable(path, "track file")
    if p.suffix.lower() == ".json":
        return _read_tracks_json(p)
    header, body = _read_csv(p, "track file")
    need = ("frame", "landmark", "u", "v")
    missing = [c for c in need if c not in header]
    if missing:
        raise FacejaxError(f"{p}: track CSV needs the columns frame,landmark,u,v[,confidence]; "
                           f"missing {','.join(missing)} (header {','.join(header)})")
    col = {c: header.index(c) for c in header}
    has_conf = "confidence" in col
    rows = []
    for line, cells in body:
        if len(cells) < len(header):
            raise FacejaxError(f"{p}: line {line}: expected {len(header)} columns, got "
                               f"{len(cells)}")
        conf = _number(cells[col["confidence"]], p, line, "confidence") if has_conf else 1.0
        rows.append((line, _int(cells[col["frame"]], p, line, "frame"),
                     _landmark_key(cells[col["landmark"]]),
                     _number(cells[col["u"]], p, line, "u"), _number(cells[col["v"]], p, line, "v"),
                     conf))
    return _table_from_rows(rows, p, has_conf)


def _read_tracks_json(p: Path) -> TrackTable:
    data = _load_json(p, "track file")
    if isinstance(data, Mapping) and "rows" in data:
        data = data["rows"]
    if isinstance(data, list):
        rows, has_conf = [], bool(data) and all(isinstance(r, Mapping) and "confidence" in r
                                                for r in data)
        for i, r in enumerate(data):
            where = f"row {i}"
            if not isinstance(r, Mapping) or not all(k in r for k in ("frame", "landmark", "u",
                                                                       "v")):
                raise FacejaxError(f"{p}: {where}: expected an object with frame, landmark, u, v")
            rows.append((where, _int(r["frame"], p, where, "frame"), _landmark_key(r["landmark"]),
                         _number(r["u"], p, where, "u"), _number(r["v"], p, where, "v"),
                         _number(r["confidence"], p, where, "confidence") if has_conf else 1.0))
        return _table_from_rows(rows, p, has_conf)
    if isinstance(data, Mapping) and "frames" in data and "landmarks" in data:
        keys = [_landmark_key(k) for k in data["landmarks"]]
        try:
            uv = np.asarray(data["frames"], dtype=float)
        except (TypeError, ValueError):
            raise FacejaxError(f"{p}: 'frames' must be a (T, n, 2) array of numbers") from None
        if uv.ndim != 3 or uv.shape[1:] != (len(keys), 2):
            raise FacejaxError(f"{p}: 'frames' must have shape (T, {len(keys)}, 2) for "
                               f"{len(keys)} landmarks, got {list(uv.shape)}")
        if not np.all(np.isfinite(uv)):
            raise FacejaxError(f"{p}: 'frames' has NaN or inf coordinates")
        if "confidence" in data:
            conf = np.asarray(data["confidence"], dtype=float)
            if conf.shape != uv.shape[:2]:
                raise FacejaxError(f"{p}: 'confidence' must have shape {list(uv.shape[:2])}")
        else:
            conf = np.ones(uv.shape[:2])
        if len(set(keys)) != len(keys):
            raise FacejaxError(f"{p}: 'landmarks' lists a point twice")
        return TrackTable(tuple(keys), uv, conf, str(p))
    raise FacejaxError(f"{p}: track JSON must be a list of {{frame, landmark, u, v}} rows or "
                       "an object with 'landmarks' and 'frames'")


# ----------------------------------------------------------------------------- first frame


def read_landmarks_2d(path, n_expected: int = NIBUG) -> np.ndarray:
    """First-frame landmarks → (n_expected, 2) pixels, row i = landmark id i (iBUG-68 order).

    Raises FacejaxError for a missing/unreadable file, the wrong number of points, ids outside
    0..n-1, duplicates, or NaN/inf coordinates.
    """
    p = _readable(path, "landmark file")
    expect = f"{n_expected} iBUG-68 points (ids 0-{n_expected - 1})"
    if p.suffix.lower() == ".json":
        data = _load_json(p, "landmark file")
        if isinstance(data, Mapping) and "landmarks" in data:
            data = data["landmarks"]
        if isinstance(data, Mapping):
            items = []
            for k, v in data.items():
                key = _landmark_key(k)
                if not isinstance(key, int):
                    raise FacejaxError(f"{p}: landmark key {k!r} is not an iBUG id; expected "
                                       f"{expect}")
                items.append((key, v))
        elif isinstance(data, list):
            items = list(enumerate(data))
        else:
            raise FacejaxError(f"{p}: expected a list of [u, v] pairs or an object id -> [u, v] "
                               f"with {expect}")
        pts = {}
        for k, v in items:
            try:
                a = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                raise FacejaxError(f"{p}: landmark {k}: expected [u, v] numbers, got {v!r}"
                                   ) from None
            if a.shape != (2,):
                raise FacejaxError(f"{p}: landmark {k}: expected [u, v], got {v!r}")
            pts[k] = a
    else:
        header, body = _read_csv(p, "landmark file")
        if header[:3] != ["landmark", "u", "v"]:
            raise FacejaxError(f"{p}: landmark CSV must start with the header landmark,u,v "
                               f"(got {','.join(header)})")
        pts = {}
        for line, cells in body:
            if len(cells) < 3:
                raise FacejaxError(f"{p}: line {line}: expected landmark,u,v")
            k = _int(cells[0], p, line, "landmark")
            if k in pts:
                raise FacejaxError(f"{p}: line {line}: landmark {k} given twice")
            pts[k] = np.array([_number(cells[1], p, line, "u"), _number(cells[2], p, line, "v")])
    if len(pts) != n_expected:
        raise FacejaxError(f"{p}: has {len(pts)} points; expected {expect}")
    bad = sorted(k for k in pts if not 0 <= k < n_expected)
    if bad:
        raise FacejaxError(f"{p}: landmark ids {bad[:5]} are outside 0-{n_expected - 1}; "
                           f"expected {expect}")
    uv = np.stack([pts[k] for k in range(n_expected)])
    if not np.all(np.isfinite(uv)):
        rows = np.flatnonzero(~np.isfinite(uv).all(1))
        raise FacejaxError(f"{p}: landmarks {rows[:5].tolist()} have NaN or inf coordinates; "
                           f"expected {expect} with finite u, v")
    return uv


def write_landmarks_2d(path, uv) -> None:
    """Write (n, 2) first-frame landmarks as ``landmark,u,v`` CSV (atomic)."""
    uv = np.asarray(uv, dtype=float)
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            fh.write("landmark,u,v\n")
            fh.writelines(f"{i},{u:.4f},{v:.4f}\n" for i, (u, v) in enumerate(uv))


def read_correspondence(path, nvert: int | None = None) -> dict[str, int]:
    """A point → vertex map ``{"point_name": vertex_index}`` (JSON), validated.

    Raises FacejaxError for a non-object, a non-integer index, or one outside 0..nvert-1.
    """
    p = _readable(path, "correspondence map")
    data = _load_json(p, "correspondence map")
    if isinstance(data, Mapping) and "points" in data and isinstance(data["points"], Mapping):
        data = data["points"]
    if not isinstance(data, Mapping) or not data:
        raise FacejaxError(f"{p}: a correspondence map must be a non-empty JSON object "
                           '{"point_name": vertex_index}')
    out = {}
    for k, v in data.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or v != int(v):
            raise FacejaxError(f"{p}: point {k!r}: vertex index must be an integer, got {v!r}")
        v = int(v)
        if v < 0 or (nvert is not None and v >= nvert):
            lim = "" if nvert is None else f" 0-{nvert - 1}"
            raise FacejaxError(f"{p}: point {k!r}: vertex {v} is outside the face's vertices{lim}")
        out[str(k).strip()] = v
    return out


# ----------------------------------------------------------------------------- head_pose.csv


def write_head_pose_csv(path, poses, frames=None) -> None:
    """Write (T, 6) ``rx,ry,rz,tx,ty,tz`` rows with a frame column (atomic): frame k for row k,
    or the frame numbers ``frames`` (T,) when given (a clip's frames with a face)."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 6)
    frames = np.arange(len(poses)) if frames is None else np.asarray(frames, np.int64)
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            fh.write(",".join(POSE_HEADER) + "\n")
            for k, r in zip(frames, poses, strict=True):
                fh.write(f"{k}," + ",".join(f"{x:.7g}" for x in r) + "\n")


def read_head_pose_csv(path, nframe: int | None = None) -> np.ndarray:
    """(T, 6) poses from ``frame,rx,ry,rz,tx,ty,tz`` (each frame once; NaN allowed): T is
    ``nframe``, else the last frame + 1; frames without a row are NaN."""
    p = _readable(path, "head pose file")
    header, body = _read_csv(p, "head pose file")
    if header[:7] != list(POSE_HEADER):
        raise FacejaxError(f"{p}: head pose CSV must have the header {','.join(POSE_HEADER)}")
    out = {}
    for line, cells in body:
        if len(cells) < 7:
            raise FacejaxError(f"{p}: line {line}: expected 7 columns")
        f = _int(cells[0], p, line, "frame")
        try:
            out[f] = [float(c) for c in cells[1:7]]
        except ValueError:
            raise FacejaxError(f"{p}: line {line}: pose values must be numbers") from None
    if len(out) != len(body):
        raise FacejaxError(f"{p}: each frame must have one row")
    if not out or min(out) < 0:
        raise FacejaxError(f"{p}: frames must be numbers >= 0 (and at least one row)")
    T = max(out) + 1 if nframe is None else int(nframe)
    if max(out) >= T:
        raise FacejaxError(f"{p}: frame {max(out)} is beyond the {T} frames of the features")
    return np.array([out.get(k, [np.nan] * 6) for k in range(T)], dtype=float).reshape(-1, 6)


# ----------------------------------------------------------------------------- clip.json


def clip_metadata(
    landmark_vertices: Sequence[int],
    width: int,
    height: int,
    fps: float,
    frames: int | None = None,
    face: Mapping | None = None,
    head_pose0: Sequence[float] | None = None,
    **extra,
) -> dict:
    """The ``clip.json`` dict (see the module docstring); ``extra`` keys are kept as given."""
    d = {
        "format": CLIP_FORMAT,
        "version": CLIP_VERSION,
        "scheme": SCHEME,
        "landmark_vertices": [int(v) for v in landmark_vertices],
        "width": int(width),
        "height": int(height),
        "fps": float(fps),
    }
    if frames is not None:
        d["frames"] = int(frames)
    if face is not None:
        d["face"] = dict(face)
    if head_pose0 is not None:
        d["head_pose0"] = [float(x) for x in head_pose0]
    d.update(extra)
    return d


def write_clip_json(path, meta: Mapping) -> None:
    """Validate and write a ``clip.json`` (atomic)."""
    validate_clip_metadata(meta, str(path))
    write_json(path, dict(meta))


@dataclasses.dataclass(frozen=True)
class ClipMeta:
    landmark_vertices: np.ndarray  # (n,) int, id i <-> vertex
    width: int
    height: int
    fps: float
    frames: int | None
    face: dict | None
    head_pose0: np.ndarray | None  # (6,) or None
    raw: dict


def validate_clip_metadata(d, where: str) -> ClipMeta:
    if not isinstance(d, Mapping):
        raise FacejaxError(f"{where}: clip metadata must be a JSON object")
    if d.get("format", CLIP_FORMAT) != CLIP_FORMAT:
        raise FacejaxError(f"{where}: 'format' must be {CLIP_FORMAT!r}, got {d.get('format')!r}")
    if d.get("scheme", SCHEME) != SCHEME:
        raise FacejaxError(f"{where}: 'scheme' must be {SCHEME!r}, got {d.get('scheme')!r}")
    lv = d.get("landmark_vertices")
    if not isinstance(lv, list) or len(lv) < NIBUG:
        n = len(lv) if isinstance(lv, list) else "no"
        raise FacejaxError(f"{where}: 'landmark_vertices' must list >= {NIBUG} vertex indices "
                           f"(ids 0-67 iBUG-68, then extra skin points), got {n}")
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in lv):
        raise FacejaxError(f"{where}: 'landmark_vertices' must be non-negative integers")
    for key in ("width", "height"):
        v = d.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise FacejaxError(f"{where}: {key!r} must be a positive integer, got {v!r}")
    fps = d.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not fps > 0:
        raise FacejaxError(f"{where}: 'fps' must be a positive number, got {fps!r}")
    pose0 = d.get("head_pose0")
    if pose0 is not None:
        try:
            pose0 = np.asarray(pose0, dtype=float)
        except (TypeError, ValueError):
            pose0 = None
        if pose0 is None or pose0.shape != (6,) or not np.all(np.isfinite(pose0)):
            raise FacejaxError(f"{where}: 'head_pose0' must be 6 finite numbers "
                               "[rx, ry, rz, tx, ty, tz]")
    face = d.get("face")
    if face is not None and not isinstance(face, Mapping):
        raise FacejaxError(f"{where}: 'face' must be an object like {{\"level\": 1}}")
    frames = d.get("frames")
    return ClipMeta(np.asarray(lv, dtype=np.int64), int(d["width"]), int(d["height"]),
                    float(fps), None if frames is None else int(frames),
                    None if face is None else dict(face), pose0, dict(d))


def read_clip_json(path) -> ClipMeta:
    """Read and validate a ``clip.json``."""
    p = _readable(path, "clip metadata file")
    return validate_clip_metadata(_load_json(p, "clip metadata file"), str(p))


def read_camera_json(path):
    """A :class:`~facejax.render.camera.Camera` from a ``camera.json`` (camera_to_json format)."""
    p = _readable(path, "camera file")
    data = _load_json(p, "camera file")
    if isinstance(data, Mapping) and "camera" in data and "K" not in data:
        data = data["camera"]
    return camera_from_json(data, where=str(p))
