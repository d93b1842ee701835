"""Canonical control names, their bounds, and conversion between named values and arrays.

The same names are used in configs, CSV headers, JSON and the Python API:

- the 35 muscles (:data:`facejax.muscles.anatomy.MUSCLE_NAMES`, activations in [0, 1]);
- ``jaw_open`` (rad, 0 closed – :data:`JAW_OPEN_MAX`), ``eyelid_close_l``/``eyelid_close_r``
  (0 open – 1 closed), ``gaze_yaw``/``gaze_pitch`` (rad, ±:data:`GAZE_MAX`; yaw toward the
  subject's left, pitch up).

A control vector is a (ncontrol,) array in :data:`CONTROL_NAMES` order.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from facejax.errors import FacejaxError
from facejax.face.model import Controls
from facejax.muscles.anatomy import MUSCLE_NAMES

JAW_OPEN_MAX = 0.5  # rad (≈ 29°, SCIENCE.md §2: the jaw opens up to ~25–30°)
GAZE_MAX = 0.6  # rad (≈ 34°, the comfortable range of eye rotation)
OTHER_CONTROLS = ("jaw_open", "eyelid_close_l", "eyelid_close_r", "gaze_yaw", "gaze_pitch")
CONTROL_NAMES: tuple[str, ...] = MUSCLE_NAMES + OTHER_CONTROLS
NCONTROL = len(CONTROL_NAMES)
NMUSCLE = len(MUSCLE_NAMES)
_INDEX = {n: i for i, n in enumerate(CONTROL_NAMES)}


def control_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper), each (ncontrol,), in :data:`CONTROL_NAMES` order."""
    lo = np.zeros(NCONTROL)
    hi = np.ones(NCONTROL)
    hi[_INDEX["jaw_open"]] = JAW_OPEN_MAX
    for n in ("gaze_yaw", "gaze_pitch"):
        lo[_INDEX[n]], hi[_INDEX[n]] = -GAZE_MAX, GAZE_MAX
    return lo, hi


def control_index(name: str, where: str = "control") -> int:
    """Position of ``name`` in :data:`CONTROL_NAMES`; a clear error for an unknown name."""
    if name not in _INDEX:
        near = difflib.get_close_matches(name, CONTROL_NAMES, n=1)
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        raise FacejaxError(f"{where}: unknown control '{name}'{hint}; "
                           "`facejax expressions` lists the names")
    return _INDEX[name]


def vector_from_dict(values: Mapping[str, float], where: str = "controls",
                     clip: bool = True) -> np.ndarray:
    """(ncontrol,) vector from ``{name: value}`` (missing names are 0), clipped to the bounds."""
    vec = np.zeros(NCONTROL)
    for name, value in values.items():
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise FacejaxError(f"{where}.{name}: expected a number, got {value!r}") from None
        if not np.isfinite(v):
            raise FacejaxError(f"{where}.{name}: expected a finite number, got {value!r}")
        vec[control_index(name, where)] = v
    return clip_controls(vec) if clip else vec


def clip_controls(vec: np.ndarray) -> np.ndarray:
    lo, hi = control_bounds()
    return np.clip(vec, lo, hi)


def dict_from_vector(vec) -> dict[str, float]:
    """``{name: value}`` of a (ncontrol,) vector."""
    vec = np.asarray(vec, np.float64)
    return {n: float(vec[i]) for i, n in enumerate(CONTROL_NAMES)}


def face_controls(model, vec):
    """The :class:`~facejax.face.model.Controls` of a control vector (jax; traceable).

    vec: (ncontrol,) in :data:`CONTROL_NAMES` order. External forces are zero.
    """
    vec = jnp.asarray(vec, model.rest.dtype)
    c = Controls.zeros(model)
    return Controls(external=c.external, jaw=vec[_INDEX["jaw_open"]],
                    activation=vec[:model.muscles.nmuscle],  # none on a muscle-less model
                    eyelid=vec[_INDEX["eyelid_close_l"]:_INDEX["eyelid_close_r"] + 1],
                    gaze=vec[_INDEX["gaze_yaw"]:_INDEX["gaze_pitch"] + 1])


def face_controls_sequence(model, vecs):
    """:class:`~facejax.face.model.Controls` with a leading frame axis from (nframe, ncontrol)."""
    return jax.vmap(lambda v: face_controls(model, v))(vecs)
