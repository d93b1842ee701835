"""The cervical skeleton: C7 … C1 and the skull on a fixed T1 (host-side build, numpy only).

Frames and units
----------------
SI units throughout. World frame: x anterior, y left, z up; the origin is the centre of T1's
superior end plate, and T1 together with the sternum, ribs, clavicles and scapulae is fixed
(the shoulder girdle does not move in this model). Each body's frame sits at its joint centre
(the centre of rotation of the joint between the body and the one below it) and is parallel to the
world frame in the default pose ``q = 0``, which is also the exported MJCF's ``qpos0``.

Joints
------
Every body has a 3-DOF joint made of three hinges through its joint centre, applied in the order
flexion–extension (about the body's y axis, +q = flexion, chin down), lateral bending (about the
once-rotated x axis, +q = bending toward the right shoulder) and axial rotation (about the
twice-rotated z axis, +q = turning the face to the left). This is an intrinsic
y–x–z Tait–Bryan parameterisation, ``R = R_y(q0) R_x(q1) R_z(q2)``. Why this one:

- it is minimal (no unit-norm constraint, no renormalisation drift) and every entry of ``R`` is a
  polynomial in sin/cos of the angles, so derivatives of all orders are smooth and finite;
- its only singularity (gimbal lock) is at a middle angle of ±90°, while one intervertebral joint
  bends sideways by at most ~6° (the whole neck ±40°, SCIENCE.md §5): the parameterisation is far
  from singular everywhere the smooth limits let the joints go;
- it is exactly MuJoCo's semantics for three hinge joints in one body (each axis expressed in the
  frame left by the previous hinges), so the exported MJCF integrates the same coordinates.

Parameter sources (SCIENCE.md §5; *approximate* values are documented next to each table)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Bodies from the bottom of the chain to the top. The names are used everywhere (CSV, MJCF).
BODY_NAMES = ("c7", "c6", "c5", "c4", "c3", "c2", "c1", "skull")
#: Joint between each body and the one below it (T1 under C7).
JOINT_LEVELS = ("c7t1", "c6c7", "c5c6", "c4c5", "c3c4", "c2c3", "c1c2", "c0c1")
#: The three hinges of each joint, in the order they are applied.
AXIS_NAMES = ("flex", "lat", "axial")
#: Hinge axes in the body frame (before rotation by the earlier hinges of the same joint).
HINGE_AXES = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

# Joint centres in the default pose, world frame (m). Approximate adult male geometry: a cervical
# lordosis with ~17 mm per motion segment (vertebral body + disc), C2 taller with its dens, the
# atlanto-occipital centre at the occipital condyles ~12 cm above T1 (Panjabi et al. 1991
# vertebral dimensions; Vasavada, Li & Delp 1998 joint locations are of the same order).
JOINT_CENTRES = np.array([
    [0.000, 0.0, 0.000],   # C7–T1
    [0.004, 0.0, 0.018],   # C6–C7
    [0.008, 0.0, 0.035],   # C5–C6
    [0.011, 0.0, 0.052],   # C4–C5
    [0.013, 0.0, 0.068],   # C3–C4
    [0.013, 0.0, 0.084],   # C2–C3
    [0.011, 0.0, 0.106],   # C1–C2 (dens)
    [0.010, 0.0, 0.124],   # C0–C1 (occipital condyles)
])

# Segment masses (kg). SCIENCE.md §5 after Mortensen, Vasavada & Merryweather (PLOS ONE 2018):
# vertebrae 0.38–0.53 kg (each value is the vertebra with its share of neck soft tissue), skull
# 3.85 kg. Heavier low in the neck, where the segments are wider.
BODY_MASS = np.array([0.53, 0.50, 0.48, 0.46, 0.44, 0.42, 0.38, 3.85])

# Centre of mass of the skull relative to the occipital condyles (m): ~1.5 cm anterior and
# ~3.5 cm superior (order of Yoganandan et al. 2009, J. Biomech. 42:1177, head CG location).
SKULL_COM = np.array([0.015, 0.0, 0.035])
# Vertebral segments: midway up the motion segment, 5 mm posterior of the joint line (posterior
# elements and the posterior neck soft tissue carried with the segment).
VERTEBRA_COM_POSTERIOR = 0.005

# Principal moments of inertia about the COM, along the body axes (kg·m²).
# Vertebral segments: uniform elliptic cylinder of the neck cross-section (semi-axes 5.5 cm AP,
# 6 cm LR) and the segment height: Ixx = m(b²/4 + h²/12), Iyy = m(a²/4 + h²/12), Izz = m(a²+b²)/4.
# Skull: uniform ellipsoid, semi-axes 10 cm AP, 7.8 cm LR, 11.5 cm SI, I = m(·²+·²)/5 — gives
# (0.0149, 0.0179, 0.0124), inside the 0.01–0.025 kg·m² range measured on heads (Yoganandan 2009).
NECK_SEMI_AXES = (0.055, 0.060)
SKULL_SEMI_AXES = (0.100, 0.078, 0.115)

# Passive intervertebral stiffness (N·m/rad) per level and hinge (flex, lat, axial). SCIENCE.md §5
# after Mortensen et al. 2018: 4–28 N·m/rad, stiffer low in the neck: C7–C5 ≈ 27.5 / 13.75 / 27.5,
# C2–skull ≈ 7.8 / 3.9 / 7.8; C4 and C3 levels interpolated. The soft (halved) value is read as
# axial rotation, the most compliant motion of the upper cervical spine, so columns here are
# (flex, lat, axial) = (k, k, k/2).
JOINT_STIFFNESS = np.array([
    [27.5, 27.5, 13.75],   # C7–T1
    [27.5, 27.5, 13.75],   # C6–C7
    [27.5, 27.5, 13.75],   # C5–C6
    [20.0, 20.0, 10.0],    # C4–C5
    [14.0, 14.0, 7.0],     # C3–C4
    [7.8, 7.8, 3.9],       # C2–C3
    [7.8, 7.8, 3.9],       # C1–C2
    [7.8, 7.8, 3.9],       # C0–C1
])
# Damping ≈ 10% of stiffness, in N·m·s/rad (SCIENCE.md §5).
DAMPING_RATIO = 0.1

# Joint ranges per level and hinge (rad), symmetric ±. Whole neck ≈ ±60° flexion–extension,
# ±40° lateral bending, ±75° axial rotation (SCIENCE.md §5), shared out over the levels with
# C0–C1 taking more flexion–extension and C1–C2 about half of the axial rotation.
JOINT_RANGE = np.array([
    [0.13, 0.10, 0.09],
    [0.13, 0.10, 0.09],
    [0.13, 0.10, 0.09],
    [0.13, 0.10, 0.09],
    [0.13, 0.10, 0.09],
    [0.13, 0.10, 0.09],
    [0.10, 0.06, 0.70],    # C1–C2: atlanto-axial rotation
    [0.25, 0.06, 0.09],    # C0–C1: nodding joint
])
# Smooth limit torque: τ = −k_lim (relu(q − hi)² − relu(lo − q)²), zero inside the range and C¹.
JOINT_LIMIT_K = 300.0   # N·m/rad² (5° past a limit resists with ~2.3 N·m)

GRAVITY = np.array([0.0, 0.0, -9.81])
DT = 1e-3   # s; the stiffest mode of the default neck needs dt < ~5 ms (checked by check_stability)


@dataclass(frozen=True)
class Skeleton:
    """Host-side description of the chain. Arrays are numpy, one row per body (bottom→top)."""

    body_names: tuple[str, ...]
    joint_centres: np.ndarray   # (nbody, 3) world, default pose
    body_pos: np.ndarray        # (nbody, 3) joint centre in the parent's frame
    body_mass: np.ndarray       # (nbody,)
    body_com: np.ndarray        # (nbody, 3) in the body frame
    body_inertia: np.ndarray    # (nbody, 3) principal moments along the body axes
    joint_stiffness: np.ndarray  # (nbody, 3)
    joint_damping: np.ndarray    # (nbody, 3)
    joint_lo: np.ndarray         # (nbody, 3)
    joint_hi: np.ndarray         # (nbody, 3)
    joint_limit_k: float
    gravity: np.ndarray
    dt: float

    @property
    def nbody(self) -> int:
        return len(self.body_names)

    @property
    def ndof(self) -> int:
        return 3 * self.nbody

    def dof_names(self) -> list[str]:
        return [f"{b}_{a}" for b in self.body_names for a in AXIS_NAMES]


def build_skeleton(stiffness_scale: float = 1.0, damping_ratio: float = DAMPING_RATIO,
                   dt: float = DT, gravity=GRAVITY) -> Skeleton:
    """Build the default skeleton. ``stiffness_scale`` scales every joint spring."""
    centres = JOINT_CENTRES.copy()
    nbody = len(BODY_NAMES)
    parent_centre = np.vstack([np.zeros(3), centres[:-1]])
    body_pos = centres - parent_centre
    com = np.zeros((nbody, 3))
    inertia = np.zeros((nbody, 3))
    a, b = NECK_SEMI_AXES
    for i in range(nbody - 1):
        h = centres[i + 1, 2] - centres[i, 2]
        mid = 0.5 * (centres[i] + centres[i + 1]) - centres[i]
        com[i] = mid + np.array([-VERTEBRA_COM_POSTERIOR, 0.0, 0.0])
        m = BODY_MASS[i]
        inertia[i] = [m * (b * b / 4 + h * h / 12), m * (a * a / 4 + h * h / 12),
                      m * (a * a + b * b) / 4]
    sa, sb, sc = SKULL_SEMI_AXES
    ms = BODY_MASS[-1]
    com[-1] = SKULL_COM
    inertia[-1] = [ms * (sb**2 + sc**2) / 5, ms * (sa**2 + sc**2) / 5, ms * (sa**2 + sb**2) / 5]
    k = JOINT_STIFFNESS * stiffness_scale
    return Skeleton(
        body_names=BODY_NAMES,
        joint_centres=centres,
        body_pos=body_pos,
        body_mass=BODY_MASS.copy(),
        body_com=com,
        body_inertia=inertia,
        joint_stiffness=k,
        joint_damping=damping_ratio * JOINT_STIFFNESS,
        joint_lo=-JOINT_RANGE.copy(),
        joint_hi=JOINT_RANGE.copy(),
        joint_limit_k=JOINT_LIMIT_K,
        gravity=np.asarray(gravity, dtype=float),
        dt=float(dt),
    )
