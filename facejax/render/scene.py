"""Rendering a simulated face: framing camera, textured skin, eyes with gaze, head pose (numpy).

One :class:`FaceRenderer` per clip: it frames the face once (so the camera does not move
between frames) and renders the skin of each frame with the face texture and both eyeballs
looking along the frame's gaze. The head pose is folded into the camera
(:func:`facejax.render.camera.posed_camera`), so vertices are never moved for it.
"""

from __future__ import annotations

import contextlib
import math

import cv2
import numpy as np

from facejax.face.eyes import SIDES, eye_geometry, gaze_direction
from facejax.mesh.facemesh import FaceMesh
from facejax.render.camera import frontal_camera, posed_camera, project
from facejax.render.raster import Mesh, Renderer, eye_sphere


def eye_meshes(face: FaceMesh, yaw: float = 0.0, pitch: float = 0.0, transform=None) -> list:
    """Renderable eyeballs (:func:`facejax.render.raster.eye_sphere`) looking along the gaze.

    transform: optional (R (3, 3), t (3,)) rigid head pose applied to the eyes.
    Empty for a face without canthus landmarks.
    """
    need = [f"{c}canthion_{side}" for c in ("endo", "exo") for side in SIDES]
    if not all(k in face.landmarks for k in need):
        return []  # a mesh without eye landmarks: nothing to place the eyes by
    c, r = eye_geometry(face)
    g = gaze_direction(yaw, pitch)
    if transform is not None:
        rot, t = transform
        c = c @ np.asarray(rot).T + t
        g = np.asarray(rot) @ g
    return [eye_sphere(c[k], r[k], g, iris_radius=0.5 * r[k], pupil_radius=0.2 * r[k])
            for k in range(2)]


def framing_camera(face: FaceMesh, width: int, height: int, fov_deg: float = 25.0,
                   margin: float = 1.15):
    """A frontal camera whose view holds the whole face with ``margin`` around it."""
    lo, hi = face.vertices.min(0), face.vertices.max(0)
    target = tuple(0.5 * (lo + hi))
    aspect = width / height
    extent = margin * max((hi[0] - lo[0]) / aspect, hi[1] - lo[1])
    dist = 0.5 * extent / math.tan(math.radians(fov_deg / 2)) + 0.5 * (hi[2] - lo[2])
    return frontal_camera(width, height, distance=dist, fov_deg=fov_deg, target=target)


def view_pose(face: FaceMesh, yaw_deg: float = 0.0, pitch_deg: float = 0.0):
    """``(rvec (3,), tvec (3,))``: a head pose for :meth:`FaceRenderer.render` that shows the
    face from another angle, turned ``yaw_deg`` about the vertical axis (positive: toward the
    subject's left, its right cheek toward the camera) and then ``pitch_deg`` about the
    horizontal one (positive: chin up), about the centre of its bounding box, so that it stays
    in a :func:`framing_camera`'s view."""
    # (Negated: a positive turn about +x tips the nose down, the chin toward the chest.)
    a, b = math.radians(yaw_deg), -math.radians(pitch_deg)
    yaw = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0],
                    [-math.sin(a), 0.0, math.cos(a)]])
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(b), -math.sin(b)],
                      [0.0, math.sin(b), math.cos(b)]])
    r = pitch @ yaw
    c = 0.5 * (face.vertices.min(0) + face.vertices.max(0))
    return cv2.Rodrigues(r)[0].ravel(), c - r @ c


ORAL_CAVITY_RGB = (0.22, 0.07, 0.07)


def oral_cavity(face: FaceMesh):
    """A dark backdrop behind the mouth slit, so an open mouth shows a mouth, not the
    background: a flat ellipse 2.5 cm behind the lips (inside the chin's curve)."""
    lm, v = face.landmarks, face.vertices
    if not all(k in lm for k in ("cheilion_l", "cheilion_r", "stomion")):
        return None
    half_w = 0.45 * float(np.linalg.norm(v[lm["cheilion_l"]] - v[lm["cheilion_r"]]))
    top = v[lm["stomion"]] + [0.0, 0.01, -0.025]
    centre = v[lm["stomion"]] + [0.0, -0.012, -0.025]
    n = 24
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    half_h = top[1] - centre[1]
    ring = centre + np.stack([half_w * np.cos(ang), half_h * np.sin(ang), np.zeros(n)], 1)
    verts = np.vstack([centre, ring])
    faces = np.array([[0, 1 + (k + 1) % n, 1 + k] for k in range(n)])
    return Mesh(verts, faces, colors=np.tile(ORAL_CAVITY_RGB, (n + 1, 1)), specular=0.0)


class FaceRenderer:
    """Renders skin positions of one face as RGB frames.

    Args:
      face: the face (topology, UVs, texture, landmarks for the eyes).
      width, height: pixels. camera: a :class:`~facejax.render.camera.Camera` (default:
        :func:`framing_camera`). light: a :class:`facejax.render.raster.Light` (default lighting).
      supersample: anti-aliasing factor. background: RGB 0..255.
    """

    def __init__(self, face: FaceMesh, width: int = 512, height: int = 512, camera=None,
                 light=None, supersample: int = 2, background=(245, 245, 245)):
        self.face = face
        self.mouth = oral_cavity(face)
        self.camera = camera if camera is not None else framing_camera(face, width, height)
        self.renderer = Renderer(self.camera, light=light, background=background,
                                 supersample=supersample)
        self._eyes: tuple[tuple[float, float], list] | None = None  # the last gaze's eyeballs

    def render(self, skin: np.ndarray, gaze=(0.0, 0.0), head_pose=None, colors=None,
               eyes: bool = True) -> np.ndarray:
        """(H, W, 3) uint8 frame of skin positions (nvert, 3) m in the face frame.

        gaze: (yaw, pitch) rad. head_pose: optional (rvec (3,), tvec (3,)) rigid head motion.
        colors: optional (nvert, 3) per-vertex RGB in [0, 1] instead of the texture.
        """
        face = self.face
        if colors is None:
            skin_mesh = Mesh(skin, face.faces, uv=face.uv, texture=face.texture)
        else:
            skin_mesh = Mesh(skin, face.faces, colors=colors, specular=0.0)
        meshes = [skin_mesh] + ([self.mouth] if self.mouth is not None else [])
        if eyes:
            meshes += self._eye_meshes((float(gaze[0]), float(gaze[1])))
        with self._posed(head_pose):
            return self.renderer.render(meshes)

    def visible(self, skin: np.ndarray, points: np.ndarray, head_pose=None) -> np.ndarray:
        """(n,) bool: which face-frame points (n, 3) m, e.g. landmarks, the skin (nvert, 3)
        does not hide from the camera after ``head_pose`` (one depth render)."""
        with self._posed(head_pose):
            return self.renderer.visible([Mesh(skin, self.face.faces)], points)

    @contextlib.contextmanager
    def _posed(self, head_pose):
        """The renderer's camera with ``head_pose`` (rvec, tvec) folded in, for the block."""
        if head_pose is None:
            yield
            return

        cam = self.renderer.camera
        self.renderer.camera = posed_camera(cam, *head_pose)
        try:
            yield
        finally:
            self.renderer.camera = cam

    def _eye_meshes(self, gaze: tuple[float, float]) -> list:
        # Building the two spheres costs ~4 ms, an eighth of a frame; gaze rarely changes.
        if self._eyes is None or self._eyes[0] != gaze:
            self._eyes = (gaze, eye_meshes(self.face, *gaze))
        return self._eyes[1]

    def project(self, points: np.ndarray, head_pose=None) -> np.ndarray:
        """(n, 2) pixel coordinates of face-frame points (n, 3), after the head pose."""
        cam = self.camera if head_pose is None else posed_camera(self.camera, *head_pose)
        return np.asarray(project(cam, np.asarray(points)))
