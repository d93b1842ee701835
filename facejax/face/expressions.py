"""FACS action units, the basic expressions, and keyframed timelines of controls (host side).

**Action units → controls** (Ekman & Friesen's FACS, SCIENCE.md §2). Bilateral muscles are
activated on both sides. AU6 (cheek raiser) and AU7 (lid tightener) both drive our single
orbicularis oculi, whose insertion covers the orbital and palpebral parts; AU26/AU27 open the
jaw; AU43/AU45 close the lids.

**Expressions** are the EMFACS prototypes: happiness 6+12, sadness 1+4+15, surprise 1+2+5+26,
fear 1+2+4+5+7+20+26, anger 4+5+7+23, disgust 9+15+16 (with per-AU intensities below), plus
``neutral``. Several AUs that drive one control add, and the sum is clipped to its bounds.

**Timelines** are TOML files of keyframes::

    fps = 30                 # optional: frame rate for `facejax simulate` (--fps overrides)
    duration = 2.0           # optional: seconds (default: the last keyframe's time + 0.5 s)
    easing = "smooth"        # optional default easing for every keyframe

    [[keyframe]]
    time = 0.0               # s
    expression = "neutral"

    [[keyframe]]
    time = 0.5
    expression = "happiness" # a preset ...
    intensity = 0.8          # scales everything this keyframe sets (default 1)
    easing = "ease_in_out"   # how the face moves *into* this keyframe

    [[keyframe]]
    time = 1.2
    aus = {AU12 = 0.7, AU26 = 0.3}                        # ... and/or action units
    activations = {zygomaticus_major_l = 0.6, jaw_open = 0.1}  # ... and/or raw controls

A keyframe's controls are ``intensity × (preset + AUs + activations)``; each AU intensity is in
[0, 1] and each raw activation within its control's bounds (else an error), and their sum is
clipped to the control bounds. Between keyframes the controls move from one keyframe's values
to the next's along the easing curve of the later keyframe: ``linear``, ``smooth`` (cubic
smoothstep, the default), ``ease_in_out`` (quintic, C²), ``ease_in``, ``ease_out`` or ``step``
(jump at the later key).
Before the first keyframe the controls hold its values, and after the last they hold the last's.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from facejax.config.choices import EXPRESSIONS as EXPRESSION_NAMES
from facejax.errors import FacejaxError
from facejax.face.controls import (
    CONTROL_NAMES,
    NCONTROL,
    clip_controls,
    control_bounds,
    control_index,
)
from facejax.muscles.anatomy import BILATERAL

# AU -> {muscle (bilateral base name) or control name: weight}, with a short FACS name.
ACTION_UNITS: dict[str, tuple[str, dict[str, float]]] = {
    "AU1": ("inner brow raiser", {"frontalis_medialis": 1.0}),
    "AU2": ("outer brow raiser", {"frontalis_lateralis": 1.0}),
    "AU4": ("brow lowerer", {"corrugator_supercilii": 1.0, "procerus": 0.7}),
    "AU5": ("upper lid raiser", {"levator_palpebrae_superioris": 1.0}),
    "AU6": ("cheek raiser", {"orbicularis_oculi": 0.6}),
    "AU7": ("lid tightener", {"orbicularis_oculi": 0.8}),
    "AU9": ("nose wrinkler", {"levator_labii_superioris_alaeque_nasi": 1.0, "nasalis": 0.5}),
    "AU10": ("upper lip raiser", {"levator_labii_superioris": 1.0}),
    "AU11": ("nasolabial deepener", {"zygomaticus_minor": 1.0}),
    "AU12": ("lip corner puller", {"zygomaticus_major": 1.0}),
    "AU13": ("cheek puffer (sharp lip puller)", {"levator_anguli_oris": 1.0}),
    "AU14": ("dimpler", {"buccinator": 1.0}),
    "AU15": ("lip corner depressor", {"depressor_anguli_oris": 1.0}),
    "AU16": ("lower lip depressor", {"depressor_labii_inferioris": 1.0}),
    "AU17": ("chin raiser", {"mentalis": 1.0}),
    "AU20": ("lip stretcher", {"risorius": 1.0}),
    "AU23": ("lip tightener", {"orbicularis_oris": 1.0}),
    "AU26": ("jaw drop", {"jaw_open": 0.15}),
    "AU27": ("mouth stretch", {"jaw_open": 0.45}),
    "AU43": ("eyes closed", {"eyelid_close_l": 1.0, "eyelid_close_r": 1.0}),
    "AU45": ("blink", {"eyelid_close_l": 1.0, "eyelid_close_r": 1.0}),
}

# Expression -> {AU: intensity} (EMFACS prototypes).
EXPRESSIONS: dict[str, dict[str, float]] = {
    "neutral": {},
    "happiness": {"AU6": 0.7, "AU12": 1.0},
    "sadness": {"AU1": 1.0, "AU4": 0.6, "AU15": 1.0},
    "surprise": {"AU1": 1.0, "AU2": 1.0, "AU5": 1.0, "AU26": 1.0},
    "fear": {"AU1": 1.0, "AU2": 0.7, "AU4": 0.6, "AU5": 1.0, "AU7": 0.5, "AU20": 1.0,
             "AU26": 0.6},
    "anger": {"AU4": 1.0, "AU5": 0.7, "AU7": 0.8, "AU23": 1.0},
    "disgust": {"AU9": 1.0, "AU15": 0.6, "AU16": 0.7},
}
if tuple(EXPRESSIONS) != EXPRESSION_NAMES:  # the schema's names are these presets
    raise ImportError(f"facejax.face.expressions.EXPRESSIONS {tuple(EXPRESSIONS)} differ from "
                      f"facejax.config.choices.EXPRESSIONS {EXPRESSION_NAMES}")
BASIC_EXPRESSIONS = ("happiness", "sadness", "surprise", "fear", "anger", "disgust")
EASINGS = ("linear", "smooth", "ease_in_out", "ease_in", "ease_out", "step")


def _add(vec: np.ndarray, target: str, value: float) -> None:
    if target in BILATERAL:
        vec[control_index(f"{target}_l")] += value
        vec[control_index(f"{target}_r")] += value
    else:
        vec[control_index(target)] += value


def au_controls(aus: Mapping[str, float], where: str = "aus", clip: bool = True) -> np.ndarray:
    """(ncontrol,) controls of ``{AU: intensity}`` (keys like ``"AU12"``; intensities in [0, 1])."""
    vec = np.zeros(NCONTROL)
    for key, value in aus.items():
        au = str(key).upper()
        if au not in ACTION_UNITS:
            raise FacejaxError(f"{where}.{key}: unknown action unit; known: "
                               f"{', '.join(ACTION_UNITS)}")
        v = _number(value, f"{where}.{key}")
        if not 0.0 <= v <= 1.0:
            raise FacejaxError(f"{where}.{key}: expected an intensity in [0, 1], got {v:g}")
        for target, w in ACTION_UNITS[au][1].items():
            _add(vec, target, w * v)
    return clip_controls(vec) if clip else vec


def expression_controls(name: str, intensity: float = 1.0, where: str = "expression"
                        ) -> np.ndarray:
    """(ncontrol,) controls of a named expression at ``intensity``."""
    if name not in EXPRESSIONS:
        raise FacejaxError(f"{where}: unknown expression '{name}'; expected one of "
                           f"{', '.join(EXPRESSIONS)}")
    return clip_controls(intensity * au_controls(EXPRESSIONS[name], clip=False))


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FacejaxError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise FacejaxError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def ease(kind: str, s: np.ndarray) -> np.ndarray:
    """Easing curve e(s) on s ∈ [0, 1] with e(0) = 0 and e(1) = 1."""
    s = np.clip(s, 0.0, 1.0)
    if kind == "linear":
        return s
    if kind == "smooth":
        return s * s * (3 - 2 * s)
    if kind == "ease_in_out":
        return s**3 * (10 - 15 * s + 6 * s * s)
    if kind == "ease_in":
        return s * s
    if kind == "ease_out":
        return 1 - (1 - s) ** 2
    if kind == "step":
        return (s >= 1.0).astype(float)
    raise ValueError(kind)


@dataclasses.dataclass(frozen=True)
class Timeline:
    """Keyframed controls. times: (k,) s, increasing; values: (k, ncontrol); easing: k names."""

    times: np.ndarray
    values: np.ndarray
    easing: tuple[str, ...]
    duration: float
    fps: float | None = None
    source: str = "<timeline>"

    def sample(self, t) -> np.ndarray:
        """(nt, ncontrol) controls at times ``t`` (nt,) s."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        out = np.empty((len(t), NCONTROL))
        k = np.searchsorted(self.times, t, side="right")  # first keyframe after t
        for n, (tn, kn) in enumerate(zip(t, k, strict=True)):
            if kn == 0:
                out[n] = self.values[0]
            elif kn == len(self.times):
                out[n] = self.values[-1]
            else:
                t0, t1 = self.times[kn - 1], self.times[kn]
                e = ease(self.easing[kn], (tn - t0) / (t1 - t0))
                out[n] = (1 - e) * self.values[kn - 1] + e * self.values[kn]
        return out

    def frame_times(self, fps: float, duration: float | None = None) -> np.ndarray:
        """(nframe,) the sample times k / fps, k = 0 .. round(duration · fps)."""
        d = self.duration if duration is None else duration
        return np.arange(int(round(d * fps)) + 1) / fps


def expression_timeline(name: str, intensity: float = 1.0, duration: float = 1.0,
                        onset: float = 0.4) -> Timeline:
    """Neutral at t = 0, easing into ``name`` by ``onset`` s, held to ``duration``."""
    target = expression_controls(name, intensity)
    onset = min(onset, duration)
    return Timeline(np.array([0.0, onset]), np.stack([np.zeros(NCONTROL), target]),
                    ("smooth", "smooth"), duration, source=f"expression {name}")


def sequence_timeline(names, hold: float = 0.6, transition: float = 0.4,
                      intensity: float = 1.0) -> Timeline:
    """Neutral, then each expression in turn (``transition`` s in, ``hold`` s held, then back to
    neutral over ``transition`` s): the demo's tour of the basic expressions."""
    times, values = [0.0], [np.zeros(NCONTROL)]
    t = 0.0
    for name in names:
        v = expression_controls(name, intensity)
        times += [t + transition, t + transition + hold, t + 2 * transition + hold]
        values += [v, v, np.zeros(NCONTROL)]
        t += 2 * transition + hold
    return Timeline(np.array(times), np.stack(values), ("smooth",) * len(times), t,
                    source="expression tour")


_TOP_KEYS = {"fps", "duration", "easing", "keyframe"}
_KEY_KEYS = {"time", "expression", "intensity", "aus", "activations", "easing"}


def load_timeline(path: str | Path) -> Timeline:
    """Read a timeline TOML file (format in this module's docstring); errors name FILE:key."""
    p = Path(path)
    if not p.is_file():
        raise FacejaxError(f"{path}: no such timeline file")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise FacejaxError(f"{path}: invalid TOML ({err})") from None
    return timeline_from_dict(data, str(path))


def timeline_from_dict(data: Mapping, source: str = "<timeline>") -> Timeline:
    """A :class:`Timeline` from parsed TOML (see :func:`load_timeline`)."""
    for key in data:
        if key not in _TOP_KEYS:
            raise FacejaxError(f"{source}:{key}: unknown key; expected one of "
                               f"{', '.join(sorted(_TOP_KEYS))}")
    default_easing = data.get("easing", "smooth")
    if default_easing not in EASINGS:
        raise FacejaxError(f"{source}:easing: expected one of {', '.join(EASINGS)}, "
                           f"got {default_easing!r}")
    keys = data.get("keyframe")
    if not isinstance(keys, list) or not keys or not all(isinstance(k, dict) for k in keys):
        raise FacejaxError(f"{source}:keyframe: expected one or more [[keyframe]] tables")
    times, values, easing = [], [], []
    for n, kf in enumerate(keys):
        where = f"{source}:keyframe[{n}]"
        for key in kf:
            if key not in _KEY_KEYS:
                raise FacejaxError(f"{where}.{key}: unknown key; expected one of "
                                   f"{', '.join(sorted(_KEY_KEYS))}")
        if "time" not in kf:
            raise FacejaxError(f"{where}.time: missing (seconds)")
        t = _number(kf["time"], f"{where}.time")
        if t < 0 or (times and t <= times[-1]):
            raise FacejaxError(f"{where}.time: expected a time after the previous keyframe's "
                               f"({times[-1] if times else 0} s) and >= 0, got {t}")
        intensity = _number(kf.get("intensity", 1.0), f"{where}.intensity")
        if not 0.0 <= intensity <= 1.0:
            raise FacejaxError(f"{where}.intensity: expected a number in [0, 1], got {intensity}")
        vec = np.zeros(NCONTROL)
        if "expression" in kf:
            name = kf["expression"]
            if not isinstance(name, str):
                raise FacejaxError(f"{where}.expression: expected a name, got {name!r}")
            vec += expression_controls(name, 1.0, f"{where}.expression")
        for table in ("aus", "activations"):
            if table in kf and not isinstance(kf[table], dict):
                raise FacejaxError(f"{where}.{table}: expected a table like {{AU12 = 0.7}}")
        vec += au_controls(kf.get("aus", {}), f"{where}.aus", clip=False)
        lo, hi = control_bounds()
        for name, value in kf.get("activations", {}).items():
            i = control_index(name, f"{where}.activations")
            v = _number(value, f"{where}.activations.{name}")
            if not lo[i] <= v <= hi[i]:
                raise FacejaxError(f"{where}.activations.{name}: expected a number in "
                                   f"[{lo[i]:g}, {hi[i]:g}], got {v:g}")
            vec[i] += v
        e = kf.get("easing", default_easing)
        if e not in EASINGS:
            raise FacejaxError(f"{where}.easing: expected one of {', '.join(EASINGS)}, got {e!r}")
        times.append(t)
        values.append(clip_controls(intensity * vec))
        easing.append(e)
    duration = data.get("duration", times[-1] + 0.5)
    duration = _number(duration, f"{source}:duration")
    if duration <= 0:
        raise FacejaxError(f"{source}:duration: expected a positive number of seconds")
    fps = data.get("fps")
    if fps is not None:
        fps = _number(fps, f"{source}:fps")
        if not 0 < fps <= 1000:
            raise FacejaxError(f"{source}:fps: expected a frame rate in (0, 1000], got {fps}")
    return Timeline(np.array(times), np.stack(values), tuple(easing), duration, fps, source)


def describe() -> dict:
    """Everything `facejax expressions` lists: presets, AUs and control names."""
    return {
        "expressions": {k: dict(v) for k, v in EXPRESSIONS.items()},
        "action_units": {k: {"name": n, "controls": dict(m)} for k, (n, m) in
                         ACTION_UNITS.items()},
        "controls": list(CONTROL_NAMES),
    }
