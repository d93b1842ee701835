"""A synthetic clip with hidden truth, no files: the rollout of a timeline, rigid head motion,
lighting and image noise, rendered frames and the true 2D points.

    clip = simulate_clip(model, expression_timeline("happiness"), fps=30, duration=1.0)
    poses = head_motion("turn", 15.0, clip.times)
    frames = render_frames(FaceRenderer(face, 512, 512), clip.controls, clip.skin, poses)

Head motion (about the face-frame origin, the jaw-hinge midpoint; amplitude A degrees):
``nod`` pitch (rx) A sin(2 pi t / 1.5 s); ``shake`` yaw (ry) A sin(2 pi t / 1.5 s); ``turn`` one
slow yaw cycle over the clip, A sin(2 pi t / duration); ``random`` smooth random rotations about
every axis (yaw up to A, pitch 0.6 A, roll 0.3 A) and translations (up to 4 mm x A / 15 deg),
each a sum of three seeded sinusoids of periods 0.8-4 s. Image noise: N(0, sigma) in [0, 1]
intensity units on every channel of every pixel (seeded), then rounded to 8 bits.
``facejax synth`` (:mod:`facejax.app.commands.synth`) writes all this as a clip folder.
"""

from __future__ import annotations

import math

import numpy as np

from facejax.config.choices import HEAD_MOTIONS
from facejax.errors import FacejaxError
from facejax.face.controls import CONTROL_NAMES
from facejax.face.simulation import divergence_error, rollout_timeline
from facejax.render.camera import posed_camera, project
from facejax.render.raster import Light, Mesh, Renderer

OSCILLATION_PERIOD_S = 1.5  # nod and shake
# Key-light presets: (azimuth, elevation) degrees of the key light seen from the face (azimuth
# toward image right, elevation up; (0, 0) = from the camera), and fill/ambient levels.
LIGHTS = {
    "default": None,  # facejax.render.raster.Light() as is: key from the upper left
    "frontal": {"azimuth": 0.0, "elevation": 10.0},
    "left": {"azimuth": -55.0, "elevation": 20.0},
    "right": {"azimuth": 55.0, "elevation": 20.0},
    "top": {"azimuth": 0.0, "elevation": 60.0},
    "flat": {"flat": True},
}
MAX_NOISE = 0.5


def head_motion(kind: str, amplitude_deg: float, times, seed: int = 0,
                duration: float | None = None) -> np.ndarray:
    """(nframe, 6) head poses ``rx, ry, rz, tx, ty, tz`` (rad, m) at ``times`` (s).

    Smooth sinusoids (see the module docstring); every kind starts at the identity pose at t = 0
    (``random`` too: its sinusoids are offset so that frame 0 is the identity).
    """
    t = np.asarray(times, dtype=float)
    poses = np.zeros((len(t), 6))
    a = math.radians(amplitude_deg)
    if kind == "none" or a == 0.0 and kind != "random":
        return poses
    if kind == "nod":
        poses[:, 0] = a * np.sin(2 * np.pi * t / OSCILLATION_PERIOD_S)
    elif kind == "shake":
        poses[:, 1] = a * np.sin(2 * np.pi * t / OSCILLATION_PERIOD_S)
    elif kind == "turn":
        span = duration if duration else (t[-1] - t[0] if len(t) > 1 else 1.0)
        poses[:, 1] = a * np.sin(2 * np.pi * (t - t[0]) / max(span, 1e-9))
    elif kind == "random":
        rng = np.random.default_rng(seed)
        scale = np.array([0.6 * a, a, 0.3 * a, *(0.004 * amplitude_deg / 15.0,) * 3])
        for j in range(6):
            period = rng.uniform(0.8, 4.0, 3)
            phase = rng.uniform(0, 2 * np.pi, 3)
            w = rng.uniform(0.5, 1.0, 3)
            w /= w.sum()
            s = (w[:, None] * (np.sin(2 * np.pi * t[None] / period[:, None] + phase[:, None])
                               - np.sin(phase[:, None]))).sum(0)
            poses[:, j] = scale[j] * s / 2.0  # |s| <= 2: stays within the scale
    else:
        raise FacejaxError(f"--head-motion must be one of {', '.join(HEAD_MOTIONS)}, got {kind!r}")
    return poses


def make_light(preset: str = "default", azimuth: float | None = None,
               elevation: float | None = None):
    """A :class:`facejax.render.raster.Light` from a preset and an optional key-light direction."""
    if preset not in LIGHTS:
        raise FacejaxError(f"--light must be one of {', '.join(LIGHTS)}, got {preset!r}")
    p = LIGHTS[preset] or {}
    if p.get("flat"):
        if azimuth is not None or elevation is not None:
            raise FacejaxError("--light flat has no key light: drop --light-azimuth/"
                               "--light-elevation")
        return Light(intensity=0.0, fill=0.0, ambient=1.0, specular=0.0)
    az = azimuth if azimuth is not None else p.get("azimuth")
    el = elevation if elevation is not None else p.get("elevation")
    if az is None and el is None:
        return Light()
    base = Light()
    d = np.asarray(base.direction, float)
    az0 = math.degrees(math.atan2(d[0], -d[2]))
    el0 = math.degrees(math.atan2(-d[1], math.hypot(d[0], d[2])))
    az = az0 if az is None else az
    el = el0 if el is None else el
    for opt, v in (("--light-azimuth", az), ("--light-elevation", el)):
        if not -90.0 <= v <= 90.0:
            raise FacejaxError(f"{opt} must be in -90..90 degrees, got {v:g}")
    a, e = math.radians(az), math.radians(el)
    # Camera coordinates: x right, y down, z forward; the direction points toward the light.
    direction = (math.sin(a) * math.cos(e), -math.sin(e), -math.cos(a) * math.cos(e))
    return Light(direction=direction)


def add_noise(frame: np.ndarray, sigma: float, rng) -> np.ndarray:
    """``frame`` (uint8) + N(0, sigma) in [0, 1] units, rounded and clipped to uint8."""
    if sigma <= 0:
        return frame
    f = frame.astype(np.float64) + rng.normal(0.0, 255.0 * sigma, frame.shape)
    return np.clip(np.rint(f), 0, 255).astype(np.uint8)


def truth_2d(camera, skin: np.ndarray, landmark_vertices, poses) -> np.ndarray:
    """(nframe, n, 2) pixels: the landmark vertices of every frame through camera and pose."""
    lv = np.asarray(landmark_vertices)
    return np.stack([np.asarray(project(posed_camera(camera, p[:3], p[3:]), x[lv]), float)
                     for x, p in zip(skin, poses, strict=True)])


def visibility(camera, face, skin: np.ndarray, landmark_vertices, poses) -> np.ndarray:
    """(nframe, n) bool: landmark vertices the renderer sees (not behind the face)."""
    lv = np.asarray(landmark_vertices)
    out = []
    for x, p in zip(skin, poses, strict=True):
        r = Renderer(posed_camera(camera, p[:3], p[3:]))
        out.append(r.visible([Mesh(x, face.faces)], x[lv]))
    return np.stack(out)


def render_frames(renderer, controls: np.ndarray, skin: np.ndarray, poses: np.ndarray,
                  noise: float = 0.0, seed: int = 0, tick=None) -> list[np.ndarray]:
    """Render every frame (gaze from the controls, head pose folded into the camera) + noise."""
    gi = CONTROL_NAMES.index("gaze_yaw")
    gp = CONTROL_NAMES.index("gaze_pitch")
    rng = np.random.default_rng([seed, 1])
    frames = []
    for k, x in enumerate(skin):
        img = renderer.render(x, gaze=(controls[k, gi], controls[k, gp]),
                              head_pose=(poses[k, :3], poses[k, 3:]))
        frames.append(add_noise(np.ascontiguousarray(img), noise, rng))
        if tick is not None:
            tick()
    return frames


def simulate_clip(model, timeline, fps: float, duration: float, on_chunk=None):
    """The rollout of ``timeline`` on ``model`` (implicit Euler at the frame step): a
    :class:`~facejax.face.simulation.Clip`; a diverged rollout is a one-line error."""
    try:
        return rollout_timeline(model, timeline, fps, duration, "implicit", on_chunk=on_chunk)
    except (RuntimeError, ValueError) as err:
        raise divergence_error(err) from None
