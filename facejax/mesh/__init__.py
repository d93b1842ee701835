"""Host-side face geometry (numpy + trimesh, never traced).

Public API:
  FaceMesh                        the surface contract every builder downstream consumes
  generic_face(level=1)           the bundled procedural face (level 0 ~1.1k, 1 ~4.4k, 2 ~17k verts)
  loop_subdivide(face)            one Loop level, original vertices (and landmarks) kept first
  load_face(mesh, landmarks, units=None), save_face(face, path), save_mesh(...)
  annotate_face(vertices, faces, landmarks, ...), skull_mesh(face)
  write_previews(face, out_dir)   in facejax.mesh.preview (imports matplotlib)
"""

from facejax.mesh.facemesh import FaceMesh
from facejax.mesh.generic import DEFAULT_LEVEL, generic_face
from facejax.mesh.io import load_face, load_landmarks, save_face, save_mesh
from facejax.mesh.landmarks import IBUG_NAMES, ibug_name
from facejax.mesh.skull import annotate_face, skull_mesh
from facejax.mesh.subdivide import loop_subdivide

__all__ = [
    "DEFAULT_LEVEL",
    "FaceMesh",
    "IBUG_NAMES",
    "annotate_face",
    "generic_face",
    "ibug_name",
    "load_face",
    "load_landmarks",
    "loop_subdivide",
    "save_face",
    "save_mesh",
    "skull_mesh",
]
