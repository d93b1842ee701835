"""One typed config schema for every facejax command (TOML, YAML or JSON files).

A config file has up to thirteen sections and a ``[sweep]`` table; every key is optional and has
the default listed below, so an empty file is a valid config. Values are checked strictly:
unknown sections and keys, wrong types and out-of-range values are a
:class:`~facejax.errors.FacejaxError` whose one line says where and what,
``FILE:section.key: expected X, got Y``, e.g.::

    cfg.toml:fit.solver: expected one of box_gauss_newton, levenberg_marquardt, gauss_newton,
    bfgs, lbfgsb, projected_gradient, got 'adam'

Types: integers are accepted where a number is expected (and stored as floats), booleans are
never numbers, numbers must be finite, lists are checked element by element (and stored as
tuples), strings must be one line of text. TOML has no null: a key whose default is ``none`` is
unset by leaving it out (YAML ``null`` and JSON ``null`` also work). Relative paths are read
relative to the working directory.

API::

    load_config(path | None, overrides=None) -> Config     # .toml, .yaml/.yml or .json
    config_from_dict(data, source="<dict>") -> Config       # source names the origin in errors
    config_to_dict(cfg) -> dict                             # plain types; tuples become lists
    dump_toml(cfg, comments=False) -> str                   # tomllib reads it back to cfg
    apply_overrides(cfg, {"fit.solver": "bfgs"}) -> Config  # dotted keys, for sweeps
    parse_override("fit.solver=bfgs") -> ("fit.solver", "bfgs")   # a --set KEY=VALUE argument

A ``[sweep]`` table (:class:`SweepConfig`, run by ``facejax run``) maps dotted config keys to
lists of values, ``"video.fps" = [15, 30]``, plus ``mode = "grid"`` (cartesian product, the
default) or ``"zip"`` (the lists in step); each value is checked as its key would be, and
``cfg.sweep.points()`` lists the points as override mappings.

Sections are frozen dataclasses (``cfg.fit.solver``) that validate themselves on construction,
so ``dataclasses.replace(cfg.fit, solver="adam")`` fails the same way. ``facejax config show
[FILE]`` prints the resolved config with these comments; ``facejax config validate FILE...``
checks files. Builders turn sections into the library's objects (imported lazily, so this module
never imports jax): ``cfg.tissue.params()``, ``cfg.integrator.integrator(fps)``,
``cfg.integrator.equilibrium_solver()``, ``cfg.camera.camera()``, ``cfg.face.spec()``,
``cfg.neck.as_dict()``.

Reference (the output of ``facejax config show``; ``# key = <none>`` marks a key unset by
default)::

    # facejax configuration: every key is optional; the values shown are the defaults.

    # What `facejax run` runs, and the inputs shared by the face commands.
    [experiment]
    # command = <none>      # simulate|synth|track|fit|train|compare|neck_simulate|neck_fit
    description = ""        # free text, copied into the results
    seed = 0                # random seed of the run (noise, sampling)
    # expression = <none>   # preset expression (neutral, happiness, ...); not with timeline
    # timeline = <none>     # keyframe timeline TOML file; not with expression
    # input = <none>        # input video, features folder or file (track, fit)

    # The face: the bundled generic face at a Loop level, or an imported mesh.
    [face]
    level = 1               # Loop level of the generic face, 0-3 (unused with mesh)
    # mesh = <none>         # imported face mesh (OBJ, PLY, STL, GLB, glTF, OFF)
    # landmarks = <none>    # landmark JSON of the imported mesh (needed with mesh)
    # units = <none>        # length unit of mesh: m, cm or mm (none: m, checked)

    # Soft-tissue lattice (facejax.tissue.lattice.TissueParams), SI units.
    [tissue]
    layer_fractions = [0.25, 0.65]                  # depth of node surfaces 1, 2 / thickness
    layer_modulus = [35000.0, 10000.0, 4000.0]      # Young's moduli of dermis, fat, muscle, Pa
    volume_modulus_ratio = 1.0                      # volume-preservation modulus / layer modulus
    biphasic_strain = 0.2                           # strain where skin stiffens
    biphasic_ratio = 5.0                            # stiffness past the threshold / small-strain
    biphasic_width = 0.02                           # strain width of the smooth transition
    damping_time = 0.0002                           # spring damping gamma = damping_time * k, s
    mass_damping = 60.0                             # drag -mass_damping * m * v on free nodes, 1/s
    density = 1100.0                                # tissue density, kg/m^3
    langer_anisotropy = 0.5                         # Langer's-line springs are (1 + this) stiffer
    contact_stiffness_ratio = 50.0                  # skull-contact penalty / local column stiffness
    gravity = [0.0, -9.81, 0.0]                     # gravity in the face frame, m/s^2

    # Time integration and the quasi-static solve (facejax.face.integrate).
    [integrator]
    kind = "implicit"                   # explicit, implicit (backward Euler) or reduced (subspace)
    substeps = 1                        # steps per frame (explicit: at least the stable count)
    dtype = "float32"                   # float precision of the simulation
    newton_steps = 3                    # implicit: Newton iterations per step
    tol = 1e-08                         # implicit: Newton update tolerance, m
    cg_rtol = 0.01                      # implicit: relative CG tolerance
    cg_max_steps = 60                   # implicit: CG iterations per Newton step
    hessian = "assembled"               # Newton matrix: assembled (block-sparse) or autodiff
    reduced_iterations = 1              # reduced: Newton iterations per step
    equilibrium_newton_steps = 20       # equilibrium: Newton iterations
    equilibrium_tol = 1e-09             # equilibrium: Newton update tolerance, m
    equilibrium_cg_rtol = 1e-05         # equilibrium: relative CG tolerance
    equilibrium_cg_max_steps = 500      # equilibrium: CG iterations per Newton step

    # Facial muscles: strength and activation dynamics (facejax.muscles).
    [muscles]
    tau_act = 0.015     # activation time constant, s
    tau_deact = 0.05    # deactivation time constant, s
    fmax_scale = 1.0    # multiplies every muscle's maximal force

    # Pinhole camera on a sphere around the face (facejax.render.camera.orbit_camera).
    [camera]
    width = 480                 # image width, px
    height = 480                # image height, px
    distance = 0.6              # distance from the target, m
    fov_deg = 30.0              # horizontal field of view, degrees
    azimuth_deg = 0.0           # 0 in front of the face, +90 the subject's left, degrees
    elevation_deg = 0.0         # positive above the face, degrees
    target = [0.0, 0.0, 0.08]   # point looked at, face frame, m
    # file = <none>             # camera.json to use instead (intrinsics and extrinsics)

    # Frames, rendering and synthetic-clip options (simulate, synth, demo).
    [video]
    fps = 30.0                  # frames per second of the rollout and the video
    duration = 1.0              # simulated time, s
    fourcc = "mp4v"             # OpenCV codec of the MP4 files
    supersample = 2             # render at this many times the size per axis (anti-aliasing)
    overlay_landmarks = false   # draw the landmarks on the frames
    noise_sigma = 0.0           # synth: Gaussian image noise, intensity in [0, 1]
    head_motion = "none"        # synth: rigid head motion: none, nod, shake, turn, random
    head_rotation_deg = 0.0     # synth: amplitude of rigid head rotation, degrees
    head_translation_m = 0.0    # synth: amplitude of rigid head translation, m

    # Feature tracking from video: pyramidal Lucas-Kanade (facejax track).
    [tracking]
    init = "auto"               # auto (camera.json beside the video), camera, facemark, file
    window_size = 21            # template window side, odd px
    pyramid_levels = 3          # LK pyramid levels above the image
    max_iterations = 30         # LK iterations per level
    epsilon = 0.01              # LK convergence threshold, px
    fb_threshold_px = 2.0       # forward-backward error above which the flow fails, px
    shading_px = 4.0            # templates match the frame less its blur this wide, px (0: off)
    min_confidence = 0.2        # a point below this confidence counts as lost
    reinit = true               # re-acquire lost points (else they stay at confidence 0)
    extra_points = 80           # skin points spread beyond the 68 landmarks and the muscles' own
    shape_prior = true          # predict failed points by the model's shape space
    # landmark_model = <none>   # OpenCV Facemark model file (init = facemark)
    # landmarks_file = <none>   # first-frame landmark file (init = file)

    # Inverse fitting of controls to features (facejax fit).
    [fit]
    mode = "frame"                  # frame (quasi-static per frame) or sequence (dynamic)
    method = "gradient"             # gradient, transducer or hybrid (network, then gradient)
    solver = "box_gauss_newton"     # box_gauss_newton, levenberg_marquardt, lbfgsb, ...
    max_steps = 8                   # solver iterations per frame
    sequence_steps = 8              # sequence mode: Gauss–Newton steps over the whole clip
    tol = 1e-05                     # solver tolerance (relative)
    step_tol = 0.001                # box_gauss_newton: stop after a full step below this
    kkt_tol = 0.2                   # converged: projected gradient below (px² per unit)
    l2_weight = 0.001               # L2 regularisation of the activations
    sparsity_weight = 0.001         # sparsity (L1-like) regularisation of the activations
    symmetry_weight = 0.0           # left/right symmetry prior
    temporal_weight = 0.01          # temporal smoothness between frames
    pose = "joint"                  # head pose: joint (estimated) or given (head_pose.csv)
    warm_start = true               # start each frame from the previous frame's solution
    batch_frames = 1                # frames solved together with vmap
    window_average = true           # tracked points as the tracker's window averages
    robust_px = 1.0                 # pseudo-Huber scale of the reprojection error, px (0: off)
    # level = <none>                # Loop level used inside the fit (none: face.level)
    # transducer = <none>           # trained transducer folder (method transducer, hybrid)

    # The learned baseline: an MLP from features to controls (facejax transducer).
    [transducer]
    hidden = [256, 256]         # hidden layer widths
    activation = "gelu"         # hidden activation: relu, gelu, tanh, swish
    learning_rate = 0.001       # Adam peak learning rate
    schedule = "cosine"         # learning-rate schedule: constant, cosine, exponential, ...
    weight_decay = 0.0          # decoupled weight decay (AdamW when > 0)
    epochs = 200                # maximal training epochs
    batch_size = 256            # samples per step
    patience = 20               # early stopping: epochs without validation improvement
    validation_fraction = 0.1   # share of the samples held out for validation
    seed = 0                    # seed of sampling, initialisation and shuffling
    samples = 20000             # training samples generated by the simulator
    vmap_width = 0              # equilibria vmapped together (0: 1 on CPU, 64 on GPU/TPU)
    sampler = "mixed"           # control sampler: mixed, au, uniform, expressions
    pose_range_deg = 15.0       # head-pose range of the samples, degrees
    feature_noise_px = 0.5      # feature noise added to the samples, px
    # dataset = <none>          # existing .npz dataset to train on (none: generate)

    # Transducer vs gradient vs hybrid (facejax.app.transducer_compare; the compare kind).
    [compare]
    frames = 12     # fitted frames per condition
    clips = 1       # clips the fitted frames are drawn from, per condition
    samples = 48    # extra frames per condition scored by the transducer alone
    steps = 3       # frames per keyframe segment of the test clips
    # conditions: in_distribution, unseen_au_pairs, other_face, ...
    conditions = ["in_distribution", "unseen_au_pairs", "other_face", "wide_pose", "more_noise"]
    methods = ["transducer", "gradient", "hybrid"]  # methods compared: transducer, gradient, hybrid

    # The neck (facejax neck): the [neck] table of configs/neck_*.toml.
    [neck]
    duration = 1.0          # simulated time, s
    dt = 0.001              # time step, s
    curves = "degroote"     # Hill curves: degroote or mujoco
    stiffness_scale = 1.0   # scales every joint spring
    tone = 0.0              # co-contraction level for tension control and fitting
    # target = <none>       # skull orientation to hold (flex, lat, axial), degrees
    reflex = false          # add the stretch reflex around the target
    impulse = 0.0           # flexion impulse at the skull at impulse_time, N s
    impulse_time = 0.1      # time of the impulse, s
    excitation = 0.0        # uniform constant excitation (ignored with target)
    fps = 30                # video frame rate
    dynamic = true          # fit: refine through the dynamics
    maxiter = 60            # fit: iterations of the dynamic refinement

    # Results folders.
    [output]
    # dir = <none>              # results folder (--out wins; none: the command's default)
    force = false               # replace an existing folder that is not a facejax result
    video = true                # write MP4 videos
    plots = true                # write PNG plots
    contact_sheet = true        # write contact sheets
    meshes = ["obj", "glb"]     # mesh formats written: obj, glb, ply
    dpi = 130                   # resolution of the plots, dots per inch

    # A parameter sweep (facejax run): one sub-folder per point, summary.csv over them.
    # Each key is a dotted config key with the list of its values, e.g.
    # "video.fps" = [15, 30]; mode: grid (cartesian product) or zip (in step).
    # [sweep]
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import difflib
import functools
import json
import math
import numbers
import re
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal

from facejax.errors import FacejaxError

# Values the library's code uses; tests/test_config.py checks them against the code.
DEFAULT_LEVEL = 1  # facejax.mesh.generic.DEFAULT_LEVEL
MIN_LEVEL, MAX_LEVEL = 0, 3  # facejax.app.commands.face
EXPRESSIONS = ("neutral", "happiness", "sadness", "surprise", "fear", "anger", "disgust")
FIT_SOLVERS = ("box_gauss_newton", "levenberg_marquardt", "gauss_newton", "bfgs", "lbfgsb",
               "projected_gradient")
COMMANDS = ("simulate", "synth", "track", "fit", "train", "compare", "neck_simulate", "neck_fit")
SUFFIXES = (".toml", ".yaml", ".yml", ".json")


# ----------------------------------------------------------------------------- errors


class ConfigError(FacejaxError):
    """A bad config value: ``[SOURCE:]section.key: expected X, got Y`` (one line)."""

    def __init__(self, key: str, expected: str, got: str, source: str | None = None):
        self.key, self.expected, self.got, self.source = key, expected, got, source
        prefix = f"{source}:" if source else ""
        super().__init__(f"{prefix}{key}: expected {expected}, got {got}")

    def at(self, source: str) -> ConfigError:
        """The same error attributed to ``source`` (a file name, ``<overrides>``)."""
        return ConfigError(self.key, self.expected, self.got, source)


def _show(value: Any, limit: int = 60) -> str:
    """A short one-line rendering of any value for an error message."""
    if isinstance(value, bool):
        return repr(value)
    if isinstance(value, int) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    try:
        text = repr(value)
    except Exception:  # huge ints inside containers, recursion: name the type instead
        return f"a {type(value).__name__}"
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _name(key: Any) -> str:
    """A key as it appears in an error's ``section.key`` (quoted when it is not plain text)."""
    if isinstance(key, str) and key and key.isprintable() and len(key) <= 60:
        return key
    return _show(key)


def _suggest(key: Any, known) -> str:
    if not isinstance(key, str):
        return ""
    close = difflib.get_close_matches(key, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


# ----------------------------------------------------------------------------- field checks


@dataclasses.dataclass(frozen=True)
class Interval:
    """A range of numbers, e.g. ``Interval(0, None, False)`` for ``> 0``."""

    lo: float | None = None
    hi: float | None = None
    lo_closed: bool = True
    hi_closed: bool = True

    def __contains__(self, x) -> bool:
        if self.lo is not None and not (x >= self.lo if self.lo_closed else x > self.lo):
            return False
        return self.hi is None or (x <= self.hi if self.hi_closed else x < self.hi)

    def __str__(self) -> str:
        def num(v):
            return f"{v:g}" if isinstance(v, float) else str(v)

        if self.hi is None:
            return f"{'>=' if self.lo_closed else '>'} {num(self.lo)}"
        if self.lo is None:
            return f"{'<=' if self.hi_closed else '<'} {num(self.hi)}"
        return (f"in {'[' if self.lo_closed else '('}{num(self.lo)}, {num(self.hi)}"
                f"{']' if self.hi_closed else ')'}")


POSITIVE = Interval(0.0, None, False)
NONNEGATIVE = Interval(0.0, None)
FRACTION = Interval(0.0, 1.0, False, False)  # open (0, 1)
UNIT = Interval(0.0, 1.0)  # closed [0, 1]
SEED = Interval(0, 2**32 - 1)


def _f(default, doc: str, check: Interval | None = None, *, path: bool = False):
    """A config field: its default, a one-line doc with units, an optional range (element-wise
    for lists); ``path`` marks a file path (a non-empty string)."""
    return dataclasses.field(default=default, metadata={"doc": doc, "check": check,
                                                        "path": path})


class _Bad(Exception):
    """Internal: a value failed its type or range (the caller names the key)."""

    def __init__(self, expected: str | None = None):
        self.expected = expected


_NONE_TYPE = type(None)


def _unwrap_optional(tp):
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not _NONE_TYPE]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
        raise TypeError(f"unsupported config type {tp}")
    return tp, False


def describe(tp, check: Interval | None = None, path: bool = False) -> str:
    """What a value of config type ``tp`` must be, in words (the X of an error)."""
    tp, _ = _unwrap_optional(tp)
    origin = typing.get_origin(tp)
    rng = f" {check}" if check is not None else ""
    if origin is Literal:
        return "one of " + ", ".join(typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        elem = describe(args[0], check)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(elem)}"
        return f"a list of {len(args)} {_plural(elem)}"
    if tp is bool:
        return "true or false"
    if tp is int:
        return f"an integer{rng}"
    if tp is float:
        return f"a number{rng}"
    if tp is str:
        return "a file path (non-empty text)" if path else "a one-line string"
    raise TypeError(f"unsupported config type {tp}")


def _plural(what: str) -> str:
    for a, b in (("an integer", "integers"), ("a number", "numbers"),
                 ("a one-line string", "one-line strings"), ("true or false", "booleans")):
        if what.startswith(a):
            return b + what[len(a):]
    return f"values ({what})" if what.startswith("one of") else what


def _convert(value, tp, check: Interval | None, path: bool):
    """``value`` as config type ``tp`` (ints → floats, lists → tuples), or raise ``_Bad``."""
    tp, optional = _unwrap_optional(tp)
    if value is None:
        if optional:
            return None
        raise _Bad()
    origin = typing.get_origin(tp)
    if origin is Literal:
        if isinstance(value, str) and value in typing.get_args(tp):
            return value
        raise _Bad()
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise _Bad()
        args = typing.get_args(tp)
        if not (len(args) == 2 and args[1] is Ellipsis) and len(value) != len(args):
            raise _Bad()
        try:
            return tuple(_convert(v, args[0], check, path) for v in value)
        except _Bad:
            raise _Bad() from None  # the list's description, not an element's
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _Bad()
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _Bad()
        value = int(value)
        if check is not None and value not in check:
            raise _Bad()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise _Bad()
        try:
            value = float(value)
        except (OverflowError, ValueError, TypeError):
            raise _Bad(f"a finite {describe(tp, check)[2:]}") from None
        if not math.isfinite(value):
            raise _Bad(f"a finite {describe(tp, check)[2:]}")
        if check is not None and value not in check:
            raise _Bad()
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _Bad()
        if any(ord(c) < 32 or 127 <= ord(c) < 160 or 0xD800 <= ord(c) < 0xE000 for c in value):
            raise _Bad()
        if path and not value.strip():
            raise _Bad()
        return value
    raise TypeError(f"unsupported config type {tp}")


@functools.cache
def _fields(cls) -> tuple[tuple[dataclasses.Field, Any], ...]:
    hints = typing.get_type_hints(cls)
    return tuple((f, hints[f.name]) for f in dataclasses.fields(cls))


# ----------------------------------------------------------------------------- sections


# The keys read while a kind runs (facejax run reports the set keys it never read).
_READS: contextvars.ContextVar[set[str] | None] = contextvars.ContextVar(
    "facejax_config_reads", default=None)


@functools.cache
def _field_names(cls) -> frozenset[str]:
    return frozenset(f.name for f in dataclasses.fields(cls))


@contextlib.contextmanager
def recording_reads():
    """Within the block, every read of a section's key is recorded: yields the set of dotted
    keys (``"fit.solver"``) read so far."""
    reads: set[str] = set()
    token = _READS.set(reads)
    try:
        yield reads
    finally:
        _READS.reset(token)


@contextlib.contextmanager
def _unrecorded():
    token = _READS.set(None)
    try:
        yield
    finally:
        _READS.reset(token)


def _without_recording(fn):
    """``fn`` reads the whole config (validation, dumps): not the reads of a kind."""
    @functools.wraps(fn)
    def call(*args, **kwargs):
        with _unrecorded():
            return fn(*args, **kwargs)

    return call


def unread_keys(cfg: Config, reads: set[str], always: tuple[str, ...] = ()) -> list[str]:
    """The dotted keys of ``cfg`` set away from their default whose value was never in
    ``reads`` (nor in ``always``): settings that had no effect."""
    with _unrecorded():
        return [f"{name}.{f.name}" for name, cls in SECTIONS.items()
                for f, _ in _fields(cls)
                if f"{name}.{f.name}" not in reads and f"{name}.{f.name}" not in always
                and getattr(getattr(cfg, name), f.name) != f.default]


@dataclasses.dataclass(frozen=True)
class Section:
    """Base of the config sections: converts and checks every field on construction."""

    SECTION: ClassVar[str] = ""

    def __getattribute__(self, name: str):
        reads = _READS.get()
        if reads is not None and name in _field_names(type(self)):
            reads.add(f"{type(self).SECTION}.{name}")
        return object.__getattribute__(self, name)

    @_without_recording
    def __post_init__(self):
        for f, tp in _fields(type(self)):
            value = getattr(self, f.name)
            try:
                converted = _convert(value, tp, f.metadata["check"], f.metadata["path"])
            except _Bad as bad:
                expected = bad.expected or describe(tp, f.metadata["check"], f.metadata["path"])
                raise ConfigError(f"{self.SECTION}.{f.name}", expected, _show(value)) from None
            if converted is not value:
                object.__setattr__(self, f.name, converted)
        self._check()

    def _check(self) -> None:
        """Checks across fields; raise with :meth:`_bad`."""

    def _bad(self, key: str, expected: str):
        raise ConfigError(f"{self.SECTION}.{key}", expected, _show(getattr(self, key)))

    @classmethod
    def doc(cls) -> str:
        return (cls.__doc__ or "").strip().splitlines()[0]


@dataclasses.dataclass(frozen=True)
class ExperimentConfig(Section):
    """What `facejax run` runs, and the inputs shared by the face commands."""

    SECTION: ClassVar[str] = "experiment"
    command: Literal["simulate", "synth", "track", "fit", "train", "compare", "neck_simulate",
                     "neck_fit"] | None = _f(None, "|".join(COMMANDS))
    description: str = _f("", "free text, copied into the results")
    seed: int = _f(0, "random seed of the run (noise, sampling)", SEED)
    expression: Literal["neutral", "happiness", "sadness", "surprise", "fear", "anger",
                        "disgust"] | None = _f(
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
    units: Literal["m", "cm", "mm"] | None = _f(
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

    def params(self):
        """The :class:`~facejax.tissue.lattice.TissueParams` of this section."""
        from facejax.tissue.lattice import TissueParams

        return TissueParams(**dataclasses.asdict(self))


@dataclasses.dataclass(frozen=True)
class IntegratorConfig(Section):
    """Time integration and the quasi-static solve (facejax.face.integrate)."""

    SECTION: ClassVar[str] = "integrator"
    kind: Literal["explicit", "implicit", "reduced"] = _f(
        "implicit", "explicit, implicit (backward Euler) or reduced (subspace)")
    substeps: int = _f(1, "steps per frame (explicit: at least the stable count)",
                       Interval(1, 10**6))
    dtype: Literal["float32", "float64"] = _f("float32", "float precision of the simulation")
    newton_steps: int = _f(3, "implicit: Newton iterations per step", Interval(1, 1000))
    tol: float = _f(1e-8, "implicit: Newton update tolerance, m", POSITIVE)
    cg_rtol: float = _f(1e-2, "implicit: relative CG tolerance", FRACTION)
    cg_max_steps: int = _f(60, "implicit: CG iterations per Newton step", Interval(1, 10**6))
    hessian: Literal["assembled", "autodiff"] = _f(
        "assembled", "Newton matrix: assembled (block-sparse) or autodiff")
    reduced_iterations: int = _f(1, "reduced: Newton iterations per step", Interval(1, 1000))
    equilibrium_newton_steps: int = _f(20, "equilibrium: Newton iterations", Interval(1, 1000))
    equilibrium_tol: float = _f(1e-9, "equilibrium: Newton update tolerance, m", POSITIVE)
    equilibrium_cg_rtol: float = _f(1e-5, "equilibrium: relative CG tolerance", FRACTION)
    equilibrium_cg_max_steps: int = _f(500, "equilibrium: CG iterations per Newton step",
                                       Interval(1, 10**6))

    def integrator(self, model, fps: float, on_progress=None):
        """``(integrator, substeps)`` for frames at ``fps`` of ``model``
        (:func:`facejax.face.simulation.make_integrator`)."""
        from facejax.face.simulation import make_integrator

        return make_integrator(model, self.kind, fps, self.substeps,
                               newton_steps=self.newton_steps, tol=self.tol,
                               cg_rtol=self.cg_rtol, cg_max_steps=self.cg_max_steps,
                               hessian=self.hessian,
                               reduced_iterations=self.reduced_iterations,
                               on_progress=on_progress)

    def equilibrium_solver(self):
        """The :class:`~facejax.face.integrate.EquilibriumSolver` of this section."""
        from facejax.face.integrate import EquilibriumSolver

        return EquilibriumSolver(newton_steps=self.equilibrium_newton_steps,
                                 tol=self.equilibrium_tol, cg_rtol=self.equilibrium_cg_rtol,
                                 cg_max_steps=self.equilibrium_cg_max_steps,
                                 hessian=self.hessian)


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

    def camera(self):
        """The :class:`~facejax.render.camera.Camera` (from ``file`` when it is given)."""
        from facejax.render import camera as C

        if self.file is not None:
            p = Path(self.file)
            try:
                data = json.loads(p.read_text())
            except OSError as err:
                raise FacejaxError(
                    f"camera.file {self.file}: cannot read ({err.strerror})") from None
            except ValueError as err:
                raise FacejaxError(f"camera.file {self.file}: invalid JSON ({err})") from None
            return C.camera_from_json(data, where=str(self.file))
        return C.orbit_camera(self.width, self.height, self.azimuth_deg, self.elevation_deg,
                              self.distance, self.fov_deg, self.target)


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
    head_motion: Literal["none", "nod", "shake", "turn", "random"] = _f(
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
    init: Literal["auto", "camera", "facemark", "file"] = _f(
        "auto", "auto (camera.json beside the video), camera, facemark, file")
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

    def tracker_settings(self):
        """The :class:`~facejax.vision.track.TrackerSettings` of this section."""
        from facejax.vision.track import TrackerSettings

        return TrackerSettings(window=self.window_size, pyramid_levels=self.pyramid_levels,
                               lk_iterations=self.max_iterations, lk_epsilon=self.epsilon,
                               fb_max=self.fb_threshold_px, shading=self.shading_px,
                               lost_confidence=self.min_confidence, reinit=self.reinit)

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
    method: Literal["gradient", "transducer", "hybrid"] = _f(
        "gradient", "gradient, transducer or hybrid (network, then gradient)")
    solver: Literal["box_gauss_newton", "levenberg_marquardt", "gauss_newton", "bfgs",
                    "lbfgsb", "projected_gradient"] = _f(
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
    activation: Literal["relu", "gelu", "tanh", "swish"] = _f(
        "gelu", "hidden activation: relu, gelu, tanh, swish")
    learning_rate: float = _f(1e-3, "Adam peak learning rate", Interval(0.0, 1.0, False))
    schedule: Literal["constant", "cosine", "exponential", "warmup_cosine"] = _f(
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
    sampler: Literal["mixed", "au", "uniform", "expressions"] = _f(
        "mixed", "control sampler: mixed, au, uniform, expressions")
    pose_range_deg: float = _f(15.0, "head-pose range of the samples, degrees",
                               Interval(0.0, 90.0, True, False))
    feature_noise_px: float = _f(0.5, "feature noise added to the samples, px", NONNEGATIVE)
    dataset: str | None = _f(None, "existing .npz dataset to train on (none: generate)",
                             path=True)

    def _check(self):
        if len(self.hidden) > 32:
            self._bad("hidden", "at most 32 hidden layers")


COMPARE_CONDITIONS = ("in_distribution", "unseen_au_pairs", "other_face", "wide_pose",
                      "more_noise")  # facejax.app.transducer_compare.CONDITIONS
COMPARE_METHODS = ("transducer", "gradient", "hybrid")


@dataclasses.dataclass(frozen=True)
class CompareConfig(Section):
    """Transducer vs gradient vs hybrid (facejax.app.transducer_compare; the compare kind)."""

    SECTION: ClassVar[str] = "compare"
    frames: int = _f(12, "fitted frames per condition", Interval(1, 10**6))
    clips: int = _f(1, "clips the fitted frames are drawn from, per condition",
                    Interval(1, 10**4))
    samples: int = _f(48, "extra frames per condition scored by the transducer alone",
                      Interval(0, 10**7))
    steps: int = _f(3, "frames per keyframe segment of the test clips", Interval(1, 10**4))
    conditions: tuple[Literal[COMPARE_CONDITIONS], ...] = _f(
        COMPARE_CONDITIONS, "conditions: in_distribution, unseen_au_pairs, other_face, ...")
    methods: tuple[Literal[COMPARE_METHODS], ...] = _f(
        COMPARE_METHODS, "methods compared: transducer, gradient, hybrid")

    def _check(self):
        if not self.conditions:
            self._bad("conditions", "at least one condition")
        if not self.methods:
            self._bad("methods", "at least one method")

    def settings(self):
        """The :class:`~facejax.app.transducer_compare.CompareSettings` of this section."""
        from facejax.app.transducer_compare import CompareSettings

        return CompareSettings(frames=self.frames, clips=self.clips, samples=self.samples,
                               steps=self.steps, conditions=self.conditions,
                               methods=self.methods)


@dataclasses.dataclass(frozen=True)
class NeckConfig(Section):
    """The neck (facejax neck): the [neck] table of configs/neck_*.toml."""

    SECTION: ClassVar[str] = "neck"
    duration: float = _f(1.0, "simulated time, s", POSITIVE)
    dt: float = _f(1e-3, "time step, s", Interval(0.0, 0.01, False, True))
    curves: Literal["degroote", "mujoco"] = _f("degroote", "Hill curves: degroote or mujoco")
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
    meshes: tuple[Literal["obj", "glb", "ply"], ...] = _f(
        ("obj", "glb"), "mesh formats written: obj, glb, ply")
    dpi: int = _f(130, "resolution of the plots, dots per inch", Interval(30, 1200))


SECTIONS: dict[str, type[Section]] = {
    cls.SECTION: cls
    for cls in (ExperimentConfig, FaceConfig, TissueConfig, IntegratorConfig, MusclesConfig,
                CameraConfig, VideoConfig, TrackingConfig, FitConfig, TransducerConfig,
                CompareConfig, NeckConfig, OutputConfig)
}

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
        import itertools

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


# ----------------------------------------------------------------------------- dict form


def config_from_dict(data: Any, source: str = "<dict>") -> Config:
    """Validate a nested ``{section: {key: value}}`` mapping into a :class:`Config`.

    Missing sections and keys take their defaults. ``source`` names the origin in errors.

    Raises:
      FacejaxError (a :class:`ConfigError` for bad values): ``SOURCE:section.key: expected X,
        got Y``.
    """
    if not isinstance(data, Mapping):
        raise FacejaxError(f"{source}: expected a table of sections, got {_show(data)}")
    sections = {}
    for name, table in data.items():
        if name == "sweep":
            try:
                sections[name] = SweepConfig.from_table(table)
            except ConfigError as err:
                raise err.at(source) from None
            continue
        if name not in SECTIONS:
            raise _unknown_section(source, name, name)
        cls = SECTIONS[name]
        if not isinstance(table, Mapping):
            raise ConfigError(name, f"a table of [{name}] keys", _show(table), source)
        known = [f.name for f, _ in _fields(cls)]
        for key in table:
            if key not in known:
                raise ConfigError(
                    f"{name}.{_name(key)}",
                    f"a key of [{name}] ({', '.join(known)})",
                    f"unknown key {_show(key)}{_suggest(key, known)}", source)
        try:
            sections[name] = cls(**table)
        except ConfigError as err:
            raise err.at(source) from None
    return Config(**sections)


def _plain(value):
    return [_plain(v) for v in value] if isinstance(value, tuple) else value


@_without_recording
def config_to_dict(cfg: Config) -> dict:
    """``{section: {key: value}}`` of plain types (lists for tuples, None for unset keys), and
    ``"sweep": {"mode": ..., "section.key": [values], ...}``."""
    data = {name: {f.name: _plain(getattr(getattr(cfg, name), f.name))
                   for f, _ in _fields(SECTIONS[name])}
            for name in SECTIONS}
    data["sweep"] = cfg.sweep.as_table()
    return data


# ----------------------------------------------------------------------------- files


def _yaml_loader():
    import yaml

    class Loader(yaml.SafeLoader):
        """Safe YAML that also reads ``1e-6`` as a number (YAML 1.1 wants ``1.0e-6``)."""

    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                    |[-+]?\.(?:inf|Inf|INF)
                    |\.(?:nan|NaN|NAN))$""", re.X),
        list("-+0123456789."))
    return Loader


def _squash(text: str, limit: int = 200) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_config_file(path: str | Path) -> Any:
    """The raw data of a ``.toml``, ``.yaml``/``.yml`` or ``.json`` file (not yet validated)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in SUFFIXES:
        raise FacejaxError(f"{path}: expected a .toml, .yaml, .yml or .json config file")
    if not p.exists():
        raise FacejaxError(f"{path}: no such config file")
    if not p.is_file():
        raise FacejaxError(f"{path}: is not a file")
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as err:
        raise FacejaxError(f"{path}: cannot read ({err.strerror})") from None
    except UnicodeDecodeError:
        raise FacejaxError(f"{path}: is not UTF-8 text") from None
    if suffix == ".toml":
        try:
            return tomllib.loads(text)
        except (ValueError, RecursionError) as err:  # TOMLDecodeError is a ValueError
            raise FacejaxError(f"{path}: invalid TOML ({_squash(err)})") from None
    if suffix == ".json":
        try:
            return json.loads(text)
        except (ValueError, RecursionError) as err:
            raise FacejaxError(f"{path}: invalid JSON ({_squash(err)})") from None
    import yaml

    try:
        data = yaml.load(text, Loader=_yaml_loader())  # a SafeLoader subclass
    except Exception as err:  # YAMLError, and ValueError etc. from its constructors
        raise FacejaxError(f"{path}: invalid YAML ({_squash(err)})") from None
    return {} if data is None else data


def load_config(path: str | Path | None = None, overrides: Mapping | None = None,
                overrides_source: str = "<overrides>") -> Config:
    """The config of a file (defaults when ``path`` is None), then ``overrides`` applied.

    Args:
      path: a ``.toml``, ``.yaml``/``.yml`` or ``.json`` file.
      overrides: dotted keys to values, ``{"fit.solver": "bfgs"}`` (see :func:`apply_overrides`).
      overrides_source: how errors in ``overrides`` name their origin.
    """
    cfg = Config() if path is None else config_from_dict(read_config_file(path), str(path))
    return apply_overrides(cfg, overrides, overrides_source) if overrides else cfg


# ----------------------------------------------------------------------------- overrides


@_without_recording
def apply_overrides(cfg: Config, overrides: Mapping, source: str = "<overrides>") -> Config:
    """``cfg`` with dotted keys replaced: ``{"fit.solver": "bfgs", "neck.target": [5, 0, 0]}``.

    A bare section name with a mapping value sets several keys of it; ``None`` unsets a key
    whose default is none. The result is validated as a whole (errors name ``source``).
    """
    if not isinstance(overrides, Mapping):
        raise FacejaxError(f"{source}: expected a mapping of dotted keys, got {_show(overrides)}")
    data = config_to_dict(cfg)
    for key, value in overrides.items():
        if not isinstance(key, str):
            raise FacejaxError(f"{source}:{_name(key)}: expected a dotted key such as "
                               f"'fit.solver', got {_show(key)}")
        section, dot, name = key.partition(".")
        if section == "sweep":  # "sweep.mode", "sweep.video.fps" or a whole "sweep" table
            if dot:
                data["sweep"][name] = value
            elif isinstance(value, Mapping):
                data["sweep"] = dict(value)
            else:
                raise ConfigError("sweep", "a table of dotted keys and lists", _show(value),
                                  source)
            continue
        if section not in SECTIONS:
            raise _unknown_section(source, key, section)
        if not dot:
            if not isinstance(value, Mapping):
                raise ConfigError(section, f"a table of [{section}] keys", _show(value), source)
            data[section].update(value)
        else:
            data[section][name] = value
    return config_from_dict(data, source)


_NONE_WORDS = ("none", "null")


def parse_override(text: str) -> tuple[str, Any]:
    """``"KEY=VALUE"`` → ``(KEY, value)``: VALUE is read as a TOML value (``0.5``, ``true``,
    ``[1, 2]``, ``"text"``), ``none``/``null`` is None, anything else is a bare string."""
    key, eq, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not eq or not key:
        raise FacejaxError(f"--set {text!r}: expected KEY=VALUE, e.g. fit.solver=bfgs")
    if raw.lower() in _NONE_WORDS:
        return key, None
    try:
        parsed = tomllib.loads(f"v = {raw}")
    except (ValueError, RecursionError):
        return key, raw
    return (key, parsed["v"]) if list(parsed) == ["v"] else (key, raw)


# ----------------------------------------------------------------------------- TOML writer


def _toml_str(s: str) -> str:
    out = []
    for c in s:
        o = ord(c)
        if c in '"\\':
            out.append("\\" + c)
        elif o < 32 or o == 127:
            out.append(f"\\u{o:04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


@_without_recording
def dump_toml(cfg: Config, comments: bool = False, width: int = 96) -> str:
    """``cfg`` as TOML text that :func:`tomllib.loads` and :func:`load_config` read back to it.

    Keys whose value is None are left out (TOML has no null). With ``comments``, each section
    and key carries its doc, unset keys appear as ``# key = <none>`` and values that differ from
    the default say so; lines that would pass ``width`` put the comment on a line of its own.
    """
    lines: list[str] = []
    if comments:
        lines += ["# facejax configuration: every key is optional; the values shown are the "
                  "defaults.", ""]
    for name, cls in SECTIONS.items():
        section = getattr(cfg, name)
        rows = []
        for f, _ in _fields(cls):
            value = getattr(section, f.name)
            if value is None:
                if comments:
                    rows.append((f"# {f.name} = <none>", f))
                continue
            rows.append((f"{f.name} = {_toml_value(value)}", f))
        if comments:
            lines.append(f"# {cls.doc()}")
        lines.append(f"[{name}]")
        col = max((len(r) for r, _ in rows if len(r) <= 44), default=0) + 2
        col = 4 * math.ceil((col + 1) / 4) + 1  # a tidy column, the same for close lengths
        for text, f in rows:
            if not comments:
                lines.append(text)
                continue
            doc = f.metadata["doc"]
            if getattr(section, f.name) != f.default:
                default = "none" if f.default is None else _toml_value(f.default)
                doc = f"{doc} (default {default})"
            line = f"{text.ljust(col - 1)}# {doc}" if len(text) < col - 1 else f"{text}  # {doc}"
            if len(line) > width:
                lines += [f"# {doc}", text]
            else:
                lines.append(line)
        lines.append("")
    lines += _dump_sweep(cfg.sweep, comments)
    return "\n".join(lines)


_DOTTED = tuple(f"{s}.{f.name}" for s, cls in SECTIONS.items() for f, _ in _fields(cls))


def _dump_sweep(sweep: SweepConfig, comments: bool) -> list[str]:
    if comments:
        lines = [f"# {SweepConfig.__doc__.strip().splitlines()[0]}",
                 "# Each key is a dotted config key with the list of its values, e.g.",
                 '# "video.fps" = [15, 30]; mode: grid (cartesian product) or zip (in step).']
    else:
        lines = []
    if not sweep.axes and sweep.mode == "grid":
        return [*lines, "# [sweep]", ""] if comments else lines
    lines += ["[sweep]", f"mode = {_toml_str(sweep.mode)}"]
    lines += [f"{_toml_str(k)} = {_toml_value(v)}" for k, v in sweep.axes]
    return [*lines, ""]
