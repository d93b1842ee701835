"""The 72 neck muscles: polyline paths through points fixed on bodies, lengths, moment arms.

Host side (numpy): :func:`build_muscles` lays out the catalogue of SCIENCE.md §5 (after Lee &
Terzopoulos 2006) in three layers — 48 deep (16 longus colli, 16 erector, 16 rotator: at each of
the 8 joints a left/right flexor, extensor and rotator, so every joint can be driven about all
three axes both ways), 12 intermediate (4 anterior, 4 posterior and 4 capitis scalene) and 12
superficial (2 sternomastoid, 2 cleido-occipital, 8 trapezius). Each path is a list of points,
each fixed on one body (``-1`` is the thorax/shoulder girdle, fixed with T1). The paths are a
generic anatomical layout built from named bony landmarks; they are not copied from any model.

Traced side (jax): the muscle–tendon length is the polyline length ``l(q) = Σ ‖x_{k+1} − x_k‖``
(exactly what a MuJoCo spatial tendon through sites computes), and the moment arms are
``B(q) = −(∂l/∂q)ᵀ`` by ``jax.jacfwd``. Tendons are rigid: the fibre length is
``l − l_slack`` and ``l̃ = (l − l_slack)/l_opt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jax.ops import segment_sum

from facejax.neck.skeleton import JOINT_LEVELS, Skeleton

THORAX = -1  # body index of the fixed thorax / shoulder girdle (world)

LAYERS = {
    "longus_colli": "deep", "erector": "deep", "rotator": "deep",
    "scalenus_anterior": "intermediate", "scalenus_posterior": "intermediate",
    "scalenus_capitis": "intermediate",
    "sternomastoid": "superficial", "cleido_occipital": "superficial", "trapezius": "superficial",
}
#: Muscle counts per group (SCIENCE.md §5); build_muscles asserts them.
GROUP_COUNTS = {
    "longus_colli": 16, "erector": 16, "rotator": 16,
    "scalenus_anterior": 4, "scalenus_posterior": 4, "scalenus_capitis": 4,
    "sternomastoid": 2, "cleido_occipital": 2, "trapezius": 8,
}

# Maximal isometric forces (N). SCIENCE.md §5 after Mortensen et al. 2018: 18–528 N per muscle,
# ≈ 6.2 kN in all, the acromial trapezius the largest. Values per group are generic choices in
# that range that add up to ≈ 6.2 kN (checked in the tests).
FMAX = {
    "longus_colli": 30.0, "erector": 45.0, "rotator": 30.0,
    "scalenus_anterior": 100.0, "scalenus_posterior": 90.0, "scalenus_capitis": 150.0,
    "sternomastoid": 300.0, "cleido_occipital": 90.0,
    "trapezius": (150.0, 200.0, 300.0, 528.0),
}
#: The suboccipital obliques (rotators of C0–C1 and C1–C2) are stronger than the rotatores
#: lower down: they turn the head at the joint that carries half of the axial rotation.
FMAX_SUBOCCIPITAL_ROTATOR = 60.0
#: Default normalised fibre length in the default pose: on the ascending limb of f_L, so that
#: co-contraction stiffens the joints (an antagonist pair then resists rotation).
NEUTRAL_NORM_LENGTH = 0.9
#: Optimal fibre lengths are clipped to the published range 1.7–12.7 cm (SCIENCE.md §5); the rest
#: of a long path is rigid tendon.
LOPT_RANGE = (0.017, 0.127)
#: Maximal shortening velocity in optimal lengths per second (DeGroote 2016 / OpenSim default).
VMAX = 10.0
#: Activation / deactivation time constants (s): SCIENCE.md §4, τ_act ≈ 10–15 ms, τ_deact ≈ 40–60.
TAU_ACT = 0.012
TAU_DEACT = 0.045
#: Width of the smooth blend between the two time constants (in u − a).
ACT_SMOOTHING = 0.1


def _levels(skel: Skeleton) -> dict[int, np.ndarray]:
    """Mid-height centre of each vertebral segment (world), keyed by body index; -1 is T1."""
    c = skel.joint_centres
    mids = {THORAX: np.array([-0.002, 0.0, -0.009])}
    for i in range(skel.nbody - 1):
        mids[i] = 0.5 * (c[i] + c[i + 1])
    return mids


def _vertebra_landmark(mids, body: int, name: str, s: float) -> np.ndarray:
    """Named landmark of a vertebra (world, default pose); ``s`` = +1 left, −1 right."""
    m = mids[body]
    tp_width = 0.035 if body == 6 else 0.026      # C1 has the widest transverse processes
    offsets = {
        "ant": (0.009, 0.006 * s, 0.0),            # anterior vertebral body (longus colli)
        "tp": (-0.004, tp_width * s, 0.0),         # transverse process tip
        "tp_ant": (0.002, tp_width * s, 0.0),      # anterior tubercle (scalenus anterior)
        "tp_post": (-0.008, tp_width * s, 0.0),    # posterior tubercle (scalenus posterior)
        "lam": (-0.022, 0.012 * s, 0.0),           # lamina / articular pillar (erector)
        "lam_lat": (-0.030, 0.022 * s, 0.0),       # posterolateral, under the splenius
        "sp": (-0.040, 0.004 * s, -0.006),         # spinous process tip
        "nuchal": (-0.055, 0.030 * s, 0.0),        # nuchal fascia over the segment (trapezius)
    }
    return m + np.array(offsets[name])


def _skull_landmark(name: str, s: float) -> np.ndarray:
    pts = {
        "basi": (0.030, 0.008 * s, 0.128),         # basiocciput (longus capitis)
        "occ_low": (-0.030, 0.015 * s, 0.140),     # inferior nuchal line (rectus cap. posterior)
        "occ_oblique": (-0.025, 0.035 * s, 0.145),  # obliquus capitis superior insertion
        "mastoid": (0.000, 0.050 * s, 0.130),      # mastoid process (sternomastoid)
        "mastoid_post": (-0.008, 0.048 * s, 0.135),
        "nuchal_sup": (-0.050, 0.040 * s, 0.165),  # superior nuchal line, lateral
        "inion": (-0.065, 0.012 * s, 0.170),       # external occipital protuberance
    }
    return np.array(pts[name])


def _thorax_landmark(name: str, s: float) -> np.ndarray:
    pts = {
        "sternum": (0.070, 0.015 * s, -0.040),     # manubrium, beside the jugular notch
        "clav_med": (0.065, 0.045 * s, -0.025),    # medial third of the clavicle
        "clav_lat": (0.010, 0.130 * s, -0.010),    # lateral third of the clavicle
        "acromion": (-0.020, 0.170 * s, -0.020),
        "rib1": (0.040, 0.045 * s, -0.025),        # first rib, scalene tubercle
        "rib2": (0.000, 0.065 * s, -0.035),        # second rib
        "t3_sp": (-0.060, 0.004 * s, -0.050),      # T2–T3 spinous processes
    }
    return np.array(pts[name])


@dataclass(frozen=True)
class MuscleSpec:
    """Host-side muscle catalogue: every array is numpy."""

    names: tuple[str, ...]
    groups: tuple[str, ...]
    point_body: np.ndarray   # (npoint,) int, −1 = thorax
    point_pos: np.ndarray    # (npoint, 3) in the body frame
    point_muscle: np.ndarray  # (npoint,) int
    seg_a: np.ndarray        # (nseg,) int, point index
    seg_b: np.ndarray
    seg_muscle: np.ndarray
    fmax: np.ndarray         # (nmuscle,) N
    lopt: np.ndarray         # m
    slack: np.ndarray        # m
    vmax: np.ndarray         # l_opt / s
    tau_act: np.ndarray      # s
    tau_deact: np.ndarray    # s
    rest_length: np.ndarray  # path length in the default pose (m)

    @property
    def nmuscle(self) -> int:
        return len(self.names)

    def layers(self) -> tuple[str, ...]:
        return tuple(LAYERS[g] for g in self.groups)


def _catalogue(skel: Skeleton):
    """Yield (name, group, fmax, [(body, world point), ...]) for the 72 muscles."""
    mids = _levels(skel)
    skull, c1, c2 = 7, 6, 5
    sides = (("l", 1.0), ("r", -1.0))

    def v(body, name, s):
        return (body, _vertebra_landmark(mids, body, name, s))

    def sk(name, s):
        return (skull, _skull_landmark(name, s))

    def th(name, s):
        return (THORAX, _thorax_landmark(name, s))

    # deep layer: one flexor, extensor and rotator per side at each joint
    for i, lev in enumerate(JOINT_LEVELS):
        p = i - 1  # parent body (−1 = T1, part of the thorax)
        for sname, s in sides:
            top_ant = sk("basi", s) if i == skull else v(i, "ant", s)
            yield f"longus_colli_{lev}_{sname}", "longus_colli", [v(p, "ant", s), top_ant]
            top_lam = sk("occ_low", s) if i == skull else v(i, "lam", s)
            yield f"erector_{lev}_{sname}", "erector", [v(p, "lam", s), top_lam]
            if i == skull:      # obliquus capitis superior: C1 transverse process → occiput
                path = [v(c1, "tp", s), sk("occ_oblique", s)]
            elif i == c1:       # obliquus capitis inferior: C2 spinous process → C1 transverse
                path = [v(c2, "sp", s), v(c1, "tp", s)]
            else:               # rotatores: transverse process below → spinous process above
                path = [v(p, "tp", s), v(i, "sp", s)]
            yield f"rotator_{lev}_{sname}", "rotator", path
    # intermediate layer
    for sname, s in sides:
        for body, tag in ((3, "c4"), (1, "c6")):
            yield (f"scalenus_anterior_{tag}_{sname}", "scalenus_anterior",
                   [th("rib1", s), v(body, "tp_ant", s)])
        for body, tag in ((2, "c5"), (0, "c7")):
            yield (f"scalenus_posterior_{tag}_{sname}", "scalenus_posterior",
                   [th("rib2", s), v(body, "tp_post", s)])
        # capitis slips: a longissimus-capitis-like path up the transverse processes and a
        # splenius-capitis-like path from the upper thoracic spines, both with via points
        yield (f"scalenus_capitis_1_{sname}", "scalenus_capitis",
               [v(THORAX, "tp", s), v(1, "tp_post", s), v(3, "tp_post", s), v(5, "tp_post", s),
                sk("mastoid_post", s)])
        yield (f"scalenus_capitis_2_{sname}", "scalenus_capitis",
               [th("t3_sp", s), v(0, "lam_lat", s), v(2, "lam_lat", s), v(4, "lam_lat", s),
                sk("nuchal_sup", s)])
    # superficial layer
    for sname, s in sides:
        yield f"sternomastoid_{sname}", "sternomastoid", [th("sternum", s), sk("mastoid", s)]
        yield (f"cleido_occipital_{sname}", "cleido_occipital",
               [th("clav_med", s), sk("nuchal_sup", s)])
        yield (f"trapezius_1_{sname}", "trapezius",
               [sk("inion", s), v(3, "nuchal", s), th("clav_lat", s)])
        yield (f"trapezius_2_{sname}", "trapezius",
               [v(c2, "sp", s), v(2, "nuchal", s), th("clav_lat", s)])
        yield f"trapezius_3_{sname}", "trapezius", [v(2, "sp", s), th("acromion", s)]
        yield f"trapezius_4_{sname}", "trapezius", [v(0, "sp", s), th("acromion", s)]


def build_muscles(skel: Skeleton, neutral_norm_length: float = NEUTRAL_NORM_LENGTH,
                  vmax: float = VMAX, fmax_scale: float = 1.0) -> MuscleSpec:
    """Lay out the 72 muscles on ``skel`` and size their fibres (host side)."""
    names, groups, fmax = [], [], []
    pb, pp, pm, sa, sb, sm, rest = [], [], [], [], [], [], []
    trap_count = {"l": 0, "r": 0}
    for m, (name, group, path) in enumerate(_catalogue(skel)):
        names.append(name)
        groups.append(group)
        if group == "trapezius":
            side = name[-1]
            fmax.append(FMAX["trapezius"][trap_count[side]])
            trap_count[side] += 1
        elif group == "rotator" and name.split("_")[1] in ("c0c1", "c1c2"):
            fmax.append(FMAX_SUBOCCIPITAL_ROTATOR)
        else:
            fmax.append(FMAX[group])
        start = len(pb)
        world = []
        for body, x in path:
            origin = np.zeros(3) if body == THORAX else skel.joint_centres[body]
            pb.append(body)
            pp.append(x - origin)   # body frames are parallel to the world in the default pose
            pm.append(m)
            world.append(x)
        world = np.array(world)
        seglen = np.linalg.norm(np.diff(world, axis=0), axis=1)
        if np.any(seglen < 1e-3):
            raise ValueError(f"muscle {name}: a path segment is shorter than 1 mm")
        bodies = [b for b, _ in path]
        if len(set(bodies)) < 2:
            raise ValueError(f"muscle {name}: all its points are on one body")
        for k in range(len(path) - 1):
            sa.append(start + k)
            sb.append(start + k + 1)
            sm.append(m)
        rest.append(seglen.sum())
    counts = {g: groups.count(g) for g in GROUP_COUNTS}
    assert counts == GROUP_COUNTS, counts
    rest = np.array(rest)
    lopt = np.clip(rest / neutral_norm_length, *LOPT_RANGE)
    lopt = np.minimum(lopt, rest / neutral_norm_length)
    slack = rest - neutral_norm_length * lopt
    n = len(names)
    return MuscleSpec(
        names=tuple(names), groups=tuple(groups),
        point_body=np.array(pb, dtype=np.int32), point_pos=np.array(pp),
        point_muscle=np.array(pm, dtype=np.int32),
        seg_a=np.array(sa, dtype=np.int32), seg_b=np.array(sb, dtype=np.int32),
        seg_muscle=np.array(sm, dtype=np.int32),
        fmax=np.array(fmax) * fmax_scale, lopt=lopt, slack=slack,
        vmax=np.full(n, vmax), tau_act=np.full(n, TAU_ACT), tau_deact=np.full(n, TAU_DEACT),
        rest_length=rest,
    )


# --------------------------------------------------------------------------------------------
# traced side
# --------------------------------------------------------------------------------------------


def safe_norm(x, axis=-1):
    """‖x‖ with a finite gradient at x = 0 (double ``where``, as in jax-md's ``safe_mask``)."""
    sq = jnp.sum(x * x, axis=axis)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def path_lengths(points_world, seg_a, seg_b, seg_muscle, nmuscle: int):
    """Muscle–tendon lengths (m), shape ``(nmuscle,)``, from world point positions (npoint, 3)."""
    seg = safe_norm(points_world[seg_b] - points_world[seg_a])
    return segment_sum(seg, seg_muscle, num_segments=nmuscle, indices_are_sorted=True)
