"""Host-side samplers of the transducer's training data: control vectors and head poses (numpy).

Controls are drawn in :data:`facejax.fit.observe.FIT_CONTROLS` order (the 35 muscles,
``jaw_open``, both eyelids) and always lie within :func:`~facejax.fit.observe.fit_bounds`.
The samplers (``kind``):

- ``au``: sparse FACS mixtures — one to four action units (:data:`ACTION_UNITS`) at random
  intensities, left and right sides sometimes unequal; combinations that contain both units of
  a :data:`HELDOUT_AU_PAIRS` pair are never drawn (they are the out-of-distribution test set,
  kind ``au_heldout``);
- ``uniform``: a random subset of the controls (each kept with a probability drawn in
  [0.1, 0.5]), each uniform within its bounds;
- ``expressions``: a basic expression (:data:`BASIC_EXPRESSIONS`) at intensity 0.2–1 with a
  little per-control jitter;
- ``mixed`` (the default): 50 % ``au``, 20 % ``uniform``, 25 % ``expressions``, 5 % neutral.

Every kind except ``uniform`` adds, with probability 0.3, an independent jaw opening and, with
probability 0.15 per eye, an eyelid closure. Head poses are axis-angle rotations uniform within
± the range about the pitch and yaw axes (± half of it in roll) and small translations.
"""

from __future__ import annotations

import numpy as np

from facejax.errors import FacejaxError
from facejax.face.controls import JAW_OPEN_MAX
from facejax.face.expressions import (
    ACTION_UNITS,
    BASIC_EXPRESSIONS,
    au_controls,
    expression_controls,
)
from facejax.fit.observe import FIT_CONTROLS, FIT_INDEX, fit_bounds

SAMPLERS = ("mixed", "au", "uniform", "expressions")
TEST_SAMPLERS = (*SAMPLERS, "au_heldout")
# AU pairs never drawn together in training: the "unseen combinations" test set.
HELDOUT_AU_PAIRS: tuple[tuple[str, str], ...] = (
    ("AU1", "AU12"), ("AU4", "AU20"), ("AU9", "AU26"), ("AU2", "AU15"), ("AU10", "AU17"),
    ("AU6", "AU23"))
MIXED_SHARES = {"au": 0.5, "uniform": 0.2, "expressions": 0.25, "neutral": 0.05}
TRANSLATION_M = (0.01, 0.01, 0.03)  # head translation range (x, y, z), m
_AUS = tuple(ACTION_UNITS)


def _fit_index() -> np.ndarray:
    return np.asarray(FIT_INDEX)


def _bounds() -> tuple[np.ndarray, np.ndarray]:
    return fit_bounds()


def _sides() -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks over FIT_CONTROLS of the left and the right controls."""
    left = np.array([n.endswith("_l") for n in FIT_CONTROLS])
    right = np.array([n.endswith("_r") for n in FIT_CONTROLS])
    return left, right


def _heldout(aus) -> bool:
    s = set(aus)
    return any(a in s and b in s for a, b in HELDOUT_AU_PAIRS)


def _au_sample(rng: np.random.Generator, heldout_only: bool = False) -> np.ndarray:
    while True:
        if heldout_only:
            pair = HELDOUT_AU_PAIRS[rng.integers(len(HELDOUT_AU_PAIRS))]
            extra = [a for a in _AUS if a not in pair]
            k = rng.integers(0, 2)
            aus = [*pair, *rng.choice(extra, size=k, replace=False)]
        else:
            k = int(rng.integers(1, 5))
            aus = list(rng.choice(_AUS, size=k, replace=False))
            if _heldout(aus):
                continue
        vec = au_controls({a: float(rng.uniform(0.1, 1.0)) for a in aus}, clip=False)
        u = vec[_fit_index()]
        if rng.random() < 0.3:  # an asymmetric expression: one side weaker
            left, right = _sides()
            u = u * np.where(left if rng.random() < 0.5 else right, rng.uniform(0.3, 1.0), 1.0)
        return u


def _uniform_sample(rng: np.random.Generator) -> np.ndarray:
    lo, hi = _bounds()
    keep = rng.random(lo.shape) < rng.uniform(0.1, 0.5)
    return np.where(keep, rng.uniform(lo, hi), 0.0)


def _expression_sample(rng: np.random.Generator) -> np.ndarray:
    name = BASIC_EXPRESSIONS[rng.integers(len(BASIC_EXPRESSIONS))]
    u = expression_controls(name, float(rng.uniform(0.2, 1.0)))[_fit_index()]
    return u + np.where(u > 0, rng.normal(0.0, 0.05, u.shape), 0.0)


def _jaw_lids(rng: np.random.Generator, u: np.ndarray) -> np.ndarray:
    u = u.copy()
    if rng.random() < 0.3:
        u[FIT_CONTROLS.index("jaw_open")] = rng.uniform(0.0, JAW_OPEN_MAX)
    for name in ("eyelid_close_l", "eyelid_close_r"):
        if rng.random() < 0.15:
            u[FIT_CONTROLS.index(name)] = rng.uniform(0.0, 1.0)
    return u


def sample_controls(rng: np.random.Generator, n: int, kind: str = "mixed") -> np.ndarray:
    """(n, NFIT) float64 fitted-control vectors of sampler ``kind`` (see the module docstring),
    clipped to their bounds."""
    if kind not in TEST_SAMPLERS:
        raise FacejaxError(f"transducer.sampler: expected one of {', '.join(TEST_SAMPLERS)}, "
                           f"got {kind!r}")
    lo, hi = _bounds()
    shares = np.array(list(MIXED_SHARES.values()))
    names = list(MIXED_SHARES)
    out = np.zeros((n, lo.shape[0]))
    for i in range(n):
        k = kind if kind != "mixed" else names[rng.choice(len(names), p=shares)]
        if k == "au":
            u = _au_sample(rng)
        elif k == "au_heldout":
            u = _au_sample(rng, heldout_only=True)
        elif k == "uniform":
            u = _uniform_sample(rng)
        elif k == "expressions":
            u = _expression_sample(rng)
        else:
            u = np.zeros_like(lo)
        if k not in ("uniform", "neutral"):
            u = _jaw_lids(rng, u)
        out[i] = np.clip(u, lo, hi)
    return out


def sample_poses(rng: np.random.Generator, n: int, range_deg: float,
                 translation_m=TRANSLATION_M) -> np.ndarray:
    """(n, 6) head poses: axis-angle rotation (rad) uniform within ±``range_deg`` about x
    (pitch) and y (yaw), ± half of it about z (roll); translation (m) uniform within
    ±``translation_m`` per axis."""
    r = np.radians(range_deg) * np.array([1.0, 1.0, 0.5])
    rot = rng.uniform(-1.0, 1.0, (n, 3)) * r
    tr = rng.uniform(-1.0, 1.0, (n, 3)) * np.asarray(translation_m, float)
    return np.concatenate([rot, tr], axis=1)


def control_names() -> tuple[str, ...]:
    return FIT_CONTROLS

