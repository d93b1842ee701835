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
checks files. The schema imports no library module: each library object reads its own
section (``TissueParams.from_config(cfg.tissue)``, ``FitSettings.from_config(cfg.fit)``,
``EquilibriumSolver.from_config(cfg.integrator)``,
``facejax.face.simulation.integrator_from_config``,
``facejax.render.camera.camera_from_config``, ``facejax.face.build.build_from_config(cfg)``).
The names every choice list offers live in :mod:`facejax.config.choices`.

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
    # auto (camera.json beside the video, else detector), camera, detector, haar, facemark, file
    init = "auto"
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

    # Transducer vs gradient vs hybrid (facejax.transducer.compare; the compare kind).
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

from facejax.config.choices import (
    COMMANDS,
    COMPARE_CONDITIONS,
    DEFAULT_LEVEL,
    EXPRESSIONS,
    FIT_SOLVERS,
    MAX_LEVEL,
    MIN_LEVEL,
)
from facejax.config.fields import ConfigError, Interval, describe, recording_reads
from facejax.config.files import (
    SUFFIXES,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    parse_override,
    read_config_file,
)
from facejax.config.schema import (
    SECTIONS,
    CameraConfig,
    CompareConfig,
    Config,
    ExperimentConfig,
    FaceConfig,
    FitConfig,
    IntegratorConfig,
    MusclesConfig,
    NeckConfig,
    OutputConfig,
    Section,
    SweepConfig,
    TissueConfig,
    TrackingConfig,
    TransducerConfig,
    VideoConfig,
    unread_keys,
)
from facejax.config.toml import dump_toml

__all__ = [
    "COMMANDS", "COMPARE_CONDITIONS", "DEFAULT_LEVEL", "EXPRESSIONS", "FIT_SOLVERS", "MAX_LEVEL",
    "MIN_LEVEL", "SECTIONS", "SUFFIXES", "CameraConfig", "CompareConfig", "Config", "ConfigError",
    "ExperimentConfig", "FaceConfig", "FitConfig", "IntegratorConfig", "Interval",
    "MusclesConfig", "NeckConfig", "OutputConfig", "Section", "SweepConfig", "TissueConfig",
    "TrackingConfig", "TransducerConfig", "VideoConfig", "apply_overrides", "config_from_dict",
    "config_to_dict", "describe", "dump_toml", "load_config", "parse_override",
    "read_config_file", "recording_reads", "unread_keys",
]
