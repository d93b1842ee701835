"""``facejax track``: feature points and head pose from a face video.

``facejax track VIDEO --out DIR`` places feature points on the first frame, tracks them
through the clip (:mod:`facejax.vision.track`), solves the head pose per frame
(:mod:`facejax.vision.headpose`) and writes a results folder:

  features.csv     frame,landmark,u,v,confidence (pixels; ids 0-67 iBUG-68, >= 68 skin points)
  head_pose.csv    frame,rx,ry,rz,tx,ty,tz (axis-angle rad, m; head_pose_transform convention)
  features.json    scheme, image size, fps, initialisation, tracker settings, point ids and
                   their mesh vertices (landmark_vertices), camera, summary, timings
  overlay.mp4      the video with the points coloured by confidence (red 0 → green 1)
  confidence.png   tracking confidence over time, by face region, and per point
  config.json      the command line and inputs (written last: marks a facejax results folder)

Initialisation (first that applies): ``--import-tracks`` (tracks from another tool, no
tracking), ``--landmarks`` (the 68 iBUG points of frame 0), ``--landmark-model`` (an OpenCV
FacemarkLBF model fitted in the Haar face box), a known camera (``--camera``, or the
``camera.json`` beside the video: synthetic clips of ``facejax synth``, whose ``clip.json``
lists the point vertices), else the 68-point face detector (:mod:`facejax.vision.follow`: a
real person's video; the detector runs on every frame, fused with optical flow, and the frames
without a face are listed in ``features.json`` as ``frames_without_face`` and have no rows).
``--init haar`` places the model's mean shape in the Haar face box instead. Without a camera
file the camera is a nominal one (``--fov``), so head poses are relative to it.

Points whose template match fails (mouth corners in a smile, inner lips, the jaw contour) are
predicted by the face model's shape space fitted to the tracked points
(:mod:`facejax.vision.shape`; the generic face's level-0 reduced basis, built once and cached,
or an imported face's own); ``--no-shape-prior`` predicts them from the rigid face and their
neighbours only.

The folder is built under a temporary name beside ``--out`` and renamed onto it when complete;
an existing ``--out`` is replaced only when empty or an earlier facejax results folder (unless
``--force``).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh
from rich.console import Console
from rich.table import Table

from facejax import __version__
from facejax.app.args import face_spec, integer_arg, number_arg, out_path, positive_integer
from facejax.app.outputs import check_out, results_folder
from facejax.app.progress import NullProgress, progress
from facejax.atomic import write_json
from facejax.errors import FacejaxError
from facejax.face.build import build, face_mesh, reduced_basis
from facejax.fit.clip import FIT_LEVEL
from facejax.plotting import pyplot
from facejax.render.camera import camera_to_json
from facejax.vision import init as VI
from facejax.vision import points as P
from facejax.vision import track as T
from facejax.vision import tracks_io as io
from facejax.vision.follow import follow_video
from facejax.vision.headpose import track_head_pose
from facejax.vision.imported import tracks_from_table
from facejax.vision.landmarks68 import first_face
from facejax.vision.shape import shape_model
from facejax.vision.video import iter_video, probe_video, video_fps, write_video

DEFAULT_OUT = "results/track"
DEFAULT_FOV = 30.0
# Confidence groups of the plot: (label, ids) for iBUG-68 and the skin points.
GROUPS = (("jaw 0-16", range(0, 17)), ("brows 17-26", range(17, 27)),
          ("nose 27-35", range(27, 36)), ("eyes 36-47", range(36, 48)),
          ("mouth 48-67", range(48, 68)))


# ----------------------------------------------------------------------------- registration


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "track", help="track face feature points and head pose through a video",
        description="Place feature points on the first frame (iBUG-68 landmarks plus extra skin "
                    "points), track them with pyramidal Lucas-Kanade refined against first-frame "
                    "templates, solve the head pose per frame, and write features.csv, "
                    "head_pose.csv, features.json, overlay.mp4 and confidence.png into --out.")
    p.add_argument("video", metavar="VIDEO", help="the video file (any format OpenCV reads)")
    p.add_argument("--out", type=out_path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"results folder (default {DEFAULT_OUT})")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it is not an earlier facejax results folder")
    g = p.add_argument_group("initialisation (first frame)")
    g.add_argument("--camera", metavar="FILE",
                   help="camera.json (facejax camera_to_json format); default: the camera.json "
                        "beside VIDEO if there is one")
    g.add_argument("--clip", metavar="FILE",
                   help="clip.json listing the point vertices (default: beside VIDEO)")
    g.add_argument("--landmark-model", metavar="FILE",
                   help="OpenCV FacemarkLBF model (lbfmodel.yaml, iBUG-68) fitted in the Haar "
                        "face box")
    g.add_argument("--landmarks", metavar="FILE",
                   help="first-frame iBUG-68 landmarks: CSV landmark,u,v or JSON")
    g.add_argument("--import-tracks", metavar="FILE",
                   help="import tracks from another tool instead of tracking: CSV/JSON "
                        "frame,landmark,u,v[,confidence] (iBUG-68 ids, or names with "
                        "--correspondence)")
    g.add_argument("--correspondence", metavar="FILE",
                   help='point -> vertex map for --import-tracks: JSON {"name": vertex}')
    g.add_argument("--init", choices=("auto", "detector", "haar"), default="auto",
                   help="without the options above: auto (the clip's camera.json when there "
                        "is one, else detector), detector (the 68-point face detector on every "
                        "frame, fused with optical flow: real video), haar (the model's mean "
                        "shape in the Haar face box, then the template tracker)")
    g.add_argument("--fov", type=number_arg("--fov"), default=DEFAULT_FOV, metavar="DEG",
                   help="horizontal field of view of the nominal camera used without a camera "
                        f"file (default {DEFAULT_FOV:g})")
    f = p.add_argument_group("face model", "the generic face (--level) or an imported one "
                                           "(--mesh with --landmarks-3d)")
    f.add_argument("--level", type=int, metavar="N",
                   help="Loop level of the generic face (default: clip.json's, else "
                        f"{FIT_LEVEL}, the level `facejax fit` fits on)")
    f.add_argument("--mesh", metavar="FILE", help="an imported face mesh; needs --landmarks-3d")
    f.add_argument("--landmarks-3d", metavar="FILE",
                   help="landmark JSON of --mesh: name or iBUG index -> vertex index")
    f.add_argument("--units", metavar="UNIT", help="length unit of --mesh: m, cm or mm")
    t = p.add_argument_group("tracker")
    t.add_argument("--skin-points", type=integer_arg("--skin-points"), default=80,
                   metavar="N", help="skin points spread over the face beyond the 68 "
                                     "landmarks and the muscles' own points, when there is "
                                     "no clip.json (default 80; 0: the landmarks alone)")
    t.add_argument("--window", type=positive_integer("--window"), default=21, metavar="PX",
                   help="template window, odd pixels (default 21)")
    t.add_argument("--no-shape-prior", action="store_true",
                   help="predict points whose match fails from the rigid face and their "
                        "neighbours only, without the face model's shape space (which needs "
                        "the model's reduced basis: built once per face, then cached)")
    p.set_defaults(handler=cmd_track)


@dataclasses.dataclass(frozen=True)
class TrackOptions:
    """The options of ``facejax track`` (its flags, with their defaults), for callers other
    than the command line (``facejax fit VIDEO``, ``facejax run``'s track kind)."""

    video: str
    camera: str | None = None
    clip: str | None = None
    landmark_model: str | None = None
    landmarks: str | None = None
    import_tracks: str | None = None
    correspondence: str | None = None
    fov: float = DEFAULT_FOV
    level: int | None = None
    mesh: str | None = None
    landmarks_3d: str | None = None
    units: str | None = None
    skin_points: int = 80
    window: int = 21
    no_shape_prior: bool = False
    init: str = "auto"

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> TrackOptions:
        return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})


# ----------------------------------------------------------------------------- inputs


def _file(opt: str, path) -> Path:
    p = Path(path)
    if not p.exists():
        raise FacejaxError(f"{opt} {p}: no such file")
    if p.is_dir():
        raise FacejaxError(f"{opt} {p}: is a directory, expected a file")
    return p


MAX_VIDEO_PX = 8192


def check_video(video: Path) -> tuple[int, int, float, int | None]:
    """``(width, height, fps, frames)`` of a readable video of a size facejax tracks, else a
    one-line error (before any model is built)."""
    w, h, fps, n = probe_video(video)
    if not (32 <= w <= MAX_VIDEO_PX and 32 <= h <= MAX_VIDEO_PX):
        raise FacejaxError(f"{video}: frames of {w}x{h} pixels; expected 32-{MAX_VIDEO_PX} on "
                           "each side")
    return w, h, fps, n


def _face_spec(args, clip) -> dict:
    if args.mesh is not None and args.landmarks_3d is None:
        raise FacejaxError("--mesh needs --landmarks-3d (its landmark JSON)")
    if args.landmarks_3d is not None and args.mesh is None:
        raise FacejaxError("--landmarks-3d belongs to --mesh: give both")
    level = args.level
    if args.mesh is None and level is None and clip is not None and clip.face:
        spec = clip.face
        if "level" in spec:
            level = spec["level"]
        elif "mesh" in spec:
            return face_spec(argparse.Namespace(mesh=spec["mesh"], landmarks=spec.get(
                "landmarks"), level=None, units=spec.get("units")))
    if args.mesh is None and level is None:
        level = FIT_LEVEL  # the face `facejax fit` fits on: one reduced basis for both
    ns = argparse.Namespace(mesh=args.mesh, landmarks=args.landmarks_3d, level=level,
                            units=args.units)
    return face_spec(ns)


def check_inputs(args: TrackOptions):
    """Validated inputs: video path, clip meta, camera (+ source), face spec, init mode."""
    video = Path(args.video)
    check_video(video)
    modes = [m for m, v in (("--import-tracks", args.import_tracks),
                            ("--landmarks", args.landmarks),
                            ("--landmark-model", args.landmark_model)) if v is not None]
    if len(modes) > 1:
        raise FacejaxError(f"{' and '.join(modes)} are alternative initialisations: give one")
    if args.correspondence is not None and args.import_tracks is None:
        raise FacejaxError("--correspondence maps imported points: give it with --import-tracks")
    if not (math.isfinite(args.fov) and 1.0 <= args.fov <= 170.0):
        raise FacejaxError(f"--fov must be in 1-170 degrees, got {args.fov}")
    if args.window < 5 or args.window % 2 == 0 or args.window > 61:
        raise FacejaxError(f"--window must be an odd number of pixels in 5-61, got {args.window}")
    if not 0 <= args.skin_points <= 400:
        raise FacejaxError(f"--skin-points must be in 0-400, got {args.skin_points}")
    clip_path = Path(args.clip) if args.clip else video.parent / "clip.json"
    if args.clip:
        _file("--clip", clip_path)
    clip = io.read_clip_json(clip_path) if clip_path.is_file() else None
    cam_path = Path(args.camera) if args.camera else video.parent / "camera.json"
    if args.camera:
        _file("--camera", cam_path)
    camera = io.read_camera_json(cam_path) if cam_path.is_file() else None
    cam_source = None if camera is None else ("--camera" if args.camera else "camera.json")
    for opt, v in (("--landmarks", args.landmarks), ("--landmark-model", args.landmark_model),
                   ("--import-tracks", args.import_tracks),
                   ("--correspondence", args.correspondence)):
        if v is not None:
            _file(opt, v)
    if modes:
        mode = modes[0]
    elif args.init == "haar" or args.init == "detector":
        mode = args.init
    elif camera is not None:
        mode = "camera"
    else:
        mode = "detector"
    if mode == "detector" and first_face(iter_video(video)) is None:
        raise FacejaxError(f"{video}: no face found in any of its frames (the 68-point "
                           "detector looks for a frontal or turned face)")
    return video, clip, clip_path, camera, cam_source, _face_spec(args, clip), mode


def _frame_count(video: Path) -> int | None:
    cap = cv2.VideoCapture(str(video))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    finally:
        cap.release()
    return n if n > 0 else None


# ----------------------------------------------------------------------------- command


def _neutral_face(face, path: Path):
    """The face with the clip's neutral skin (``face_neutral.ply`` written by ``facejax synth``:
    the rest state under gravity) when the clip folder has one, else unchanged."""
    if not path.is_file():
        return face

    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as err:  # trimesh raises many types on a corrupt file
        raise FacejaxError(f"{path}: cannot read the neutral face mesh ({err})") from None
    v = np.asarray(mesh.vertices, np.float64)
    if v.shape != face.vertices.shape or not np.all(np.isfinite(v)):
        raise FacejaxError(f"{path}: expected {face.nvert} finite vertices of this face, got "
                           f"{v.shape[0]}")
    return face.replace(vertices=v)


def cmd_track(args) -> int:

    opts = TrackOptions.from_args(args)
    inputs = check_inputs(opts)
    out = Path(args.out)
    check_out(out, "track", args.force)
    console = Console(stderr=True)
    with progress(console) as prog, results_folder(out, "track", args.force) as tmp:
        meta = track_into(tmp, opts, inputs, prog)
    console.print(_summary_table(meta))
    print(f"results: {out}")
    return 0


def track_into(folder: Path, args: TrackOptions, inputs=None, prog=None, settings=None) -> dict:
    """Track ``args.video`` (the :class:`TrackOptions` of ``facejax track``) and write the
    results files into ``folder`` (which must exist); returns the ``features.json`` dict.
    ``settings``: the :class:`~facejax.vision.track.TrackerSettings` (default: the tracker's,
    with ``args.window``); ``inputs``: :func:`check_inputs` of ``args`` (computed when None);
    ``prog``: a rich ``Progress`` for the stages (none when None)."""
    prog = NullProgress() if prog is None else prog
    t_start = time.perf_counter()
    video, clip, clip_path, camera, cam_source, spec, mode = inputs or check_inputs(args)
    tmp = Path(folder)
    timings: dict[str, float] = {}
    settings = T.TrackerSettings(window_size=args.window) if settings is None else settings

    task = prog.add_task("loading the face model", total=None)
    t = time.perf_counter()
    face = face_mesh(spec)
    if clip is not None:
        face = _neutral_face(face, clip_path.parent / "face_neutral.ply")
        lv = clip.landmark_vertices
        if lv.max() >= face.nvert:
            raise FacejaxError(f"{clip_path}: landmark_vertices reach vertex {lv.max()}, but "
                               f"the face has {face.nvert} vertices (pass the clip's --level "
                               "or --mesh)")
    else:
        lv = P.default_landmark_vertices(face, args.skin_points) if args.skin_points else \
            face.ibug68
    timings["face_s"] = time.perf_counter() - t
    prog.update(task, total=1, completed=1)

    fps = video_fps(video)
    frames = iter_video(video)
    frame0 = next(frames)  # FacejaxError here for a missing, corrupt or empty video
    h, w = frame0.shape[:2]
    if clip is not None and (clip.width, clip.height) != (w, h):
        raise FacejaxError(f"{clip_path}: is for {clip.width}x{clip.height} frames but "
                           f"{video} is {w}x{h}")
    if fps <= 0 and clip is not None:
        fps = clip.fps
    cam = camera if camera is not None else P.nominal_camera(w, h, args.fov)
    if camera is not None and (camera.width, camera.height) != (w, h):
        raise FacejaxError(f"{cam_source}: the camera is for {camera.width}x{camera.height} "
                           f"images but {video} is {w}x{h}")
    cam_desc = cam_source or f"nominal (frontal, {args.fov:g} deg horizontal field of view)"
    nframe = _frame_count(video)

    task = prog.add_task("placing points on frame 0", total=None)
    t = time.perf_counter()
    if mode == "--import-tracks":
        tracks = _import(args, face, w, h, fps, nframe)
    elif mode == "detector":
        prog.update(task, total=1, completed=1)
        task = prog.add_task(f"tracking {len(lv)} points (68-point detector + flow)",
                             total=nframe)

        def every_frame():
            yield frame0
            yield from frames

        tracks = follow_video(every_frame(), face, cam, lv, tracker_settings=settings,
                              fps=fps, where=str(video),
                              progress=lambda k: prog.update(task, completed=k + 1))
        prog.update(task, total=tracks.nframe, completed=tracks.nframe)
        timings["track_s"] = tracks.info["track_s"]
    else:
        if mode == "camera":
            pose0 = None if clip is None else clip.head_pose0
            points = VI.init_from_camera(frame0, face, cam, lv, pose0, settings)
        elif mode == "--landmarks":
            uv68 = io.read_landmarks_2d(args.landmarks)
            points = VI.init_from_landmarks(frame0, uv68, face, cam, lv, settings,
                                            source=str(args.landmarks))
        elif mode == "--landmark-model":
            points = VI.init_from_facemark(frame0, args.landmark_model, face, cam, lv,
                                           settings=settings, source=str(video))
        else:
            points = VI.init_from_box(frame0, face, cam, lv, settings=settings,
                                      source=str(video))
        timings["init_s"] = time.perf_counter() - t
        prog.update(task, total=1, completed=1)
        geometry = P.face_geometry(face, points.ids, points.vertices, cam,
                                   camera_known=camera is not None)
        if not args.no_shape_prior:
            t = time.perf_counter()
            geometry = dataclasses.replace(geometry, shape=_shape_prior(spec, geometry.points,
                                                                        prog))
            timings["shape_prior_s"] = time.perf_counter() - t
        task = prog.add_task(f"tracking {points.npoint} points", total=nframe)

        def all_frames():
            yield frame0
            yield from frames

        tracks = T.track_frames(all_frames(), points, geometry, settings, fps, str(video),
                                progress=lambda k: prog.update(task, completed=k + 1))
        prog.update(task, total=tracks.nframe, completed=tracks.nframe)
        timings["track_s"] = tracks.info["track_s"]
    if mode == "--import-tracks":
        timings["import_s"] = time.perf_counter() - t
        prog.update(task, total=1, completed=1)
        task = prog.add_task("head pose", total=tracks.nframe)
        geometry = P.face_geometry(face, tracks.ids, tracks.vertices, cam,
                                   camera_known=camera is not None)
        poses, rms = track_head_pose(tracks.uv, geometry.points, cam, tracks.confidence,
                                     geometry.rigid, progress=lambda: prog.advance(task))
        tracks = dataclasses.replace(tracks, head_pose=poses, pose_rms=rms)

    summary = _summary(tracks, settings)
    with_face = np.flatnonzero((tracks.confidence > 0).any(1))
    without_face = [int(k) for k in np.flatnonzero(~(tracks.confidence > 0).any(1))]
    if len(with_face) == 0:
        raise FacejaxError(f"{video}: no face in any of its {tracks.nframe} frames")
    t = time.perf_counter()
    io.write_features_csv(tmp / "features.csv", tracks.uv, tracks.confidence, tracks.ids)
    io.write_head_pose_csv(tmp / "head_pose.csv", tracks.head_pose[with_face], with_face)
    _plot_confidence(tmp / "confidence.png", tracks, settings, video)
    task = prog.add_task("writing overlay.mp4", total=tracks.nframe)
    _write_overlay(tmp / "overlay.mp4", video, tracks, fps,
                   lambda: prog.advance(task))
    timings["write_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start
    meta = {
        "command": "facejax track",
        "scheme": tracks.scheme,
        "video": str(video),
        "image_size": [tracks.width, tracks.height],
        "width": tracks.width,
        "height": tracks.height,
        "fps": tracks.fps,
        "frames": tracks.nframe,
        "frames_without_face": without_face,
        "points": tracks.npoint,
        "point_ids": [int(i) for i in tracks.ids],
        "landmark_vertices": [int(v) for v in tracks.vertices],
        "names": None if tracks.names is None else list(tracks.names),
        "init": {"method": tracks.method, **_jsonable(tracks.info)},
        "tracker": tracks.settings,
        "camera": camera_to_json(cam),
        "camera_source": cam_desc,
        "head_pose_convention": "x_world = R(r) x_face + t (facejax.render.camera."
                                "head_pose_transform), r axis-angle rad, t m",
        "face": spec,
        "shape_prior": None if mode in ("--import-tracks", "detector") or args.no_shape_prior
        else
        {"model": {"level": 0} if "level" in spec else spec,
         "about": "points whose match fails are predicted from the face model's shape space "
                  "fitted to the tracked points (facejax.vision.shape)"},
        "clip": None if clip is None else str(clip_path),
        "summary": summary,
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
        "files": ["config.json", "confidence.png", "features.csv", "features.json",
                  "head_pose.csv", "overlay.mp4"],
    }

    write_json(tmp / "features.json", meta)
    write_json(tmp / "config.json", _config(args, spec, mode, cam_desc, settings))
    return meta




def _shape_prior(spec: dict, points, prog):
    """The face model's shape space at the tracked points (:mod:`facejax.vision.shape`).
    The generic face's comes from its level-0 model at every level (interpolated on the skin:
    one cached basis serves them all); an imported face's from its own model."""
    b = build({"level": 0} if "level" in spec else spec)
    task = prog.add_task("reduced basis of the shape prior (cached after the first run)",
                         total=None)
    rb = reduced_basis(b, lambda: prog.advance(task))
    prog.update(task, total=1, completed=1)
    return shape_model(b.face.faces, b.model, rb, points)


def _import(args, face, w, h, fps, nframe):
    table = io.read_tracks(args.import_tracks)
    vmap = None
    if args.correspondence is not None:
        vmap = io.read_correspondence(args.correspondence, face.nvert)
    if nframe is not None and table.nframe > nframe + 1:
        raise FacejaxError(f"{args.import_tracks}: has frames up to {table.nframe - 1}, but the "
                           f"video has {nframe} frames")
    return tracks_from_table(table, face, vmap, w, h, fps, nframe)


def _jsonable(d):
    if isinstance(d, dict):
        return {str(k): _jsonable(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_jsonable(v) for v in d]
    if isinstance(d, np.ndarray):
        return _jsonable(d.tolist())
    if isinstance(d, np.generic):
        return d.item()
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d


def _summary(tracks, settings) -> dict:
    c = tracks.confidence
    thr = settings.min_confidence
    ok = c >= thr
    pose = tracks.head_pose
    solved = np.isfinite(pose).all(1) if pose is not None else np.zeros(tracks.nframe, bool)
    rms = tracks.pose_rms
    deg = np.degrees(pose[solved, :3]) if solved.any() else np.zeros((0, 3))
    return {
        "mean_confidence": float(c.mean()),
        "tracked_fraction": float(ok.mean()),
        "tracked_fraction_final_frame": float(ok[-1].mean()),
        "lost_threshold": thr,
        "min_tracked_in_a_frame": int(ok.sum(1).min()),
        "head_pose_solved_frames": int(solved.sum()),
        "head_pose_rms_px_median": (float(np.nanmedian(rms)) if rms is not None
                                    and np.isfinite(rms).any() else None),
        "head_rotation_deg_range": ([[float(v) for v in deg.min(0)], [float(v) for v in
                                                                      deg.max(0)]]
                                    if len(deg) else None),
        "track_fps": tracks.info.get("track_fps"),
    }


def _config(args, spec, mode, cam_desc, settings) -> dict:
    return {
        "command": "facejax track",
        "video": str(args.video),
        "init": mode,
        "camera": cam_desc,
        "clip": args.clip,
        "landmark_model": args.landmark_model,
        "landmarks": args.landmarks,
        "import_tracks": args.import_tracks,
        "correspondence": args.correspondence,
        "fov_deg": args.fov,
        "face": spec,
        "skin_points": args.skin_points,
        "shape_prior": not args.no_shape_prior,
        "tracker": settings.to_json(),
        "facejax": __version__,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


# ----------------------------------------------------------------------------- outputs


def confidence_colors(conf):
    """(n, 3) uint8 RGB for confidences in [0, 1]: red (0) → yellow (0.5) → green (1)."""
    c = np.clip(np.asarray(conf, float), 0, 1)
    r = np.where(c < 0.5, 1.0, 2.0 * (1.0 - c))
    g = np.where(c < 0.5, 2.0 * c, 1.0)
    return (np.stack([r, g, np.zeros_like(c)], 1) * 230 + 10).astype(np.uint8)


def overlay_frame(frame, uv, conf, text: str | None = None, radius: int = 2):
    """A copy of ``frame`` with points ``uv`` (n, 2) coloured by confidence ``conf`` (n,)."""
    img = np.ascontiguousarray(np.array(frame, dtype=np.uint8, copy=True))
    col = confidence_colors(conf)
    ok = np.isfinite(uv).all(1)
    for i in np.flatnonzero(ok):
        c = (int(round(uv[i, 0] * 16)), int(round(uv[i, 1] * 16)))
        cv2.circle(img, c, radius * 16 + 8, (0, 0, 0), -1, cv2.LINE_AA, 4)
        cv2.circle(img, c, radius * 16, tuple(int(x) for x in col[i]), -1, cv2.LINE_AA, 4)
    if text:
        font = cv2.FONT_HERSHEY_SIMPLEX
        (tw, th), base = cv2.getTextSize(text, font, 0.45, 1)
        cv2.rectangle(img, (4, 4), (12 + tw, 12 + th + base), (0, 0, 0), -1)
        cv2.putText(img, text, (8, 8 + th), font, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _write_overlay(path: Path, video: Path, tracks, fps: float, tick) -> None:
    thr = tracks.settings.get("min_confidence", 0.2) if tracks.settings else 0.2
    pose = tracks.head_pose

    def frames():
        for k, frame in enumerate(iter_video(video)):
            if k >= tracks.nframe:
                break
            n_ok = int((tracks.confidence[k] >= thr).sum())
            text = f"frame {k}  tracked {n_ok}/{tracks.npoint}"
            if pose is not None and np.isfinite(pose[k]).all():
                rx, ry, rz = np.degrees(pose[k, :3])
                text += f"  head r = ({rx:+.1f}, {ry:+.1f}, {rz:+.1f}) deg"
            yield overlay_frame(frame, tracks.uv[k], tracks.confidence[k], text)
            tick()

    write_video(path, frames(), fps=fps if fps > 0 else 30.0)


def _plot_confidence(path: Path, tracks, settings, video) -> None:
    plt = pyplot()

    c = tracks.confidence
    T = tracks.nframe
    t = np.arange(T) / tracks.fps if tracks.fps > 0 else np.arange(T)
    xlabel = "time (s)" if tracks.fps > 0 else "frame"
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 7.5), height_ratios=[1, 1.3],
                                  layout="constrained")
    ids = np.asarray(tracks.ids)
    groups = []
    if tracks.scheme != "named":
        groups = [(label, np.isin(ids, list(r))) for label, r in GROUPS]
        groups.append((f"skin points ({int((ids >= 68).sum())})", ids >= 68))
    groups = [(label, m) for label, m in groups if m.any()] or [("all points", ids >= 0)]
    colors = plt.get_cmap("tab10")
    for j, (label, m) in enumerate(groups):
        ax.plot(t, c[:, m].mean(1), lw=1.6, color=colors(j), label=label)
    thr = settings.min_confidence
    ax.plot(t, (c >= thr).mean(1), "k--", lw=1.4,
            label=f"fraction tracked (confidence >= {thr:g})")
    ax.set_ylim(-0.02, 1.05)
    ax.set_xlim(t[0], max(t[-1], t[0] + 1e-9))
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mean confidence")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2, loc="lower left")
    ax.set_title(f"Tracking confidence: {Path(str(video)).name}, {tracks.npoint} points, "
                 f"{T} frames, init {tracks.method}", fontsize=11)
    im = ax2.imshow(c.T, aspect="auto", origin="lower", cmap="RdYlGn", vmin=0, vmax=1,
                    interpolation="nearest", extent=(t[0], t[-1] if T > 1 else t[0] + 1,
                                                     -0.5, tracks.npoint - 0.5))
    ax2.set_xlabel(xlabel)
    ax2.set_ylabel("point (row index; ids 0-67 iBUG-68, then skin)")
    if tracks.scheme != "named" and (ids >= 68).any() and (ids < 68).any():
        ax2.axhline(int((ids < 68).sum()) - 0.5, color="k", lw=0.8)
    cb = fig.colorbar(im, ax=ax2, shrink=0.9)
    cb.set_label("confidence")
    ax2.set_title("confidence per point and frame", fontsize=10)
    fig.savefig(path, dpi=110, facecolor="white")
    plt.close(fig)


def _summary_table(meta: dict):
    s = meta["summary"]
    t = Table(title=f"facejax track: {Path(meta['video']).name}", show_header=False)
    t.add_column(style="bold")
    t.add_column(justify="right")
    t.add_row("frames / points", f"{meta['frames']} / {meta['points']}")
    t.add_row("image / fps", f"{meta['width']}x{meta['height']} / {meta['fps']:.3g}")
    t.add_row("initialisation", meta["init"]["method"])
    t.add_row("camera", meta["camera_source"])
    t.add_row("mean confidence", f"{s['mean_confidence']:.3f}")
    t.add_row("tracked (all frames / last frame)",
              f"{100 * s['tracked_fraction']:.1f} % / "
              f"{100 * s['tracked_fraction_final_frame']:.1f} %")
    t.add_row("head pose solved", f"{s['head_pose_solved_frames']} of {meta['frames']} frames")
    if s["head_pose_rms_px_median"] is not None:
        t.add_row("head pose reprojection RMS (median)", f"{s['head_pose_rms_px_median']:.2f} px")
    if s.get("track_fps"):
        t.add_row("tracking speed", f"{s['track_fps']:.1f} frames/s")
    t.add_row("total time", f"{meta['timings_s'].get('total_s', 0):.1f} s")
    return t
