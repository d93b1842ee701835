"""The host-side face surface every builder downstream consumes (numpy, never traced)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy.spatial import cKDTree

BONE_NORMAL_SIGMA = 0.009  # m, smoothing radius of the skin-to-bone directions


@dataclasses.dataclass(frozen=True, eq=False)
class FaceMesh:
    """A triangulated facial surface with everything the tissue and muscle builders need.

    Coordinates are metres in the face frame: +x toward the subject's left, +y up, +z out of
    the face, origin at the midpoint of the two temporomandibular hinge-axis ends.

    Attributes:
      vertices: (nvert, 3) float64 surface (epidermis) positions, m.
      faces: (nface, 3) int64 triangles, counter-clockwise seen from outside (normals point out).
      uv: (nvert, 2) float64 texture coordinates in [0, 1].
      landmarks: name -> vertex index; iBUG-68 points are named ``"ibug00"`` ... ``"ibug67"``,
        anatomical points by their name (``"pronasale"``, ``"cheilion_l"``, ...).
      thickness: (nvert,) float64 soft-tissue thickness between skin and bone, m.
      mandible: (nvert,) float64 in [0, 1], how much each vertex's bone moves with the mandible.
      hinge: (2, 3) float64 the temporomandibular hinge-axis ends (left, right), m.
      langer: (nvert, 3) float64 unit tangent of Langer's lines at each vertex.
      texture: (H, W, 3) uint8 RGB image addressed by ``uv`` (v = 0 is the image's bottom row).
      level: Loop-subdivision level of this surface (0 = base mesh).
      name: a short label for reports.
      rims: rim name -> (k,) int64 vertex indices along the mouth slit and eye-opening rims,
        ordered by increasing x with both corner vertices included. Keys (where the face has
        them): ``eyelid_upper_l``, ``eyelid_lower_l``, ``eyelid_upper_r``, ``eyelid_lower_r``,
        ``lip_upper``, ``lip_lower``. On a mesh whose mouth or eyes are closed the rims are the
        lip / lid margins (shortest edge paths through the iBUG points).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    landmarks: dict[str, int]
    thickness: np.ndarray
    mandible: np.ndarray
    hinge: np.ndarray
    langer: np.ndarray
    texture: np.ndarray
    level: int = 0
    name: str = "face"
    rims: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def nvert(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def nface(self) -> int:
        return int(self.faces.shape[0])

    @property
    def ibug68(self) -> np.ndarray:
        """(68,) vertex indices of the iBUG 300-W landmarks, in scheme order."""
        return np.array([self.landmarks[f"ibug{i:02d}"] for i in range(68)], dtype=np.int64)

    def vertex_normals(self) -> np.ndarray:
        """(nvert, 3) area-weighted unit outward vertex normals."""
        v, f = self.vertices, self.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        n = np.zeros_like(v)
        for k in range(3):
            np.add.at(n, f[:, k], fn)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    @functools.cached_property
    def bone_normals(self) -> np.ndarray:
        """(nvert, 3) unit outward directions from bone to skin.

        Area-weighted face normals averaged with gaussian weights of width ``BONE_NORMAL_SIGMA``
        (m, in 3D, so across the mouth slit too), so the offset bone surface stays smooth and
        unfolded where the skin curves more tightly than the tissue is thick (nose tip, lips).
        On fine meshes every k-th face stands in for its neighbours (a few thousand sources).
        """
        v, f = self.vertices, self.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 * area * normal
        stride = max(1, len(f) // 4000)
        src = np.arange(0, len(f), stride)
        cen = v[f[src]].mean(axis=1)
        d = cKDTree(v).sparse_distance_matrix(cKDTree(cen), 2.5 * BONE_NORMAL_SIGMA,
                                              output_type="coo_matrix")
        d.data = np.exp(-0.5 * (d.data / BONE_NORMAL_SIGMA) ** 2)
        out = d.tocsr() @ fn[src] + 1e-3 * self.vertex_normals() * np.linalg.norm(fn, axis=1).max()
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)

    def bone_points(self) -> np.ndarray:
        """(nvert, 3) skull points under each vertex: skin minus thickness along bone_normals."""
        return self.vertices - self.thickness[:, None] * self.bone_normals

    def replace(self, **changes) -> FaceMesh:
        return dataclasses.replace(self, **changes)
