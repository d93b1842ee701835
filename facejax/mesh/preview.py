"""Shaded preview images of a face mesh (matplotlib, Agg): the quality check a person looks at.

Triangles are drawn back to front (painter's algorithm) with back faces culled, coloured by the
texture at their centroid's UV (or flat skin) times Lambert shading from a key and a fill light.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from scipy.ndimage import gaussian_filter

from facejax.atomic import atomic_path  # noqa: E402
from facejax.mesh.facemesh import FaceMesh  # noqa: E402

# View name -> (yaw about +y in degrees; 0 looks at the face from +z).
VIEWS = {"front": 0.0, "three_quarter": 35.0, "profile": 90.0}


def _rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def _face_colours(face: FaceMesh, textured: bool) -> np.ndarray:
    if not textured or face.texture is None or face.texture.size == 0:
        return np.tile(np.array([0.85, 0.68, 0.58]), (face.nface, 1))

    uv = face.uv[face.faces].mean(axis=1)
    h, w = face.texture.shape[:2]
    # Average the texture over about a triangle's footprint, not one texel (no speckle).
    e1 = face.uv[face.faces[:, 1]] - face.uv[face.faces[:, 0]]
    e2 = face.uv[face.faces[:, 2]] - face.uv[face.faces[:, 0]]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    sigma = 0.35 * np.sqrt(np.median(area) * h * w)
    tex = gaussian_filter(face.texture[..., :3].astype(float), (sigma, sigma, 0))
    j = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
    i = np.clip(((1.0 - uv[:, 1]) * h).astype(int), 0, h - 1)
    return tex[i, j] / 255.0


def render_view(face: FaceMesh, ax, yaw_deg: float, *, textured: bool = True,
                landmarks: bool = False, edges: bool = False, values: np.ndarray | None = None,
                cmap: str = "viridis") -> None:
    """Draw one view of ``face`` into matplotlib axes ``ax``.

    Args:
      yaw_deg: rotation of the head about +y; 90 shows the subject's left side... seen from +x,
        i.e. a profile with the face pointing left in the image. 0 is frontal.
      values: optional (nvert,) scalar to colour by instead of the texture.
    """
    R = _rot_y(yaw_deg)
    v = face.vertices @ R.T  # camera looks along -z at the rotated head
    f = face.faces
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    vis = n[:, 2] > 0.0
    key = np.array([0.45, 0.55, 0.70])
    key /= np.linalg.norm(key)
    fill = np.array([-0.6, -0.1, 0.8])
    fill /= np.linalg.norm(fill)
    shade = 0.18 + 0.72 * np.clip(n @ key, 0, None) + 0.22 * np.clip(n @ fill, 0, None)
    if values is not None:
        vals = np.asarray(values)[f].mean(axis=1)
        lo, hi = np.nanmin(vals), np.nanmax(vals)
        col = plt.get_cmap(cmap)((vals - lo) / max(hi - lo, 1e-300))[:, :3]
    else:
        col = _face_colours(face, textured)
    col = np.clip(col * shade[:, None], 0, 1)
    order = np.argsort(tri[:, :, 2].mean(axis=1))
    order = order[vis[order]]
    pc = PolyCollection(tri[order][:, :, :2], facecolors=col[order],
                        edgecolors=(0, 0, 0, 0.25) if edges else "face",
                        linewidths=0.2 if edges else 0.3)
    ax.add_collection(pc)
    if landmarks:
        idx = np.array(list(face.landmarks.values()))
        p = v[idx]
        nv = face.vertex_normals() @ R.T
        front = nv[idx, 2] > -0.2
        ax.scatter(p[front, 0], p[front, 1], s=4, c="cyan", zorder=5, linewidths=0)
    lo, hi = v.min(axis=0), v.max(axis=0)
    c = 0.5 * (lo + hi)
    r = 0.55 * max(hi[0] - lo[0], hi[1] - lo[1])
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_aspect("equal")
    ax.axis("off")


def _langer_strokes(face: FaceMesh, ax, yaw_deg: float, every: int) -> None:
    R = _rot_y(yaw_deg)
    v = face.vertices @ R.T
    d = face.langer @ R.T
    nv = face.vertex_normals() @ R.T
    sel = np.arange(0, face.nvert, every)
    sel = sel[nv[sel, 2] > 0.3]
    L = 0.0035
    seg = np.stack([v[sel, :2] - L * d[sel, :2], v[sel, :2] + L * d[sel, :2]], axis=1)
    ax.add_collection(LineCollection(seg, colors="k", linewidths=0.6, zorder=6))


def write_maps(face: FaceMesh, out_dir, *, dpi: int = 130) -> Path:
    """One PNG with the skull annotation: thickness (mm), mandible weight, Langer's lines."""
    out_dir = Path(out_dir)
    fig, axs = plt.subplots(2, 3, figsize=(13, 9))
    for row, yaw in enumerate((0.0, 90.0)):
        render_view(face, axs[row, 0], yaw, values=face.thickness * 1e3, cmap="magma")
        render_view(face, axs[row, 1], yaw, values=face.mandible, cmap="coolwarm")
        render_view(face, axs[row, 2], yaw, textured=False)
        _langer_strokes(face, axs[row, 2], yaw, every=max(1, face.nvert // 1500))
    lo, hi = face.thickness.min() * 1e3, face.thickness.max() * 1e3
    axs[0, 0].set_title(f"tissue thickness {lo:.1f}-{hi:.1f} mm")
    axs[0, 1].set_title("mandible weight 0-1")
    axs[0, 2].set_title("Langer's lines")
    return _save(fig, out_dir / f"{face.name}_maps.png", dpi)


def _save(fig, path: Path, dpi: int) -> Path:
    """Write ``fig`` to ``path`` atomically and close it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", facecolor="white")
    plt.close(fig)
    return path


def write_previews(face: FaceMesh, out_dir, *, landmarks: bool = True, dpi: int = 160,
                   edges: bool = False, maps: bool = False) -> list[Path]:
    """Write front, three-quarter and profile PNGs (textured), plus a landmark overlay sheet.

    With ``maps=True`` also the skull-annotation sheet of :func:`write_maps`.

    Returns:
      the written paths.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, yaw in VIEWS.items():
        fig, ax = plt.subplots(figsize=(5, 5))
        render_view(face, ax, yaw, edges=edges)
        paths.append(_save(fig, out_dir / f"{face.name}_{name}.png", dpi))
    if landmarks:
        fig, axs = plt.subplots(1, 2, figsize=(10, 5))
        render_view(face, axs[0], 0.0, textured=False, landmarks=True, edges=True)
        render_view(face, axs[1], 90.0, textured=False, landmarks=True, edges=True)
        paths.append(_save(fig, out_dir / f"{face.name}_landmarks.png", dpi))
    if maps:
        paths.append(write_maps(face, out_dir))
    return paths
