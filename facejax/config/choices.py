"""The names and ranges users choose from: the one home of every choice list.

The config schema's fields and the library's registries both read these (the library maps each
name to its object once, at the edge), so a new solver, level or expression is added here and
nowhere else. This module imports nothing.
"""

MIN_LEVEL, MAX_LEVEL = 0, 3  # Loop levels of the bundled generic face
DEFAULT_LEVEL = 1
UNITS = ("m", "cm", "mm")  # length units of an imported mesh
EXPRESSIONS = ("neutral", "happiness", "sadness", "surprise", "fear", "anger", "disgust")
FIT_SOLVERS = ("box_gauss_newton", "levenberg_marquardt", "gauss_newton", "bfgs", "lbfgsb",
               "projected_gradient")
FIT_METHODS = ("gradient", "transducer", "hybrid")
COMPARE_METHODS = ("transducer", "gradient", "hybrid")  # what the comparison runs, in order
INTEGRATORS = ("explicit", "implicit", "reduced")
COMMANDS = ("simulate", "synth", "track", "fit", "train", "compare", "neck_simulate", "neck_fit")
COMPARE_CONDITIONS = ("in_distribution", "unseen_au_pairs", "other_face", "wide_pose",
                      "more_noise")
HEAD_MOTIONS = ("none", "nod", "shake", "turn", "random")
IMAGE_PX = (64, 2048)  # side of a rendered frame, pixels
CLIP_PX = (64, 4096)  # side of a synthetic clip's frame, pixels
MAX_FRAMES = 10_000  # frames one simulate, synth or demo run may roll out
MAX_NECK_STEPS = 200_000  # time steps of one neck simulation
HESSIANS = ("assembled", "autodiff")  # the implicit solves' Newton matrix
NECK_CURVES = ("degroote", "mujoco")  # Hill curves of the neck muscles
ACTIVATIONS = ("relu", "gelu", "tanh", "swish")  # the transducer's hidden activation
SCHEDULES = ("constant", "cosine", "exponential", "warmup_cosine")  # its learning rate
SAMPLERS = ("mixed", "au", "uniform", "expressions")  # its training controls
TRACKING_INITS = ("auto", "camera", "detector", "haar", "facemark", "file")
MESH_FORMATS = ("obj", "glb", "ply")
