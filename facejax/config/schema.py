"""The config sections: one frozen dataclass per table, each validating itself, and the whole
``Config`` (see :mod:`facejax.config` for the reference)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

from facejax.config.choices import (
    ACTIVATIONS,
    COMMANDS,
    COMPARE_CONDITIONS,
    COMPARE_METHODS,
    DEFAULT_LEVEL,
    EXPRESSIONS,
    FIT_METHODS,
    FIT_SOLVERS,
    HEAD_MOTIONS,
    HESSIANS,
    INTEGRATORS,
    MAX_LEVEL,
    MESH_FORMATS,
    MIN_LEVEL,
    NECK_CURVES,
    SAMPLERS,
    SCHEDULES,
    TRACKING_INITS,
    UNITS,
)
from facejax.config.fields import (
    FRACTION,
    NONNEGATIVE,
    POSITIVE,
    SEED,
    UNIT,
    ConfigError,
    Interval,
    Section,
    _Bad,
    _convert,
    _f,
    _fields,
    _name,
    _plain,
    _show,
    _suggest,
    _unrecorded,
    _without_recording,
    describe,
)
from facejax.errors import FacejaxError


@dataclasses.dataclass(frozen=True)
class ExperimentConfig(Section):
    """What `facejax run` runs, and the inputs shared by the face commands."""

    SECTION: ClassVar[str] = "experiment"
    command: Literal[COMMANDS] | None = _f(None, "|".join(COMMANDS))
    description: str = _f("", "free text, copied into the results")
    seed: int = _f(0, "random seed of the run (noise, sampling)", SEED)
    expression: Literal[EXPRESSIONS] | None = _f(
        None, "preset expression (neutral, happiness, ...); not with timeline")
    timeline: str | None = _f(None, "keyframe timeline TOML file; not with expression", path=True)
    input: str | None = _f(None, "input video, features folder or file (track, fit)", path=True)

    def _check(self):
        if self.expression is not None and self.timeline is not None:
            self._bad("timeline", "no timeline when experiment.expression is given")


@dataclasses.dataclass(frozen=True)
class FaceConfig(Section):
    """The face: the bundled generic face at a Loop level, or an imported mesh."""

    SECTION: ClassVar[str] = "face"
    level: int = _f(DEFAULT_LEVEL, f"Loop level of the generic face, {MIN_LEVEL}-{MAX_LEVEL} "
                                   "(unused with mesh)", Interval(MIN_LEVEL, MAX_LEVEL))
    mesh: str | None = _f(None, "imported face mesh (OBJ, PLY, STL, GLB, glTF, OFF)", path=True)
    landmarks: str | None = _f(None, "landmark JSON of the imported mesh (needed with mesh)",
                               path=True)
    units: Literal[UNITS] | None = _f(
        None, "length unit of mesh: m, cm or mm (none: m, checked)")

    def _check(self):
        if self.mesh is not None and self.landmarks is None:
            self._bad("landmarks", "a landmark file when face.mesh is given")
        if self.mesh is None and self.landmarks is not None:
            self._bad("landmarks", "no landmark file without face.mesh")
        if self.mesh is None and self.units is not None:
            self._bad("units", "no units without face.mesh")

    def spec(self) -> dict:
        """``{"level": N}`` or ``{"mesh", "landmarks", "units"}`` as
        :func:`facejax.app.commands.face.face_spec` returns (paths as written)."""
        if self.mesh is None:
            return {"level": self.level}
        return {"mesh": self.mesh, "landmarks": self.landmarks, "units": self.units}


@dataclasses.dataclass(frozen=True)
class TissueConfig(Section):
    """Soft-tissue lattice (facejax.tissue.lattice.TissueParams), SI units."""

    SECTION: ClassVar[str] = "tissue"
    layer_fractions: tuple[float, float] = _f((0.25, 0.65), "depth of node surfaces 1, 2 / "
                                                            "thickness", FRACTION)
    layer_modulus: tuple[float, float, float] = _f(
        (3.5e4, 1.0e4, 4.0e3), "Young's moduli of dermis, fat, muscle, Pa", POSITIVE)
    volume_modulus_ratio: float = _f(1.0, "volume-preservation modulus / layer modulus",
                                     NONNEGATIVE)
    biphasic_strain: float = _f(0.2, "strain where skin stiffens", POSITIVE)
    biphasic_ratio: float = _f(5.0, "stiffness past the threshold / small-strain", POSITIVE)
    biphasic_width: float = _f(0.02, "strain width of the smooth transition", POSITIVE)
    damping_time: float = _f(2.0e-4, "spring damping gamma = damping_time * k, s", NONNEGATIVE)
    mass_damping: float = _f(60.0, "drag -mass_damping * m * v on free nodes, 1/s", NONNEGATIVE)
    density: float = _f(1100.0, "tissue density, kg/m^3", POSITIVE)
    langer_anisotropy: float = _f(0.5, "Langer's-line springs are (1 + this) stiffer",
                                  NONNEGATIVE)
    contact_stiffness_ratio: float = _f(50.0, "skull-contact penalty / local column stiffness",
                                        POSITIVE)
    gravity: tuple[float, float, float] = _f((0.0, -9.81, 0.0),
                                             "gravity in the face frame, m/s^2")

    def _check(self):
        a, b = self.layer_fractions
        if not a < b:
            self._bad("layer_fractions", "2 increasing fractions in (0, 1)")


@dataclasses.dataclass(frozen=True)
class IntegratorConfig(Section):
    """Time integration and the quasi-static solve (facejax.face.integrate)."""

    SECTION: ClassVar[str] = "integrator"
    kind: Literal[INTEGRATORS] = _f(
        "implicit", "explicit, implicit (backward Euler) or reduced (subspace)")
    substeps: int = _f(1, "steps per frame (explicit: at least the stable count)",
                       Interval(1, 10**6))
    dtype: Literal["float32", "float64"] = _f("float32", "float precision of the simulation")
    newton_steps: int = _f(3, "implicit: Newton iterations per step", Interval(1, 1000))
    tol: float = _f(1e-8, "implicit: Newton update tolerance, m", POSITIVE)
    cg_rtol: float = _f(1e-2, "implicit: relative CG tolerance", FRACTION)
    cg_max_steps: int = _f(60, "implicit: CG iterations per Newton step", Interval(1, 10**6))
    hessian: Literal[HESSIANS] = _f(
        "assembled", "Newton matrix: assembled (block-sparse) or autodiff")
    reduced_iterations: int = _f(1, "reduced: Newton iterations per step", Interval(1, 1000))
    equilibrium_newton_steps: int = _f(20, "equilibrium: Newton iterations", Interval(1, 1000))
    equilibrium_tol: float = _f(1e-9, "equilibrium: Newton update tolerance, m", POSITIVE)
    equilibrium_cg_rtol: float = _f(1e-5, "equilibrium: relative CG tolerance", FRACTION)
    equilibrium_cg_max_steps: int = _f(500, "equilibrium: CG iterations per Newton step",
                                       Interval(1, 10**6))


@dataclasses.dataclass(frozen=True)
class MusclesConfig(Section):
    """Facial muscles: strength and activation dynamics (facejax.muscles).

    The force-length curve is DeGroote-Fregly's: the muscle energy is its integral."""

    SECTION: ClassVar[str] = "muscles"
    tau_act: float = _f(0.015, "activation time constant, s", POSITIVE)
    tau_deact: float = _f(0.05, "deactivation time constant, s", POSITIVE)
    fmax_scale: float = _f(1.0, "multiplies every muscle's maximal force", POSITIVE)


@dataclasses.dataclass(frozen=True)
class CameraConfig(Section):
    """Pinhole camera on a sphere around the face (facejax.render.camera.orbit_camera)."""

    SECTION: ClassVar[str] = "camera"
    width: int = _f(480, "image width, px", Interval(1, 16384))
    height: int = _f(480, "image height, px", Interval(1, 16384))
    distance: float = _f(0.6, "distance from the target, m", POSITIVE)
    fov_deg: float = _f(30.0, "horizontal field of view, degrees", Interval(0.0, 180.0, False,
                                                                            False))
    azimuth_deg: float = _f(0.0, "0 in front of the face, +90 the subject's left, degrees")
    elevation_deg: float = _f(0.0, "positive above the face, degrees",
                              Interval(-89.9, 89.9, False, False))
    target: tuple[float, float, float] = _f((0.0, 0.0, 0.08), "point looked at, face frame, m")
    file: str | None = _f(None, "camera.json to use instead (intrinsics and extrinsics)",
                          path=True)


@dataclasses.dataclass(frozen=True)
class VideoConfig(Section):
    """Frames, rendering and synthetic-clip options (simulate, synth, demo)."""

    SECTION: ClassVar[str] = "video"
    fps: float = _f(30.0, "frames per second of the rollout and the video",
                    Interval(0.0, 1000.0, False))
    duration: float = _f(1.0, "simulated time, s", Interval(0.0, 86400.0, False))
    fourcc: str = _f("mp4v", "OpenCV codec of the MP4 files")
    supersample: int = _f(2, "render at this many times the size per axis (anti-aliasing)",
                          Interval(1, 8))
    overlay_landmarks: bool = _f(False, "draw the landmarks on the frames")
    noise_sigma: float = _f(0.0, "synth: Gaussian image noise, intensity in [0, 1]", UNIT)
    head_motion: Literal[HEAD_MOTIONS] = _f(
        "none", "synth: rigid head motion: none, nod, shake, turn, random")
    head_rotation_deg: float = _f(0.0, "synth: amplitude of rigid head rotation, degrees",
                                  Interval(0.0, 90.0, True, False))
    head_translation_m: float = _f(0.0, "synth: amplitude of rigid head translation, m",
                                   Interval(0.0, 1.0))

    def _check(self):
        if len(self.fourcc) != 4:
            self._bad("fourcc", "a 4-character codec name")
        if round(self.duration * self.fps) < 1:
            self._bad("duration", f"at least one frame (>= {1 / self.fps:.3g} s at video.fps)")
        if self.head_translation_m > 0 and self.head_motion != "random":
            self._bad("head_translation_m", "0 unless video.head_motion = 'random'")


@dataclasses.dataclass(frozen=True)
class TrackingConfig(Section):
    """Feature tracking from video: pyramidal Lucas-Kanade (facejax track)."""

    SECTION: ClassVar[str] = "tracking"
    init: Literal[TRACKING_INITS] = _f(
        "auto", "auto (camera.json beside the video, else detector), camera, detector, haar, "
        "facemark, file")
    window_size: int = _f(21, "template window side, odd px", Interval(3, 255))
    pyramid_levels: int = _f(3, "LK pyramid levels above the image", Interval(0, 6))
    max_iterations: int = _f(30, "LK iterations per level", Interval(1, 1000))
    epsilon: float = _f(0.01, "LK convergence threshold, px", POSITIVE)
    fb_threshold_px: float = _f(2.0, "forward-backward error above which the flow fails, px",
                                POSITIVE)
    shading_px: float = _f(4.0, "templates match the frame less its blur this wide, px (0: off)",
                           NONNEGATIVE)
    min_confidence: float = _f(0.2, "a point below this confidence counts as lost", UNIT)
    reinit: bool = _f(True, "re-acquire lost points (else they stay at confidence 0)")
    extra_points: int = _f(80, "skin points spread beyond the 68 landmarks and the muscles' own",
                           Interval(0, 100_000))
    shape_prior: bool = _f(True, "predict failed points by the model's shape space")
    landmark_model: str | None = _f(None, "OpenCV Facemark model file (init = facemark)",
                                    path=True)
    landmarks_file: str | None = _f(None, "first-frame landmark file (init = file)", path=True)


    def _check(self):
        if self.init == "facemark" and self.landmark_model is None:
            self._bad("landmark_model", "a Facemark model file when tracking.init = 'facemark'")
        if self.init == "file" and self.landmarks_file is None:
            self._bad("landmarks_file", "a landmark file when tracking.init = 'file'")


@dataclasses.dataclass(frozen=True)
class FitConfig(Section):
    """Inverse fitting of controls to features (facejax fit)."""

    SECTION: ClassVar[str] = "fit"
    mode: Literal["frame", "sequence"] = _f(
        "frame", "frame (quasi-static per frame) or sequence (dynamic)")
    method: Literal[FIT_METHODS] = _f(
        "gradient", "gradient, transducer or hybrid (network, then gradient)")
    solver: Literal[FIT_SOLVERS] = _f(
        "box_gauss_newton", "box_gauss_newton, levenberg_marquardt, lbfgsb, ...")
    max_steps: int = _f(8, "solver iterations per frame", Interval(1, 10**6))
    sequence_steps: int = _f(8, "sequence mode: Gauss–Newton steps over the whole clip",
                             Interval(1, 10**6))
    tol: float = _f(1e-5, "solver tolerance (relative)", POSITIVE)
    step_tol: float = _f(1e-3, "box_gauss_newton: stop after a full step below this",
                         POSITIVE)
    kkt_tol: float = _f(0.2, "converged: projected gradient below (px² per unit)",
                        POSITIVE)
    l2_weight: float = _f(1e-3, "L2 regularisation of the activations", NONNEGATIVE)
    sparsity_weight: float = _f(1e-3, "sparsity (L1-like) regularisation of the activations",
                                NONNEGATIVE)
    symmetry_weight: float = _f(0.0, "left/right symmetry prior", NONNEGATIVE)
    temporal_weight: float = _f(1e-2, "temporal smoothness between frames", NONNEGATIVE)
    pose: Literal["joint", "given"] = _f(
        "joint", "head pose: joint (estimated) or given (head_pose.csv)")
    warm_start: bool = _f(True, "start each frame from the previous frame's solution")
    batch_frames: int = _f(1, "frames solved together with vmap", Interval(1, 1 << 16))
    window_average: bool = _f(True, "tracked points as the tracker's window averages")
    robust_px: float = _f(1.0, "pseudo-Huber scale of the reprojection error, px (0: off)",
                          NONNEGATIVE)
    level: int | None = _f(None, "Loop level used inside the fit (none: face.level)",
                           Interval(MIN_LEVEL, MAX_LEVEL))
    transducer: str | None = _f(None, "trained transducer folder (method transducer, hybrid)",
                                path=True)


@dataclasses.dataclass(frozen=True)
class TransducerConfig(Section):
    """The learned baseline: an MLP from features to controls (facejax transducer)."""

    SECTION: ClassVar[str] = "transducer"
    hidden: tuple[int, ...] = _f((256, 256), "hidden layer widths", Interval(1, 1 << 16))
    activation: Literal[ACTIVATIONS] = _f(
        "gelu", "hidden activation: relu, gelu, tanh, swish")
    learning_rate: float = _f(1e-3, "Adam peak learning rate", Interval(0.0, 1.0, False))
    schedule: Literal[SCHEDULES] = _f(
        "cosine", "learning-rate schedule: constant, cosine, exponential, ...")
    weight_decay: float = _f(0.0, "decoupled weight decay (AdamW when > 0)", NONNEGATIVE)
    epochs: int = _f(200, "maximal training epochs", Interval(1, 10**6))
    batch_size: int = _f(256, "samples per step", Interval(1, 1 << 20))
    patience: int = _f(20, "early stopping: epochs without validation improvement",
                       Interval(1, 10**6))
    validation_fraction: float = _f(0.1, "share of the samples held out for validation",
                                    FRACTION)
    seed: int = _f(0, "seed of sampling, initialisation and shuffling", SEED)
    samples: int = _f(20000, "training samples generated by the simulator", Interval(1, 10**9))
    vmap_width: int = _f(0, "equilibria vmapped together (0: 1 on CPU, 64 on GPU/TPU)",
                         Interval(0, 1 << 16))
    sampler: Literal[SAMPLERS] = _f(
        "mixed", "control sampler: mixed, au, uniform, expressions")
    pose_range_deg: float = _f(15.0, "head-pose range of the samples, degrees",
                               Interval(0.0, 90.0, True, False))
    feature_noise_px: float = _f(0.5, "feature noise added to the samples, px", NONNEGATIVE)
    dataset: str | None = _f(None, "existing .npz dataset to train on (none: generate)",
                             path=True)

    def _check(self):
        if len(self.hidden) > 32:
            self._bad("hidden", "at most 32 hidden layers")


@dataclasses.dataclass(frozen=True)
class CompareConfig(Section):
    """Transducer vs gradient vs hybrid (facejax.transducer.compare; the compare kind)."""

    SECTION: ClassVar[str] = "compare"
    frames: int = _f(12, "fitted frames per condition", Interval(1, 10**6))
    clips: int = _f(1, "clips the fitted frames are drawn from, per condition",
                    Interval(1, 10**4))
    samples: int = _f(48, "extra frames per condition scored by the transducer alone",
                      Interval(0, 10**7))
    steps: int = _f(3, "frames per keyframe segment of the test clips", Interval(1, 10**4))
    conditions: tuple[Literal[COMPARE_CONDITIONS], ...] = _f(
        COMPARE_CONDITIONS, "conditions: in_distribution, unseen_au_pairs, other_face, ...")
    methods: tuple[Literal[FIT_METHODS], ...] = _f(
        COMPARE_METHODS, "methods compared: transducer, gradient, hybrid")

    def _check(self):
        if not self.conditions:
            self._bad("conditions", "at least one condition")
        if not self.methods:
            self._bad("methods", "at least one method")


@dataclasses.dataclass(frozen=True)
class NeckConfig(Section):
    """The neck (facejax neck): the [neck] table of configs/neck_*.toml."""

    SECTION: ClassVar[str] = "neck"
    duration: float = _f(1.0, "simulated time, s", POSITIVE)
    dt: float = _f(1e-3, "time step, s", Interval(0.0, 0.01, False, True))
    curves: Literal[NECK_CURVES] = _f("degroote", "Hill curves: degroote or mujoco")
    stiffness_scale: float = _f(1.0, "scales every joint spring", POSITIVE)
    tone: float = _f(0.0, "co-contraction level for tension control and fitting",
                     Interval(0.0, 1.0, True, False))
    target: tuple[float, float, float] | None = _f(
        None, "skull orientation to hold (flex, lat, axial), degrees")
    reflex: bool = _f(False, "add the stretch reflex around the target")
    impulse: float = _f(0.0, "flexion impulse at the skull at impulse_time, N s")
    impulse_time: float = _f(0.1, "time of the impulse, s", NONNEGATIVE)
    excitation: float = _f(0.0, "uniform constant excitation (ignored with target)", UNIT)
    fps: int = _f(30, "video frame rate", Interval(1, 10**6))
    dynamic: bool = _f(True, "fit: refine through the dynamics")
    maxiter: int = _f(60, "fit: iterations of the dynamic refinement", Interval(0, 10**6))

    def as_dict(self) -> dict:
        """The dict :func:`facejax.app.commands.neck.load_config` returns (``target`` a list or
        None)."""
        d = dataclasses.asdict(self)
        d["target"] = None if self.target is None else list(self.target)
        return d


@dataclasses.dataclass(frozen=True)
class OutputConfig(Section):
    """Results folders."""

    SECTION: ClassVar[str] = "output"
    dir: str | None = _f(None, "results folder (--out wins; none: the command's default)",
                         path=True)
    force: bool = _f(False, "replace an existing folder that is not a facejax result")
    video: bool = _f(True, "write MP4 videos")
    plots: bool = _f(True, "write PNG plots")
    contact_sheet: bool = _f(True, "write contact sheets")
    meshes: tuple[Literal[MESH_FORMATS], ...] = _f(
        ("obj", "glb"), "mesh formats written: obj, glb, ply")
    dpi: int = _f(130, "resolution of the plots, dots per inch", Interval(30, 1200))


SECTIONS: dict[str, type[Section]] = {
    cls.SECTION: cls
    for cls in (ExperimentConfig, FaceConfig, TissueConfig, IntegratorConfig, MusclesConfig,
                CameraConfig, VideoConfig, TrackingConfig, FitConfig, TransducerConfig,
                CompareConfig, NeckConfig, OutputConfig)
}

_DOTTED = tuple(f"{s}.{f.name}" for s, cls in SECTIONS.items() for f, _ in _fields(cls))
SWEEP_MODES = ("grid", "zip")
MAX_SWEEP_POINTS = 10_000


def _field_type(key: str):
    """``(field, type)`` of a dotted ``section.key``, or None when it names no config key."""
    section, dot, name = key.partition(".")
    if section not in SECTIONS or not dot:
        return None
    return next(((f, tp) for f, tp in _fields(SECTIONS[section]) if f.name == name), None)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A parameter sweep (facejax run): one sub-folder per point, summary.csv over them.

    ``axes`` pairs a dotted config key with the tuple of its values (each validated as that
    key); ``mode`` grid runs their cartesian product (the last key varying fastest), zip runs
    the lists in step (all the same length). No axes: no sweep.
    """

    SECTION: ClassVar[str] = "sweep"
    mode: Literal["grid", "zip"] = "grid"
    axes: tuple[tuple[str, tuple], ...] = ()

    def __post_init__(self):
        if not (isinstance(self.mode, str) and self.mode in SWEEP_MODES):
            raise ConfigError("sweep.mode", "one of " + ", ".join(SWEEP_MODES), _show(self.mode))
        if not isinstance(self.axes, tuple | list):
            raise ConfigError("sweep", "a table of dotted keys and lists", _show(self.axes))
        axes, seen = [], set()
        for item in self.axes:
            if not (isinstance(item, tuple | list) and len(item) == 2):
                raise ConfigError("sweep", "pairs (dotted key, values)", _show(item))
            key, values = item
            where = f"sweep.{_name(key)}"
            ft = _field_type(key) if isinstance(key, str) else None
            if ft is None:
                raise ConfigError(where, "a dotted config key such as 'video.fps' (section.key)",
                                  f"{_show(key)}{_suggest(key, _DOTTED)}")
            if key in seen:
                raise ConfigError(where, "each key once", "a repeated key")
            seen.add(key)
            f, tp = ft
            what = describe(tp, f.metadata["check"], f.metadata["path"])
            if not isinstance(values, list | tuple) or not values:
                raise ConfigError(where, f"a non-empty list of values, each {what}",
                                  _show(values))
            if any(v is None for v in values):
                raise ConfigError(where, f"a list of values, each {what} (TOML has no null)",
                                  _show(values))
            try:
                conv = tuple(_convert(v, tp, f.metadata["check"], f.metadata["path"])
                             for v in values)
            except _Bad as bad:
                raise ConfigError(where, f"a list of values, each {bad.expected or what}",
                                  _show(values)) from None
            axes.append((key, conv))
        object.__setattr__(self, "axes", tuple(axes))
        if self.mode == "zip" and len({len(v) for _, v in axes}) > 1:
            raise ConfigError("sweep", "lists of one length with mode = 'zip'",
                              ", ".join(f"{k}: {len(v)}" for k, v in axes))
        if self.npoint > MAX_SWEEP_POINTS:
            raise ConfigError("sweep", f"at most {MAX_SWEEP_POINTS} points", f"{self.npoint}")

    @property
    def npoint(self) -> int:
        """Points of the sweep (0 without axes)."""
        if not self.axes:
            return 0
        if self.mode == "zip":
            return len(self.axes[0][1])
        return math.prod(len(v) for _, v in self.axes)

    def points(self) -> list[dict[str, Any]]:
        """One ``{dotted key: value}`` override mapping per point, in run order."""
        keys = [k for k, _ in self.axes]
        lists = [v for _, v in self.axes]
        rows = zip(*lists, strict=True) if self.mode == "zip" else itertools.product(*lists)
        return [dict(zip(keys, row, strict=True)) for row in rows] if keys else []

    @classmethod
    def from_table(cls, table: Any) -> SweepConfig:
        """From a ``[sweep]`` table: ``mode`` and ``"section.key" = [values]`` (TOML's bare
        dotted keys, which nest as ``section = {key = [...]}``, are read the same way)."""
        if not isinstance(table, Mapping):
            raise ConfigError("sweep", "a table of dotted keys and lists", _show(table))
        mode, axes = "grid", []
        for key, value in table.items():
            if key == "mode":
                mode = value
            elif key in SECTIONS and isinstance(value, Mapping):
                axes += [(f"{key}.{k}" if isinstance(k, str) else k, v)
                         for k, v in value.items()]
            else:
                axes.append((key, value))
        return cls(mode=mode, axes=tuple(axes))

    def as_table(self) -> dict:
        """The ``[sweep]`` table of plain types (``from_table`` reads it back)."""
        return {"mode": self.mode, **{k: [_plain(v) for v in vs] for k, vs in self.axes}}


def _section(cls):
    return dataclasses.field(default_factory=cls)


@dataclasses.dataclass(frozen=True)
class Config:
    """The whole configuration: one frozen section per table (``cfg.fit.solver``), and the
    sweep."""

    experiment: ExperimentConfig = _section(ExperimentConfig)
    face: FaceConfig = _section(FaceConfig)
    tissue: TissueConfig = _section(TissueConfig)
    integrator: IntegratorConfig = _section(IntegratorConfig)
    muscles: MusclesConfig = _section(MusclesConfig)
    camera: CameraConfig = _section(CameraConfig)
    video: VideoConfig = _section(VideoConfig)
    tracking: TrackingConfig = _section(TrackingConfig)
    fit: FitConfig = _section(FitConfig)
    transducer: TransducerConfig = _section(TransducerConfig)
    compare: CompareConfig = _section(CompareConfig)
    neck: NeckConfig = _section(NeckConfig)
    output: OutputConfig = _section(OutputConfig)
    sweep: SweepConfig = _section(SweepConfig)

    @_without_recording
    def __post_init__(self):
        for name, cls in (*SECTIONS.items(), ("sweep", SweepConfig)):
            value = getattr(self, name)
            if not isinstance(value, cls):
                raise ConfigError(name, f"a {cls.__name__}", _show(value))


def _unknown_section(source: str, where: Any, section: Any) -> FacejaxError:
    return FacejaxError(
        f"{source}:{_name(where)}: expected a section ({', '.join((*SECTIONS, 'sweep'))}), got "
        f"unknown section {_show(section)}{_suggest(section, (*SECTIONS, 'sweep'))}")


def unread_keys(cfg: Config, reads: set[str], always: tuple[str, ...] = ()) -> list[str]:
    """The dotted keys of ``cfg`` set away from their default whose value was never in
    ``reads`` (nor in ``always``): settings that had no effect."""
    with _unrecorded():
        return [f"{name}.{f.name}" for name, cls in SECTIONS.items()
                for f, _ in _fields(cls)
                if f"{name}.{f.name}" not in reads and f"{name}.{f.name}" not in always
                and getattr(getattr(cfg, name), f.name) != f.default]

