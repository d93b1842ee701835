"""Named landmark sets: the iBUG 300-W 68-point scheme and anatomical points (host side).

Landmarks are vertex indices into a face mesh. Two vocabularies share one dictionary:

- ``"ibug00"`` ... ``"ibug67"``: the iBUG 300-W / dlib 68-point scheme used by 2D face trackers.
  Point 0 is on the subject's **right** (image left in a frontal photo), the jaw runs 0-16 from
  the right ear to the left ear, brows 17-26, nose 27-35, eyes 36-47, lips 48-67 (inner lip
  60-67).
- anatomical names after Farkas (``"pronasale"``, ``"cheilion_l"``, ...). ``_l`` / ``_r`` are the
  subject's left (+x) and right (-x).

Some anatomical points coincide with iBUG points by definition (``IBUG_ALIASES``): a landmark
file may give either name and :func:`resolve_landmarks` fills in the other.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from facejax.errors import FacejaxError

NUM_IBUG = 68

# Region of each iBUG point, in scheme order (index -> short description).
_IBUG_REGIONS = (
    [f"jaw{i:02d}" for i in range(17)]
    + [f"brow_r{i}" for i in range(5)]
    + [f"brow_l{i}" for i in range(5)]
    + [f"nose_bridge{i}" for i in range(4)]
    + [f"nose_base{i}" for i in range(5)]
    + [f"eye_r{i}" for i in range(6)]
    + [f"eye_l{i}" for i in range(6)]
    + [f"lip_outer{i:02d}" for i in range(12)]
    + [f"lip_inner{i}" for i in range(8)]
)
IBUG_REGIONS: tuple[str, ...] = tuple(_IBUG_REGIONS)
assert len(IBUG_REGIONS) == NUM_IBUG

IBUG_NAMES: tuple[str, ...] = tuple(f"ibug{i:02d}" for i in range(NUM_IBUG))

# Anatomical points that are by definition an iBUG point (name -> iBUG index).
IBUG_ALIASES: dict[str, int] = {
    "gnathion": 8,
    "nasion": 27,
    "pronasale": 30,
    "alare_r": 31,
    "subnasale": 33,
    "alare_l": 35,
    "exocanthion_r": 36,
    "endocanthion_r": 39,
    "endocanthion_l": 42,
    "exocanthion_l": 45,
    "cheilion_r": 48,
    "crista_philtri_r": 50,
    "labrale_superius": 51,
    "crista_philtri_l": 52,
    "cheilion_l": 54,
    "labrale_inferius": 57,
    "commissure_r": 60,
    "stomion": 62,
    "commissure_l": 64,
    "stomion_lower": 66,
}

# Anatomical points that are not iBUG points (midline first, then bilateral pairs).
EXTRA_NAMES: tuple[str, ...] = (
    "trichion",
    "forehead",
    "glabella",
    "mid_philtrum",
    "sublabiale",
    "pogonion",
    "menton",
    "palpebrale_superius_l",
    "palpebrale_superius_r",
    "palpebrale_inferius_l",
    "palpebrale_inferius_r",
    "supraorbital_l",
    "supraorbital_r",
    "orbitale_l",
    "orbitale_r",
    "infraorbital_l",
    "infraorbital_r",
    "zygion_l",
    "zygion_r",
    "malar_l",
    "malar_r",
    "masseter_l",
    "masseter_r",
    "gonion_l",
    "gonion_r",
    "frontotemporale_l",
    "frontotemporale_r",
    "tmj_l",
    "tmj_r",
)

ANATOMICAL_NAMES: tuple[str, ...] = tuple(IBUG_ALIASES) + EXTRA_NAMES
ALL_NAMES: tuple[str, ...] = IBUG_NAMES + ANATOMICAL_NAMES

# What annotate_face needs to place the skull (each may also be given by its iBUG alias).
REQUIRED_FOR_ANNOTATION: tuple[str, ...] = (
    "nasion",
    "pronasale",
    "subnasale",
    "stomion",
    "stomion_lower",
    "gnathion",
    "exocanthion_l",
    "exocanthion_r",
    "endocanthion_l",
    "endocanthion_r",
    "cheilion_l",
    "cheilion_r",
)

# Rims of the mouth slit and the eye openings, each ordered by increasing x (subject's right
# to left) and including both corner vertices. Keys are a contract with downstream builders.
RIM_KEYS: tuple[str, ...] = (
    "eyelid_upper_l",
    "eyelid_lower_l",
    "eyelid_upper_r",
    "eyelid_lower_r",
    "lip_upper",
    "lip_lower",
)

# iBUG points each rim passes through, in rim order (increasing x).
RIM_IBUG: dict[str, tuple[int, ...]] = {
    "eyelid_upper_r": (36, 37, 38, 39),
    "eyelid_lower_r": (36, 41, 40, 39),
    "eyelid_upper_l": (42, 43, 44, 45),
    "eyelid_lower_l": (42, 47, 46, 45),
    "lip_upper": (60, 61, 62, 63, 64),
    "lip_lower": (60, 67, 66, 65, 64),
}


def ibug_name(i: int) -> str:
    """The landmark key of iBUG point ``i`` (0..67), e.g. ``ibug_name(8) == "ibug08"``."""
    if not 0 <= int(i) < NUM_IBUG:
        raise FacejaxError(f"iBUG landmark index {i} is out of range; expected 0..67")
    return f"ibug{int(i):02d}"


def canonical_name(key: str) -> str | None:
    """Map a user key (``"8"``, ``"ibug08"``, ``"ibug8"``, ``"pronasale"``) to its canonical name.

    Returns None when the key is not a known landmark.
    """
    k = str(key).strip()
    low = k.lower()
    digits = low[4:] if low.startswith("ibug") else low
    if digits.isdigit():
        i = int(digits)
        return f"ibug{i:02d}" if 0 <= i < NUM_IBUG else None
    return low if low in ANATOMICAL_NAMES else None


def resolve_landmarks(landmarks: dict[str, int]) -> dict[str, int]:
    """Canonicalise keys and fill each iBUG point / anatomical alias pair from the other.

    Args:
      landmarks: name -> vertex index, keys already canonical (see :func:`canonical_name`).
    Returns:
      a new dict with both names of every aliased pair present when either was.
    """
    out = {k: int(v) for k, v in landmarks.items()}
    for name, i in IBUG_ALIASES.items():
        key = ibug_name(i)
        if key in out and name not in out:
            out[name] = out[key]
        elif name in out and key not in out:
            out[key] = out[name]
    return out


def missing_required(landmarks: dict[str, int]) -> list[str]:
    """Names in :data:`REQUIRED_FOR_ANNOTATION` that ``landmarks`` lacks (after aliasing)."""
    res = resolve_landmarks(landmarks)
    return [n for n in REQUIRED_FOR_ANNOTATION if n not in res]


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(nb, 2) directed boundary edges (as they run in their one triangle)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return e[cnt[inv.ravel()] == 1]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops of a manifold triangle mesh, each an ordered (k,) vertex-index array.

    Loops run with the mesh on their left (the direction the boundary edges have in their
    triangles). Vertices where two loops touch are followed greedily, which is enough for the
    open masks handled here.
    """
    be = boundary_edges(np.asarray(faces))
    nxt: dict[int, list[int]] = {}
    for a, b in be.tolist():
        nxt.setdefault(a, []).append(b)
    loops = []
    unused = {(a, b) for a, b in be.tolist()}
    for a0, b0 in be.tolist():
        if (a0, b0) not in unused:
            continue
        loop = [a0]
        a, b = a0, b0
        while True:
            unused.discard((a, b))
            if b == a0:
                break
            loop.append(b)
            cands = [c for c in nxt.get(b, []) if (b, c) in unused]
            if not cands:
                break
            a, b = b, cands[0]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def _graph_path(vertices: np.ndarray, faces: np.ndarray, stops: list[int]) -> np.ndarray:
    """Shortest edge path on the mesh through ``stops`` in order (Dijkstra on edge lengths)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    g = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    g = g.maximum(g.T)
    path = [stops[0]]
    for a, b in zip(stops[:-1], stops[1:], strict=True):
        _, pred = dijkstra(g, indices=a, return_predecessors=True)
        seg = [b]
        while seg[-1] != a:
            p = pred[seg[-1]]
            if p < 0:
                raise FacejaxError(f"landmark vertices {a} and {b} are not connected by the mesh")
            seg.append(int(p))
        path.extend(seg[::-1][1:])
    return np.array(path, dtype=np.int64)


def find_rims(vertices: np.ndarray, faces: np.ndarray, landmarks: dict[str, int]) -> dict:
    """Rims of the mouth slit and eye openings as ordered vertex-index arrays.

    A rim is the shortest edge path through its iBUG points (:data:`RIM_IBUG`); on a mesh with
    real openings this runs along the hole's boundary, on a closed mouth or eye it follows the
    lip or lid margin. Rims whose iBUG points are missing are left out.

    Returns:
      dict rim key -> (k,) int64 vertex indices ordered by increasing x, corners included.
    """
    res = resolve_landmarks(landmarks)
    rims = {}
    for key in RIM_KEYS:
        names = [ibug_name(i) for i in RIM_IBUG[key]]
        if not all(n in res for n in names):
            continue
        rims[key] = _graph_path(vertices, faces, [res[n] for n in names])
    return rims
