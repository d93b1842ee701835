"""Skull annotation from landmarks alone: frame, hinge, tissue thickness, mandible, Langer's lines.

The same code annotates the generic face and any imported face. The method:

1. **Frame.** The generic face's landmark template (:func:`facejax.mesh.layout.template`) is
   fitted to the face's landmarks by a similarity transform (Umeyama 1991) over the rigid
   landmarks (eye corners, nose, mouth corners, lips, chin). The face is then rotated and shifted
   into the face frame (+x subject's left, +y up, +z out, origin at the hinge-axis midpoint); it
   is not rescaled. The fitted scale ``s`` says how big this face is relative to the template.
2. **Hinge.** The temporomandibular hinge-axis ends are the template's (x = +-5 cm on the
   y = z = 0 axis, about 1 cm in front of the tragus) scaled by ``s``.
3. **Thickness.** Regional soft-tissue depths (SCIENCE.md section 1) are attached to anchor
   points of the fitted template and blended per vertex with normalised gaussian weights
   (1.2 cm * s), a smooth interpolant bounded by the anchor values.
4. **Mandible weight.** 1 on the lower lip, chin and jaw, 0 on the upper lip, nose, cheeks and
   cranium, constrained on both sides of a band that follows the mouth line and rises toward
   the ramus, and harmonic (graph Laplacian) inside the band. Because the solve runs on the mesh,
   the two lips of a mouth slit are told apart by topology, not by distance.
5. **Langer's lines.** An analytic axial direction field: horizontal on the forehead, nose and chin,
   circumferential around the eyes and mouth, obliquely down and forward on the cheeks, vertical in
   front of the ears; blended as structure tensors and projected into each tangent plane.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from facejax.errors import FacejaxError
from facejax.mesh import layout as L
from facejax.mesh import shape as S
from facejax.mesh.facemesh import FaceMesh
from facejax.mesh.landmarks import (
    ALL_NAMES,
    find_rims,
    ibug_name,
    missing_required,
    resolve_landmarks,
)
from facejax.mesh.texture import frontal_uv, skin_texture

# Landmarks whose place on the skull varies little between people: used to fit the template.
RIGID_FIT = tuple(ibug_name(i) for i in (8, 27, 28, 29, 30, 31, 33, 35, 36, 39, 42, 45, 48, 51,
                                         54, 57, 62, 66))

# Soft-tissue thickness anchors, mm (SCIENCE.md section 1; nose and lids explained inline).
THICKNESS_MM: dict[str, float] = {
    "trichion": 5.0,
    "forehead": 5.5,  # forehead 5-6 mm
    "frontotemporale_l": 6.0,
    "frontotemporale_r": 6.0,
    "temple_l": 9.0,  # over the temporalis muscle
    "temple_r": 9.0,
    "glabella": 6.0,
    "nasion": 6.5,  # nasion 6-7 mm
    "supraorbital_l": 6.0,  # supraorbital 6 mm
    "supraorbital_r": 6.0,
    "ibug19": 6.0,
    "ibug24": 6.0,
    "ibug17": 6.0,
    "ibug26": 6.0,
    # Lids rest on the eyeball, the support they slide over.
    "palpebrale_superius_l": 5.0,
    "palpebrale_superius_r": 5.0,
    "palpebrale_inferius_l": 5.0,
    "palpebrale_inferius_r": 5.0,
    "exocanthion_l": 6.0,
    "exocanthion_r": 6.0,
    "endocanthion_l": 6.0,
    "endocanthion_r": 6.0,
    "orbitale_l": 6.5,
    "orbitale_r": 6.5,
    "infraorbital_l": 7.0,  # infraorbital 6-8 mm
    "infraorbital_r": 7.0,
    "malar_l": 7.0,  # zygomatic 6-8 mm
    "malar_r": 7.0,
    "zygion_l": 7.0,
    "zygion_r": 7.0,
    "tmj_l": 9.0,
    "tmj_r": 9.0,
    # Nose: thin over the nasal bones, thick where cartilage (modelled as tissue) carries the tip.
    "ibug28": 4.0,
    "nasal_side_l": 4.5,
    "nasal_side_r": 4.5,
    "ibug29": 7.0,
    "pronasale": 13.0,
    "alare_l": 11.0,
    "alare_r": 11.0,
    "subnasale": 12.5,
    "mid_philtrum": 11.5,  # mid-philtrum 11-12 mm
    "labrale_superius": 12.0,  # upper lip 12 mm
    "stomion": 12.0,
    "cheilion_l": 12.0,
    "cheilion_r": 12.0,
    "stomion_lower": 13.0,
    "labrale_inferius": 13.0,  # lower lip 13 mm
    "sublabiale": 11.0,
    "pogonion": 10.5,  # chin 10-11 mm
    "gnathion": 8.0,
    "menton": 7.5,
    "buccal_l": 15.0,  # cheek over the buccal fat pad
    "buccal_r": 15.0,
    "masseter_l": 18.0,  # mid-masseter 16-20 mm
    "masseter_r": 18.0,
    "gonion_l": 12.0,
    "gonion_r": 12.0,
    "ibug06": 9.0,
    "ibug10": 9.0,
}
THICKNESS_SIGMA = 0.012  # blending width at template scale, m


def fit_similarity(src: np.ndarray, dst: np.ndarray):
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991), proper rotation.

    Args:
      src, dst: (k, 3) corresponding points.
    Returns:
      s (float), R (3, 3), t (3,).
    """
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, D, Vt = np.linalg.svd(cov)
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1.0
    R = U @ E @ Vt
    var = np.sum(a**2) / len(src)
    s = float(np.trace(np.diag(D) @ E) / var)
    return s, R, mu_d - s * R @ mu_s


def _gaussian_blend(x: np.ndarray, anchors: np.ndarray, values: np.ndarray, sigma: float):
    """Normalised gaussian (Shepard-like) interpolation of anchor values at points ``x``."""
    d2 = np.sum((x[:, None, :] - anchors[None, :, :]) ** 2, axis=-1)
    w = np.exp(-(d2 - d2.min(axis=1, keepdims=True)) / (2.0 * sigma**2))
    return (w @ values) / w.sum(axis=1)


def tissue_thickness(x: np.ndarray, tmpl: dict[str, np.ndarray], scale: float) -> np.ndarray:
    """(n,) soft-tissue thickness, m, at face-frame points ``x`` (n, 3)."""
    names = [n for n in THICKNESS_MM if n in tmpl]
    anchors = np.array([tmpl[n] for n in names])
    vals = np.array([THICKNESS_MM[n] for n in names]) * 1e-3 * scale
    return _gaussian_blend(x, anchors, vals, THICKNESS_SIGMA * scale)


def _laplacian(nvert: int, faces: np.ndarray) -> sp.csr_matrix:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    W = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nvert, nvert))
    W = (W + W.T).tocsr()
    return (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()


def mandible_weight(x: np.ndarray, faces: np.ndarray, tmpl: dict[str, np.ndarray], scale: float,
                    rims: dict[str, np.ndarray]) -> np.ndarray:
    """(n,) weight in [0, 1] of how much each vertex's bone moves with the mandible."""
    u = x / scale  # template scale
    ax = np.abs(u[:, 0])
    st = 0.5 * (tmpl["stomion"][1] + tmpl["stomion_lower"][1]) / scale
    xc = 0.5 * (abs(tmpl["cheilion_l"][0]) + abs(tmpl["cheilion_r"][0])) / scale
    # Separating line: the mouth line, then rising from the mouth corners toward the ramus
    # (below the zygomatic arch), flat behind it.
    rise = np.clip((ax - xc) / (0.050 - xc), 0.0, 1.0)
    y_sep = st + rise * (-0.015 - st)
    half = 0.002 + 0.010 * np.clip((ax - (xc - 0.006)) / 0.018, 0.0, 1.0)
    fixed = np.full(len(x), np.nan)
    fixed[u[:, 1] > y_sep + half] = 0.0
    fixed[u[:, 1] < y_sep - half] = 1.0
    up, lo = rims.get("lip_upper"), rims.get("lip_lower")
    if up is not None and lo is not None:
        corners = {int(up[0]), int(up[-1])}
        fixed[[v for v in up.tolist() if v not in corners]] = 0.0
        fixed[[v for v in lo.tolist() if v not in corners]] = 1.0
    free = np.isnan(fixed)
    out = np.where(free, 0.0, fixed)
    if free.any():
        Lap = _laplacian(len(x), faces)
        A = Lap[free][:, free]
        b = -Lap[free][:, ~free] @ fixed[~free]
        # Free vertices in a component with no constraint get a tiny pull to 0.5.
        A = A + sp.identity(A.shape[0]) * 1e-9
        out[free] = spsolve(A.tocsc(), b + 1e-9 * 0.5)
    return np.clip(out, 0.0, 1.0)


def _tensor(d: np.ndarray) -> np.ndarray:
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
    return d[..., :, None] * d[..., None, :]


def langer_lines(x: np.ndarray, normals: np.ndarray, tmpl: dict[str, np.ndarray],
                 scale: float) -> np.ndarray:
    """(n, 3) unit tangents along Langer's lines (an axial field: the sign is arbitrary)."""
    u = x / scale
    n = len(u)
    ex = np.tile([1.0, 0.0, 0.0], (n, 1))
    T = np.zeros((n, 3, 3))
    wsum = np.zeros(n)

    def add(w, d):
        nonlocal T, wsum
        T += w[:, None, None] * _tensor(d)
        wsum += w

    def g(c, sx, sy):
        return np.exp(-0.5 * (((u[:, 0] - c[0]) / sx) ** 2 + ((u[:, 1] - c[1]) / sy) ** 2))

    add(np.full(n, 0.05), ex)  # background: horizontal
    add(1.0 / (1.0 + np.exp(-(u[:, 1] - (S.Y_GLABELLA + 0.004)) / 0.004)), ex)  # forehead
    add(g((0.0, S.Y_NASION - 0.025), 0.010, 0.020), ex)  # nose: across
    add(g((0.0, S.Y_GNATHION + 0.010), 0.018, 0.012), ex)  # chin
    for key in ("eye_l", "eye_r"):
        c = tmpl[key] / scale
        circ = np.stack([-(u[:, 1] - c[1]), u[:, 0] - c[0], np.zeros(n)], axis=1)
        add(1.3 * g(c, 0.016, 0.012), circ)
    c = tmpl["mouth"] / scale
    a2, b2 = 0.030**2, 0.020**2
    circ = np.stack([-(u[:, 1] - c[1]) / b2, (u[:, 0] - c[0]) / a2, np.zeros(n)], axis=1)
    add(1.5 * g(c, 0.022, 0.016), circ)
    side = np.sign(u[:, 0])
    cheek = np.stack([-0.5 * side, -0.85 * np.ones(n), 0.3 * np.ones(n)], axis=1)
    add(g((0.040, S.Y_SUBNASALE - 0.005), 0.014, 0.020) + g((-0.040, S.Y_SUBNASALE - 0.005),
                                                             0.014, 0.020), cheek)
    pre = 1.0 / (1.0 + np.exp(-(np.abs(u[:, 0]) - 0.060) / 0.004))
    add(pre * np.exp(-0.5 * (u[:, 1] / 0.03) ** 2), np.tile([0.0, 1.0, 0.0], (n, 1)))
    # Project the tensor into the tangent plane and take its principal direction.
    P = np.eye(3)[None] - normals[:, :, None] * normals[:, None, :]
    Tt = P @ T @ P
    _, vecs = np.linalg.eigh(Tt)
    d = vecs[:, :, -1]
    d = d - np.sum(d * normals, axis=1, keepdims=True) * normals
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def annotate_face(vertices: np.ndarray, faces: np.ndarray, landmarks: dict[str, int], *,
                  uv: np.ndarray | None = None, texture: np.ndarray | None = None,
                  name: str = "face", rims: dict | None = None, level: int = 0,
                  fill_landmarks: bool = True) -> FaceMesh:
    """Build a complete :class:`FaceMesh` from a surface and its landmarks.

    Args:
      vertices: (n, 3) positions, metres, any rigid placement (it is moved into the face frame).
      faces: (m, 3) triangles.
      landmarks: name -> vertex index (canonical names; iBUG / anatomical aliases are filled in).
      uv: (n, 2) texture coordinates; default: the frontal projection the procedural texture uses.
      texture: (H, W, 3) uint8; default: the procedural skin texture.
      rims: rim name -> vertex indices; default: found with :func:`landmarks.find_rims`.
      fill_landmarks: add missing anatomical landmarks at the vertex nearest their fitted
        template position (skipped when none lies within 1 cm * scale).
    Returns:
      the annotated FaceMesh in the face frame.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    lm = resolve_landmarks(landmarks)
    missing = missing_required(lm)
    if missing:
        raise FacejaxError(f"landmarks missing for skull annotation: {', '.join(missing)}")
    tmpl0 = L.template()
    fit = [n for n in RIGID_FIT if n in lm]
    s, R, t = fit_similarity(np.array([tmpl0[n] for n in fit]), v[[lm[n] for n in fit]])
    v = (v - t) @ R  # into the template frame, keeping this face's size
    tmpl = {k: s * p for k, p in tmpl0.items()}
    # Outward orientation: normals must agree with the face's +z near the front.
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    front = v[f].mean(axis=1)[:, 2] > 0.5 * s * tmpl0["cheilion_l"][2]
    if np.sum(fn[front, 2]) < 0:
        f = f[:, ::-1].copy()
    if fill_landmarks:
        tree = cKDTree(v)
        for key in ALL_NAMES:
            if key in lm or key not in tmpl:
                continue
            d, i = tree.query(tmpl[key])
            if d < 0.01 * s:
                lm[key] = int(i)
        lm = resolve_landmarks(lm)
    if rims is None:
        rims = find_rims(v, f, lm)
    normals = vertex_normals(v, f)
    thickness = tissue_thickness(v, tmpl, s)
    mandible = mandible_weight(v, f, tmpl, s, rims)
    langer = langer_lines(v, normals, tmpl, s)
    hinge = np.array([tmpl["hinge_l"], tmpl["hinge_r"]])
    if uv is None:
        uv = frontal_uv(v / s)
    if texture is None:
        texture = skin_texture()
    return FaceMesh(
        vertices=v,
        faces=f,
        uv=np.asarray(uv, dtype=np.float64),
        landmarks={k: int(i) for k, i in lm.items()},
        thickness=thickness,
        mandible=mandible,
        hinge=hinge,
        langer=langer,
        texture=np.asarray(texture, dtype=np.uint8),
        level=level,
        name=name,
        rims={k: np.asarray(r, dtype=np.int64) for k, r in rims.items()},
    )


def skull_mesh(face: FaceMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bone surface under the skin, split into cranium/maxilla and mandible.

    Returns:
      bone_vertices (n, 3) m (``face.bone_points()``), faces (m, 3) the skin's triangulation, and
      is_mandible (n,) bool per bone vertex (mandible weight > 0.5): rotate those vertices about
      ``face.hinge`` to open the jaw. A triangle belongs to the mandible when all three of its
      vertices do (``is_mandible[faces].all(axis=1)``); the band of mixed triangles between the
      two parts is the (soft) gap around the occlusal line.
    """
    bone = face.bone_points()
    return bone, np.array(face.faces, dtype=np.int64), face.mandible > 0.5
