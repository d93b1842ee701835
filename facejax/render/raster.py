"""A vectorised software rasterizer: meshes + camera → RGB, depth and id buffers (host, numpy).

Rasterization is scanline-exact and fully vectorised over triangles: every triangle is cut into
one horizontal span per pixel row it covers (pixel centres at integer coordinates, half-open
``[left, right)`` spans so two triangles sharing an edge never both or neither claim a pixel),
spans are expanded into candidate pixels with ``np.repeat``, and the depth test is one
``np.maximum.at`` on ``1/z``, which is affine in screen space. Only the winning pixels are
shaded: perspective-correct barycentrics, smooth vertex normals, bilinear texture lookup,
Lambert key + fill + ambient and a Blinn–Phong highlight. Big triangles cost their pixel count
and no more, so no special path is needed for them.

This is the observation side of the simulator (not traced by jax). Camera conventions are those of
:mod:`facejax.render.camera` (OpenCV: pixel centres at integers, image v down).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from facejax.errors import FacejaxError
from facejax.render.camera import Camera

F32 = np.float32
_DEFAULT_ALBEDO = (0.78, 0.78, 0.78)
_MIN_PIECE = 8192  # fragments: smaller pieces are shaded on the calling thread


# --------------------------------------------------------------------------------------------
# Scene description
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """One renderable triangle mesh in world coordinates.

    Attributes:
      vertices: (n, 3) positions, m.
      faces: (f, 3) vertex indices, counter-clockwise seen from the front (outside).
      uv: (n, 2) texture coordinates in [0, 1] or None; used with ``texture``.
      texture: (H, W, 3) uint8 RGB image, v = 0 its bottom row, or None.
      colors: (n, 3) per-vertex RGB in [0, 1] (float) or 0..255 (uint8), or None. A texture wins
        over colours; with neither the mesh is light grey.
      normals: (n, 3) unit vertex normals or None (then area-weighted from the faces).
      specular: Blinn–Phong highlight strength, or None for the light's default.
      shininess: Blinn–Phong exponent, or None for the light's default.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    specular: float | None = None
    shininess: float | None = None

    def __post_init__(self):
        v = np.asarray(self.vertices, dtype=F32)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3:
            raise FacejaxError(f"mesh vertices must have shape (n, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise FacejaxError(
                f"mesh faces must be integers of shape (f, 3), got {f.dtype} {f.shape}"
            )
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise FacejaxError(f"mesh faces index vertices outside 0..{len(v) - 1}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f.astype(np.int64, copy=False))
        if self.texture is not None:
            t = np.asarray(self.texture)
            if t.dtype != np.uint8 or t.ndim != 3 or t.shape[2] != 3:
                raise FacejaxError(f"mesh texture must be uint8 (H, W, 3), got {t.dtype} {t.shape}")
            if self.uv is None:
                raise FacejaxError("mesh has a texture but no uv coordinates")
            object.__setattr__(self, "texture", t)
        if self.uv is not None:
            uv = np.asarray(self.uv, dtype=F32)
            if uv.shape != (len(v), 2):
                raise FacejaxError(f"mesh uv must have shape ({len(v)}, 2), got {uv.shape}")
            object.__setattr__(self, "uv", uv)
        if self.colors is not None:
            c = np.asarray(self.colors)
            c = c.astype(F32) / 255.0 if c.dtype == np.uint8 else c.astype(F32)
            if c.shape != (len(v), 3):
                raise FacejaxError(f"mesh colors must have shape ({len(v)}, 3), got {c.shape}")
            object.__setattr__(self, "colors", c)
        if self.normals is not None:
            n = np.asarray(self.normals, dtype=F32)
            if n.shape != (len(v), 3):
                raise FacejaxError(f"mesh normals must have shape ({len(v)}, 3), got {n.shape}")
            object.__setattr__(self, "normals", n)

    def vertex_normals(self) -> np.ndarray:
        """(n, 3) float32 unit vertex normals (given, or area-weighted from the faces)."""
        if self.normals is not None:
            return self.normals
        v, f = self.vertices, self.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
        idx = f.ravel()
        n = np.stack(
            [np.bincount(idx, np.repeat(fn[:, c], 3), minlength=len(v)) for c in range(3)], 1
        ).astype(F32)
        return _normalize(n)


def as_mesh(item) -> Mesh:
    """A :class:`Mesh` from anything with ``vertices`` and ``faces`` (a FaceMesh, a trimesh)."""
    if isinstance(item, Mesh):
        return item
    if not hasattr(item, "vertices") or not hasattr(item, "faces"):
        raise FacejaxError(f"cannot render a {type(item).__name__}: it has no vertices/faces")
    uv = getattr(item, "uv", None)
    tex = getattr(item, "texture", None)
    if tex is None or uv is None:
        tex = uv = None
    normals = getattr(item, "normals", None)  # a FaceMesh has a method here, not an array
    return Mesh(
        np.asarray(item.vertices),
        np.asarray(item.faces),
        uv=uv,
        texture=tex,
        colors=getattr(item, "colors", None),
        normals=normals if isinstance(normals, np.ndarray) else None,
    )


@dataclasses.dataclass(frozen=True)
class Light:
    """A key light with a Blinn–Phong highlight, a diffuse fill light and ambient light.

    Directions point from the surface toward the light, in camera coordinates (x right, y down,
    z forward: the light moves with the camera, so every view is lit) or in world coordinates
    when ``space == "world"``. A pixel's colour is
    ``albedo (ambient + intensity max(n·l, 0) + fill max(n·l_fill, 0))
    + intensity specular max(n·h, 0)^shininess`` (white highlight, key light only).
    """

    direction: tuple[float, float, float] = (-0.35, -0.45, -1.0)  # upper left, from the camera
    intensity: float = 0.8
    fill_direction: tuple[float, float, float] = (0.7, -0.1, -1.0)  # from the right
    fill: float = 0.22
    ambient: float = 0.18
    specular: float = 0.12
    shininess: float = 30.0
    space: str = "camera"

    def __post_init__(self):
        if self.space not in ("camera", "world"):
            raise FacejaxError(f"light space must be 'camera' or 'world', got {self.space!r}")
        for name in ("direction", "fill_direction"):
            d = np.asarray(getattr(self, name), dtype=float)
            if d.shape != (3,) or not np.linalg.norm(d) > 0:
                raise FacejaxError(f"light {name} must be a non-zero 3-vector, got {d.tolist()}")

    @staticmethod
    def unlit() -> Light:
        """Pure ambient light of intensity 1: pixels show the albedo exactly."""
        return Light(intensity=0.0, fill=0.0, ambient=1.0, specular=0.0)


@dataclasses.dataclass(frozen=True, eq=False)
class Fragments:
    """The visible surface: one entry per covered pixel (flat index ``row * width + col``).

    Attributes:
      width, height: buffer size, pixels.
      pix: (p,) int64 flat pixel indices, each once, in no particular order.
      mesh: (p,) int32 index of the mesh in the list passed in.
      face: (p,) int64 face index within that mesh.
      bary: (p, 3) float32 perspective-correct barycentric coordinates of the face's vertices.
      depth: (p,) float32 camera-space z (distance along the optical axis), m.
      front: (p,) bool whether the face is seen from its front (outside).
    """

    width: int
    height: int
    pix: np.ndarray
    mesh: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    front: np.ndarray

    @staticmethod
    def empty(width: int, height: int) -> Fragments:
        e = np.zeros(0, np.int64)
        z = np.zeros(0, F32)
        return Fragments(width, height, e, e.astype(np.int32), e, z.reshape(0, 3), z, e > 0)

    def depth_image(self) -> np.ndarray:
        """(H, W) float32 camera z, m; +inf where nothing was drawn."""
        d = np.full(self.width * self.height, np.inf, F32)
        d[self.pix] = self.depth
        return d.reshape(self.height, self.width)

    def id_images(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(mesh (H, W) int32, face (H, W) int64, bary (H, W, 3) float32)``, ids −1 off-mesh."""
        n = self.width * self.height
        m = np.full(n, -1, np.int32)
        f = np.full(n, -1, np.int64)
        b = np.zeros((n, 3), F32)
        m[self.pix], f[self.pix], b[self.pix] = self.mesh, self.face, self.bary
        shape = (self.height, self.width)
        return m.reshape(shape), f.reshape(shape), b.reshape(*shape, 3)


# --------------------------------------------------------------------------------------------
# Rasterization
# --------------------------------------------------------------------------------------------


def _edge_x(ua, va, ub, vb, y):
    """x where the edge (ua, va)→(ub, vb) (va < vb) crosses row y; callers mask va == vb."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return ua + (y - va) * ((ub - ua) / (vb - va))


def _sort2(ua, va, ub, vb):
    """Order two vertices by v (a compare-exchange of a sorting network)."""
    s = vb < va
    return np.where(s, ub, ua), np.where(s, vb, va), np.where(s, ua, ub), np.where(s, va, vb)


def _min3(a, b, c):
    return np.minimum(np.minimum(a, b), c)


def _max3(a, b, c):
    return np.maximum(np.maximum(a, b), c)


def _scan(u, v, w, faces, width, height, cull, near_w):
    """Depth-tested coverage of triangles in screen space.

    Args:
      u, v: (n,) float32 vertex pixel coordinates; w: (n,) float32 1/z.
      faces: (f, 3) int64. cull: drop faces seen from the back. near_w: 1/near, 1/m.
    Returns:
      pix (p,) flat pixel ids (unordered, unique), tri (p,) face ids, coef (p, 9) per-pixel face
      coefficients ``(u0, v0, a1, b1, a2, b2, w0, w1, w2)`` (screen barycentrics are
      ``l1 = a1 du + b1 dv`` with ``du = x − u0``), front (p,) bool whether the face is seen
      from its front.
    """
    # Column arrays throughout: numpy is much faster on contiguous (f,) than on (f, 3) slices.
    i0, i1, i2 = np.ascontiguousarray(faces.T)
    u0, u1, u2 = u[i0], u[i1], u[i2]
    v0, v1, v2 = v[i0], v[i1], v[i2]
    w0, w1, w2 = w[i0], w[i1], w[i2]
    du1, dv1, du2, dv2 = u1 - u0, v1 - v0, u2 - u0, v2 - v0
    area2 = du1 * dv2 - du2 * dv1  # < 0: counter-clockwise in the world = seen from the front
    ok = (_min3(w0, w1, w2) > 0) & (_max3(w0, w1, w2) < near_w) & (area2 != 0)
    ok &= np.isfinite(area2)
    if cull:
        ok &= area2 < 0
    ok &= (_max3(u0, u1, u2) >= 0) & (_min3(u0, u1, u2) < width)
    ok &= (_max3(v0, v1, v2) >= 0) & (_min3(v0, v1, v2) < height)
    tid = np.flatnonzero(ok)
    u0, u1, u2, v0, v1, v2 = u0[tid], u1[tid], u2[tid], v0[tid], v1[tid], v2[tid]
    w0, w1, w2, area2 = w0[tid], w1[tid], w2[tid], area2[tid]
    du1, dv1, du2, dv2 = du1[tid], dv1[tid], du2[tid], dv2[tid]

    # Per face: screen barycentrics l1, l2 are affine in (du, dv) from vertex 0, and so is 1/z:
    # w = wc + wa x + wb y (pixel x, y); float32 is ample for the depth test at face scales.
    a1, b1 = dv2 / area2, -du2 / area2
    a2, b2 = -dv1 / area2, du1 / area2
    dw1, dw2 = w1 - w0, w2 - w0
    wa, wb = a1 * dw1 + a2 * dw2, b1 * dw1 + b2 * dw2
    wc = w0 - wa * u0 - wb * v0

    # Rows: sort each face's vertices top to bottom (a, b, c); the long edge a→c bounds one side
    # of every span, a→b or b→c the other. Edges are evaluated with their endpoints in
    # top→bottom order, so a shared edge gives bitwise the same x in both of its faces.
    ua, va, ub, vb = _sort2(u0, v0, u1, v1)
    ub, vb, uc, vc = _sort2(ub, vb, u2, v2)
    ua, va, ub, vb = _sort2(ua, va, ub, vb)
    y0 = np.clip(np.ceil(va), 0, height).astype(np.int64)
    y1 = np.clip(np.ceil(vc), 0, height).astype(np.int64)
    nrow = np.maximum(y1 - y0, 0)
    rf = np.repeat(np.arange(len(tid)), nrow)  # span → local face
    ry = np.arange(len(rf)) - np.repeat(np.cumsum(nrow) - nrow - y0, nrow)
    y = ry.astype(F32)
    sua, sva, sub, svb, suc, svc = ua[rf], va[rf], ub[rf], vb[rf], uc[rf], vc[rf]
    x_long = _edge_x(sua, sva, suc, svc, y)
    x_short = np.where(y < svb, _edge_x(sua, sva, sub, svb, y), _edge_x(sub, svb, suc, svc, y))
    j0 = np.clip(np.ceil(np.minimum(x_long, x_short)), 0, width).astype(np.int64)
    j1 = np.clip(np.ceil(np.maximum(x_long, x_short)), 0, width).astype(np.int64)
    n = np.maximum(j1 - j0, 0)

    # Candidate pixels: expand spans; 1/z steps by wa per pixel along a span.
    swa = wa[rf]
    sw = wc[rf] + swa * j0.astype(F32) + wb[rf] * y
    sc = np.repeat(np.arange(len(rf)), n)  # candidate → span
    k = np.arange(len(sc)) - np.repeat(np.cumsum(n) - n, n)
    pix = (ry * width + j0)[sc] + k
    cw = sw[sc] + swa[sc] * k.astype(F32)

    # Depth test on 1/z (nearest = largest). Exact ties (coincident faces) would let a pixel win
    # twice; the owner buffer keeps the last writer. Only written cells of it are ever read.
    zbuf = np.zeros(width * height, F32)
    np.maximum.at(zbuf, pix, cw)
    win = np.flatnonzero(cw == zbuf[pix])
    owner = np.empty(width * height, np.int32)
    owner[pix[win]] = win
    win = win[owner[pix[win]] == win]
    pix = pix[win]
    lf = rf[sc[win]]
    coef = np.take(np.stack([u0, v0, a1, b1, a2, b2, w0, w1, w2], 1), lf, 0)
    return pix, tid[lf], coef, area2[lf] < 0


def rasterize(camera: Camera, meshes: Sequence[Mesh], cull_backfaces=False, near=0.01, scale=1):
    """Visible-surface :class:`Fragments` of ``meshes`` seen by ``camera``.

    Faces with a vertex closer than ``near`` m to the camera plane are dropped (no clipping).
    ``scale`` > 1 rasterizes at ``scale``× the camera's resolution (for supersampling).
    """
    fx, fy, cx, cy, R, t = _camera_arrays(camera, scale)
    width, height = camera.width * scale, camera.height * scale
    verts = [m.vertices for m in meshes]
    offsets = np.cumsum([0] + [len(x) for x in verts])
    foffsets = np.cumsum([0] + [len(m.faces) for m in meshes])
    if len(meshes) == 0 or foffsets[-1] == 0:
        return Fragments.empty(width, height)
    pc = np.concatenate(verts) @ R.T + t
    faces = np.concatenate([m.faces + o for m, o in zip(meshes, offsets[:-1], strict=True)])
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(z > 0, 1.0 / z, -1.0).astype(F32)
    u = (fx * pc[:, 0] * w + cx).astype(F32)
    v = (fy * pc[:, 1] * w + cy).astype(F32)
    pix, tri, coef, front = _scan(u, v, w, faces, width, height, cull_backfaces, F32(1.0 / near))

    px = (pix % width).astype(F32) - coef[:, 0]
    py = (pix // width).astype(F32) - coef[:, 1]
    l1 = coef[:, 2] * px + coef[:, 3] * py
    l2 = coef[:, 4] * px + coef[:, 5] * py
    q0, q1, q2 = (1 - l1 - l2) * coef[:, 6], l1 * coef[:, 7], l2 * coef[:, 8]
    # Pixel centres are inside their face: clamping only trims rounding at the edges.
    q0, q1, q2 = np.maximum(q0, 0), np.maximum(q1, 0), np.maximum(q2, 0)
    s = q0 + q1 + q2  # = 1/z at the pixel
    bary = np.stack([q0, q1, q2], 1) / s[:, None]
    mesh = (np.searchsorted(foffsets, tri, side="right") - 1).astype(np.int32)
    return Fragments(
        width, height, pix, mesh, tri - foffsets[mesh], bary, (1.0 / s).astype(F32), front
    )


def _camera_arrays(camera: Camera, scale: int = 1):
    """Numpy float32 intrinsics scaled for a ``scale``× finer pixel grid, and R, t."""
    # A fine pixel J covers coarse coordinate (J + 0.5)/s − 0.5, so c_fine = s c + (s − 1)/2.
    s = float(scale)
    fx, fy = F32(s * float(camera.fx)), F32(s * float(camera.fy))
    cx = F32(s * float(camera.cx) + (s - 1) / 2)
    cy = F32(s * float(camera.cy) + (s - 1) / 2)
    return fx, fy, cx, cy, np.asarray(camera.R, F32), np.asarray(camera.t, F32)


# --------------------------------------------------------------------------------------------
# Shading
# --------------------------------------------------------------------------------------------


def _normalize(x: np.ndarray) -> np.ndarray:
    """Rows of (p, 3) scaled to unit length (zero rows stay zero)."""
    n2 = x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1] + x[:, 2] * x[:, 2]
    return x * (1 / np.sqrt(np.maximum(n2, F32(1e-24))))[:, None]


def _unit(d) -> np.ndarray:
    d = np.asarray(d, F32)
    return d / np.linalg.norm(d)


# cv2.remap takes maps of at most 32767 columns: fragments are laid out in rows of this width.
_REMAP_ROW = 4096


def sample_texture(texture: np.ndarray, uv: np.ndarray, filter: str = "bilinear") -> np.ndarray:
    """Look up (p, 2) texture coordinates in a (H, W, 3) uint8 image → (p, 3) float32 in [0, 1].

    v = 0 is the image's bottom row; coordinates outside [0, 1] clamp to the edge. Bilinear
    filtering runs in ``cv2.remap`` (1/32-texel weights), nearest in numpy.
    """
    if filter not in ("bilinear", "nearest"):
        raise FacejaxError(f"texture filter must be 'bilinear' or 'nearest', got {filter!r}")
    h, w = texture.shape[:2]
    p = len(uv)
    if p == 0:
        return np.zeros((0, 3), F32)
    x = uv[:, 0] * F32(w) - F32(0.5)
    y = (1 - uv[:, 1]) * F32(h) - F32(0.5)
    if filter == "nearest":
        c = np.clip(np.floor(x + F32(0.5)).astype(np.int64), 0, w - 1)
        r = np.clip(np.floor(y + F32(0.5)).astype(np.int64), 0, h - 1)
        return texture.reshape(-1, 3)[r * w + c].astype(F32) * F32(1 / 255)
    rows = -(-p // _REMAP_ROW)
    m = np.zeros((rows * _REMAP_ROW, 2), F32)
    m[:p, 0], m[:p, 1] = x, y
    out = cv2.remap(
        texture,
        m.reshape(rows, _REMAP_ROW, 2),
        None,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(-1, 3)[:p].astype(F32) * F32(1 / 255)


def _shade(mesh: Mesh, face, bary, front, view, R, light: Light, tex_filter) -> np.ndarray:
    """(p, 3) float32 linear RGB of fragments of one mesh (lighting in camera space).

    Args:
      face: (p,) face ids in ``mesh``; bary: (p, 3) perspective-correct barycentrics;
      front: (p,) bool; view: (p, 3) unit vectors toward the camera; R: (3, 3) world→camera.
    """
    lit = light.intensity > 0 or light.fill > 0
    # One gather of a per-vertex table (normals, then uv or colours) serves every attribute.
    cols = []
    if lit:
        cols.append(mesh.vertex_normals() @ R.T)
    if mesh.texture is not None:
        cols.append(mesh.uv)
    elif mesh.colors is not None:
        cols.append(mesh.colors)
    if cols:
        table = np.concatenate(cols, 1).astype(F32, copy=False)
        attr = np.einsum("pk,pkc->pc", bary, np.take(table, mesh.faces[face], 0))
    k = 3 if lit else 0
    if mesh.texture is not None:
        albedo = sample_texture(mesh.texture, attr[:, k : k + 2], tex_filter)
    elif mesh.colors is not None:
        albedo = attr[:, k : k + 3]
    else:
        albedo = np.broadcast_to(np.asarray(_DEFAULT_ALBEDO, F32), bary.shape)
    if not lit:
        return albedo * F32(light.ambient)

    n = _normalize(attr[:, :3])
    n = np.where(front[:, None], n, -n)  # two-sided lighting: the inside of an open mesh is lit
    Lk, Lf = _unit(light.direction), _unit(light.fill_direction)
    if light.space == "world":
        Lk, Lf = R @ Lk, R @ Lf
    nk = np.maximum(n @ Lk, 0)
    shade = F32(light.ambient) + F32(light.intensity) * nk + F32(light.fill) * np.maximum(n @ Lf, 0)
    col = albedo * shade[:, None]
    spec = light.specular if mesh.specular is None else mesh.specular
    shininess = light.shininess if mesh.shininess is None else mesh.shininess
    if spec > 0 and light.intensity > 0:
        h = _normalize(view + Lk)
        nh = np.maximum(np.einsum("pc,pc->p", n, h), 0)
        col += (F32(light.intensity * spec) * (nh ** F32(shininess)) * (nk > 0))[:, None]
    return col


class Renderer:
    """Renders lists of meshes through one camera to RGB, depth and id buffers.

    Args:
      camera: the :class:`~facejax.render.camera.Camera`.
      light: a :class:`Light`.
      background: RGB 0..255 or a (H, W, 3) uint8 image.
      cull_backfaces: drop faces seen from behind (faster; open meshes then look hollow from
        behind). Otherwise both sides are drawn and lit (two-sided lighting).
      supersample: render RGB at this many times the resolution per axis and box-filter down
        (anti-aliasing; costs about its square in time).
      texture_filter: ``"bilinear"`` or ``"nearest"``.
      near: faces with a vertex nearer than this to the camera plane are skipped, m.
      threads: threads that shade the fragments (default: the CPU count, at most 4).
    """

    def __init__(
        self,
        camera: Camera,
        light: Light | None = None,
        background=(20, 22, 28),
        cull_backfaces: bool = False,
        supersample: int = 1,
        texture_filter: str = "bilinear",
        near: float = 0.01,
        threads: int | None = None,
    ):
        if not isinstance(camera, Camera):
            raise FacejaxError(f"Renderer needs a Camera, got {type(camera).__name__}")
        if int(supersample) != supersample or supersample < 1:
            raise FacejaxError(f"supersample must be a positive integer, got {supersample}")
        if texture_filter not in ("bilinear", "nearest"):
            raise FacejaxError(
                f"texture_filter must be 'bilinear' or 'nearest', got {texture_filter!r}"
            )
        if not near > 0:
            raise FacejaxError(f"near must be positive, got {near} m")
        self.camera = camera
        self.light = Light() if light is None else light
        self.cull_backfaces = bool(cull_backfaces)
        self.supersample = int(supersample)
        self.texture_filter = texture_filter
        self.near = float(near)
        self.background = self._background(background)
        self.threads = max(1, int(threads if threads is not None else min(4, os.cpu_count() or 1)))
        self._executor = None

    def _pool(self) -> ThreadPoolExecutor:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(self.threads, thread_name_prefix="facejax-shade")
        return self._executor

    def _background(self, bg) -> np.ndarray:
        """(H, W, 3) uint8 background image from an RGB triple or an image."""
        bg = np.asarray(bg)
        h, w = self.camera.height, self.camera.width
        if bg.shape == (3,):
            if not np.all((bg >= 0) & (bg <= 255)):
                raise FacejaxError(f"background colour must be RGB in 0..255, got {bg.tolist()}")
            return np.ascontiguousarray(np.broadcast_to(bg.astype(np.uint8), (h, w, 3)))
        if bg.shape == (h, w, 3) and bg.dtype == np.uint8:
            return np.ascontiguousarray(bg)
        raise FacejaxError(
            f"background must be an RGB triple or a uint8 ({h}, {w}, 3) image, got {bg.shape}"
        )

    def rasterize(self, meshes, scale: int = 1) -> Fragments:
        """:class:`Fragments` for ``meshes`` (a mesh or a list) at ``scale``× resolution."""
        return rasterize(self.camera, _mesh_list(meshes), self.cull_backfaces, self.near, scale)

    def render(self, meshes) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of ``meshes`` (a mesh or a list of Mesh-like items)."""
        meshes = _mesh_list(meshes)
        s = self.supersample
        frag = rasterize(self.camera, meshes, self.cull_backfaces, self.near, s)
        h, w = frag.height, frag.width
        bg = self.background
        if s > 1:
            bg = np.repeat(np.repeat(bg, s, 0), s, 1)
        img = bg.reshape(-1, 3).copy()
        fx, fy, cx, cy, R, _ = _camera_arrays(self.camera, s)

        def shade(k, sel):
            px, py = (frag.pix[sel] % w).astype(F32), (frag.pix[sel] // w).astype(F32)
            view = _normalize(np.stack([(cx - px) / fx, (cy - py) / fy, -np.ones_like(px)], 1))
            col = _shade(meshes[k], frag.face[sel], frag.bary[sel], frag.front[sel], view, R,
                         self.light, self.texture_filter)
            img[frag.pix[sel]] = np.clip(col * 255 + F32(0.5), 0, 255).astype(np.uint8)

        # Fragments are shaded in pieces on a thread each (numpy and OpenCV release the GIL
        # in their loops; the pieces write disjoint pixels): the same image, sooner.
        jobs = []
        for k in range(len(meshes)):
            sel = np.flatnonzero(frag.mesh == k)
            parts = max(1, min(self.threads, len(sel) // _MIN_PIECE))
            jobs += [(k, part) for part in np.array_split(sel, parts) if len(part)]
        if len(jobs) > 1 and self.threads > 1:
            list(self._pool().map(lambda job: shade(*job), jobs))
        else:
            for job in jobs:
                shade(*job)
        img = img.reshape(h, w, 3)
        if s > 1:  # an integer-factor INTER_AREA resize is the exact box filter
            img = cv2.resize(img, (w // s, h // s), interpolation=cv2.INTER_AREA)
        return img

    def render_depth(self, meshes) -> np.ndarray:
        """(H, W) float32 camera-space z of the visible surface, m; +inf on the background."""
        return self.rasterize(meshes).depth_image()

    def render_ids(self, meshes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(mesh (H, W) int32, face (H, W) int64, bary (H, W, 3) float32)``, −1 off-mesh."""
        return self.rasterize(meshes).id_images()

    def visible(
        self, meshes, points, tol: float = 0.003, depth: np.ndarray | None = None
    ) -> np.ndarray:
        """(n,) bool: which world points (n, 3) m are in the image and not hidden by ``meshes``.

        A point is visible when it projects inside the image, lies beyond ``near`` and is no more
        than ``tol`` m behind the depth buffer at its nearest pixel (pass a precomputed
        ``depth`` from :meth:`render_depth` to reuse it). Mesh vertices, e.g. landmarks
        ``mesh.vertices[ids]``, are the intended input. Points on a silhouette seen edge-on
        (jawline landmarks in a frontal view) can test hidden: the depth there changes by
        centimetres from one pixel to the next.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise FacejaxError(f"visible() needs points of shape (n, 3), got {points.shape}")
        if depth is None:
            depth = self.render_depth(meshes)
        fx, fy, cx, cy, R, t = _camera_arrays(self.camera)
        pc = points @ R.T.astype(np.float64) + t
        z = pc[:, 2]
        ok = z > self.near
        zs = np.where(ok, z, 1.0)
        c = np.rint(fx * pc[:, 0] / zs + cx).astype(np.int64)
        r = np.rint(fy * pc[:, 1] / zs + cy).astype(np.int64)
        ok &= (c >= 0) & (c < self.camera.width) & (r >= 0) & (r < self.camera.height)
        d = depth[np.clip(r, 0, self.camera.height - 1), np.clip(c, 0, self.camera.width - 1)]
        return ok & (z <= d + tol)


def _mesh_list(meshes) -> list[Mesh]:
    if isinstance(meshes, list | tuple):
        return [as_mesh(m) for m in meshes]
    return [as_mesh(meshes)]


# --------------------------------------------------------------------------------------------
# Scene helpers
# --------------------------------------------------------------------------------------------

SCLERA = (0.93, 0.91, 0.87)
IRIS = (0.36, 0.24, 0.14)
PUPIL = (0.02, 0.02, 0.025)


def eye_sphere(
    center,
    radius: float = 0.012,
    gaze_dir=(0.0, 0.0, 1.0),
    iris_radius: float = 0.006,
    pupil_radius: float = 0.0022,
    n: int = 32,
    sclera=SCLERA,
    iris=IRIS,
    pupil=PUPIL,
) -> Mesh:
    """A glossy eyeball: a sphere with a pupil and an iris disc centred on ``gaze_dir``.

    Latitude rings are laid out around the gaze axis with a duplicated ring at the pupil and
    limbus boundaries, so the per-vertex colours change sharply there instead of blurring over
    a triangle. The iris darkens toward the limbus. Normals are analytic.

    Args:
      center: (3,) eyeball centre, m. radius: eyeball radius, m.
      gaze_dir: (3,) direction the pupil faces (need not be unit).
      iris_radius, pupil_radius: radii of the iris and pupil discs on the sphere, m.
      n: segments around the gaze axis. sclera, iris, pupil: RGB in [0, 1].
    Returns:
      A :class:`Mesh` with per-vertex colours.
    """
    if not 0 < pupil_radius < iris_radius < radius:
        raise FacejaxError(
            f"eye_sphere needs 0 < pupil_radius < iris_radius < radius, got "
            f"{pupil_radius}, {iris_radius}, {radius} m"
        )
    if n < 3:
        raise FacejaxError(f"eye_sphere needs n >= 3 segments, got {n}")
    g = np.asarray(gaze_dir, dtype=np.float64)
    if g.shape != (3,) or not np.linalg.norm(g) > 0:
        raise FacejaxError(f"gaze_dir must be a non-zero 3-vector, got {g.tolist()}")
    g = g / np.linalg.norm(g)
    a = np.eye(3)[np.argmin(np.abs(g))]
    e1 = np.cross(g, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(g, e1)
    ap, ai = np.arcsin(pupil_radius / radius), np.arcsin(iris_radius / radius)
    sclera, iris, pupil = (np.asarray(c, np.float64) for c in (sclera, iris, pupil))

    # (polar angle, colour, connect to the previous ring) from the pupil centre backwards.
    rings = [(a_, pupil, True) for a_ in np.linspace(0, ap, 4)[1:]]
    for j, a_ in enumerate(np.linspace(ap, ai, 6)):
        shade = 1.15 - 0.55 * (j / 5) ** 2  # lighter collarette, dark limbal ring
        rings.append((a_, np.clip(iris * shade, 0, 1), j > 0))
    n_back = max(8, n // 2)
    for j, a_ in enumerate(np.linspace(ai, np.pi, n_back + 1)[:-1]):
        rings.append((a_, sclera, j > 0))

    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring_dirs = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    dirs, cols = [g], [pupil]
    for a_, c, _ in rings:
        dirs.append(np.cos(a_) * g + np.sin(a_) * ring_dirs)
        cols.append(np.broadcast_to(c, (n, 3)))
    dirs.append(-g)
    cols.append(sclera)
    dirs = np.vstack(dirs)
    cols = np.vstack(cols)

    # Faces: counter-clockwise seen from outside; the pole fans first, then ring strips.
    j = np.arange(n)
    jn = (j + 1) % n
    faces = [np.stack([np.zeros(n, np.int64), 1 + j, 1 + jn], 1)]
    for r in range(1, len(rings)):
        if not rings[r][2]:
            continue
        a0, a1 = 1 + (r - 1) * n, 1 + r * n
        faces.append(np.stack([a0 + j, a1 + j, a1 + jn], 1))
        faces.append(np.stack([a0 + j, a1 + jn, a0 + jn], 1))
    last, back = 1 + (len(rings) - 1) * n, len(dirs) - 1
    faces.append(np.stack([last + j, np.full(n, back), last + jn], 1))
    faces = np.vstack(faces)
    # The winding above follows (g, e1, e2); make sure it comes out counter-clockwise outside.
    v = np.asarray(center, np.float64) + radius * dirs
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    if np.sum(fn * (v[faces].mean(1) - np.asarray(center, np.float64))) < 0:
        faces = faces[:, [0, 2, 1]]
    return Mesh(v, faces, colors=cols, normals=dirs, specular=0.6, shininess=80.0)


def overlay_points(
    image: np.ndarray,
    uv_px,
    color=(0, 255, 0),
    radius: int = 2,
    labels: Iterable[str] | None = None,
    mask=None,
) -> np.ndarray:
    """A copy of ``image`` (H, W, 3) uint8 with filled dots at pixels ``uv_px`` (n, 2).

    Dots are drawn with sub-pixel precision. ``labels`` (n strings) are written beside the dots;
    ``mask`` (n,) bool draws only the points where it is true (e.g. visible landmarks).
    """
    img = np.ascontiguousarray(np.array(image, dtype=np.uint8, copy=True))
    if img.ndim != 3 or img.shape[2] != 3:
        raise FacejaxError(f"overlay_points needs an (H, W, 3) image, got {img.shape}")
    pts = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    keep = np.isfinite(pts).all(1)
    if mask is not None:
        keep &= np.asarray(mask, bool).reshape(-1)
    labels = list(labels) if labels is not None else None
    if labels is not None and len(labels) != len(pts):
        raise FacejaxError(f"overlay_points got {len(labels)} labels for {len(pts)} points")
    color = tuple(int(c) for c in color)
    shift = 4  # OpenCV fixed point: coordinates in 1/16 pixel
    for i in np.flatnonzero(keep):
        c = (int(round(pts[i, 0] * 16)), int(round(pts[i, 1] * 16)))
        cv2.circle(img, c, int(radius) * 16, color, -1, cv2.LINE_AA, shift)
        if labels is not None:
            org = (int(pts[i, 0]) + radius + 1, int(pts[i, 1]) - radius - 1)
            cv2.putText(
                img, str(labels[i]), org, cv2.FONT_HERSHEY_SIMPLEX, 0.3, color, 1, cv2.LINE_AA
            )
    return img


def contact_sheet(
    frames,
    ncols: int = 4,
    labels: Sequence[str] | None = None,
    pad: int = 4,
    background=(255, 255, 255),
) -> np.ndarray:
    """Tile (H, W, 3) uint8 frames into one image, row-major, ``ncols`` wide.

    Frames of different sizes are top-left aligned in cells of the largest size. ``labels`` are
    written in the top-left corner of each cell.
    """
    frames = [np.asarray(f) for f in frames]
    if not frames:
        raise FacejaxError("contact_sheet needs at least one frame")
    for f in frames:
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3:
            raise FacejaxError(
                f"contact_sheet frames must be uint8 (H, W, 3), got {f.dtype} {f.shape}"
            )
    if ncols < 1:
        raise FacejaxError(f"contact_sheet ncols must be >= 1, got {ncols}")
    if labels is not None and len(labels) != len(frames):
        raise FacejaxError(f"contact_sheet got {len(labels)} labels for {len(frames)} frames")
    ch = max(f.shape[0] for f in frames)
    cw = max(f.shape[1] for f in frames)
    ncols = min(ncols, len(frames))
    nrows = -(-len(frames) // ncols)
    sheet = np.empty((nrows * (ch + pad) + pad, ncols * (cw + pad) + pad, 3), np.uint8)
    sheet[:] = np.asarray(background, np.uint8)
    for i, f in enumerate(frames):
        r, c = divmod(i, ncols)
        y, x = pad + r * (ch + pad), pad + c * (cw + pad)
        sheet[y : y + f.shape[0], x : x + f.shape[1]] = f
        if labels is not None:
            cell = np.ascontiguousarray(sheet[y : y + ch, x : x + cw])
            text, font, scale = str(labels[i]), cv2.FONT_HERSHEY_SIMPLEX, 0.45
            (tw, th), base = cv2.getTextSize(text, font, scale, 1)
            # white on a dark box: readable on any frame
            cv2.rectangle(cell, (2, 2), (8 + tw, 8 + th + base), (0, 0, 0), -1)
            cv2.putText(cell, text, (5, 5 + th), font, scale, (255, 255, 255), 1, cv2.LINE_AA)
            sheet[y : y + ch, x : x + cw] = cell
    return sheet
