"""Load any face mesh with a landmark file, validate it, and save meshes (trimesh, atomic writes).

``load_face`` reads OBJ / PLY / STL / GLB / glTF / OFF with ``trimesh`` (``process=False``, so the
file's vertex order is kept), merges exact duplicate vertices (STL and UV seams duplicate them;
landmark indices are remapped with them), checks the surface, reads the landmarks, decides the
units, and hands everything to :func:`facejax.mesh.skull.annotate_face`, which rotates and shifts
the face into the face frame (origin at the fitted hinge-axis midpoint; no rescaling beyond the
unit conversion).

Landmark files are JSON objects mapping a landmark to a vertex index, where the landmark is an
iBUG 300-W index (``"0"`` ... ``"67"``), an iBUG key (``"ibug08"``) or an anatomical name
(``"pronasale"``); a JSON list of 68 integers is read as the iBUG points in order. Indices refer to
the file's own vertex order (for STL, which has no shared vertices, to the order of first
appearance after merging duplicates). Vertices that no face uses are dropped and the landmarks
renumbered with them, so the returned FaceMesh's indices may differ from the file's.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import PIL.Image
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from trimesh.exchange.obj import export_obj

from facejax.atomic import atomic_path, write_json
from facejax.errors import FacejaxError
from facejax.jsonfile import parse_json
from facejax.mesh.facemesh import FaceMesh
from facejax.mesh.landmarks import (
    NUM_IBUG,
    canonical_name,
    ibug_name,
    missing_required,
    resolve_landmarks,
)
from facejax.mesh.skull import annotate_face

log = logging.getLogger("facejax")

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
# Plausible adult nasion-gnathion height, m (SCIENCE.md section 3: 11-12 cm), with wide margins.
FACE_HEIGHT_RANGE = (0.05, 0.30)


def _load_trimesh(path: Path):
    if not path.exists():
        raise FacejaxError(f"mesh file {path} does not exist")
    if not path.is_file():
        raise FacejaxError(f"mesh path {path} is not a file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise FacejaxError(
            f"mesh file {path} has unsupported format '{path.suffix}'; expected one of "
            + ", ".join(MESH_SUFFIXES)
        )
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many types for bad files
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise FacejaxError(f"cannot read mesh file {path}: {msg}") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not geoms:
            raise FacejaxError(f"mesh file {path} contains no triangle mesh")
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        kind = type(loaded).__name__
        raise FacejaxError(f"mesh file {path} is not a triangle mesh (read a {kind} with no faces)")
    return loaded


def _visuals(mesh) -> tuple[np.ndarray | None, np.ndarray | None]:
    """UVs and texture image of a trimesh, when it has both."""
    vis = getattr(mesh, "visual", None)
    uv = getattr(vis, "uv", None)
    mat = getattr(vis, "material", None)
    img = getattr(mat, "image", None) if mat is not None else None
    if img is None:
        img = getattr(mat, "baseColorTexture", None) if mat is not None else None
    # trimesh invents a tiny placeholder image for UVs without a material: not a texture.
    if uv is None or img is None or len(uv) != len(mesh.vertices) or min(img.size) < 16:
        return None, None
    tex = np.asarray(img.convert("RGB"), dtype=np.uint8)
    return np.asarray(uv, dtype=np.float64), tex


def merge_duplicates(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge exactly coincident vertices, keeping the order of first appearance.

    Returns:
      keep (k,) indices of the kept vertices, remap (n,) new index of every old vertex.
    """
    _, first, inv = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[inv]


def check_surface(vertices: np.ndarray, faces: np.ndarray, where: str) -> None:
    """Raise FacejaxError unless ``faces`` is manifold, consistently oriented and non-degenerate.

    Args:
      vertices: (n, 3) positions; faces: (m, 3) vertex indices.
      where: how to name the mesh in messages (a file path).
    """
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise FacejaxError(f"{where}: faces must be triangles, got shape {f.shape}")
    if f.min() < 0 or f.max() >= len(vertices):
        raise FacejaxError(f"{where}: a face refers to a vertex outside 0..{len(vertices) - 1}")
    v = np.asarray(vertices, dtype=np.float64)
    if not np.isfinite(v).all():
        raise FacejaxError(f"{where}: vertex positions contain NaN or infinity")
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    scale = float(np.ptp(v, axis=0).max()) ** 2
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    degenerate = repeated | (area2 <= 1e-12 * scale)
    if degenerate.any():
        i = int(np.argmax(degenerate))
        raise FacejaxError(
            f"{where}: {int(degenerate.sum())} degenerate (zero-area) faces, e.g. face {i} "
            f"{f[i].tolist()}; remove them before loading"
        )
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    und, cnt = np.unique(np.sort(e, axis=1), axis=0, return_counts=True)
    if (cnt > 2).any():
        a, b = und[int(np.argmax(cnt > 2))]
        raise FacejaxError(
            f"{where}: {int((cnt > 2).sum())} non-manifold edges (shared by more than two faces), "
            f"e.g. the edge between vertices {a} and {b}"
        )
    dirs, dcnt = np.unique(e, axis=0, return_counts=True)
    if (dcnt > 1).any():
        a, b = dirs[int(np.argmax(dcnt > 1))]
        raise FacejaxError(
            f"{where}: inconsistent face orientation: edge {a}->{b} runs the same way in two "
            "faces; orient all faces the same way (e.g. counter-clockwise seen from outside)"
        )


def load_landmarks(path, nvert: int | None = None) -> dict[str, int]:
    """Read a landmark JSON file into canonical name -> vertex index (see module docstring).

    Args:
      nvert: when given, indices must lie in 0..nvert-1.
    """
    path = Path(path)
    if not path.is_file():
        raise FacejaxError(f"landmark file {path} does not exist")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise FacejaxError(f"cannot read landmark file {path}: {e}") from None
    data = parse_json(text, f"landmark file {path}")
    if isinstance(data, list):
        if len(data) != NUM_IBUG:
            raise FacejaxError(
                f"landmark file {path} holds a list of {len(data)} entries; expected 68 iBUG "
                "vertex indices or an object mapping landmark names to vertex indices"
            )
        data = {ibug_name(i): v for i, v in enumerate(data)}
    if not isinstance(data, dict):
        raise FacejaxError(
            f"landmark file {path} must hold a JSON object mapping landmark names to vertex "
            f"indices, got {type(data).__name__}"
        )
    out: dict[str, int] = {}
    for key, val in data.items():
        name = canonical_name(key)
        if name is None:
            raise FacejaxError(
                f"landmark file {path}: unknown landmark '{key}'; expected an iBUG index 0-67, "
                "'ibugNN' or an anatomical name such as 'pronasale'"
            )
        if isinstance(val, bool) or not isinstance(val, int | float) or int(val) != val:
            raise FacejaxError(
                f"landmark file {path}: landmark '{key}' = {val!r} is not a vertex index"
            )
        val = int(val)
        if nvert is not None and not 0 <= val < nvert:
            raise FacejaxError(
                f"landmark file {path}: landmark '{key}' = {val} is out of range; the mesh has "
                f"{nvert} vertices (valid indices 0..{nvert - 1})"
            )
        if name in out and out[name] != val:
            raise FacejaxError(
                f"landmark file {path}: landmark '{name}' given twice with different vertices"
            )
        out[name] = val
    return out


def _units_scale(vertices: np.ndarray, lm: dict[str, int], units: str | None, where: str):
    """Metres per file unit, from ``units`` or checked against the face height."""
    res = resolve_landmarks(lm)
    h = float(np.linalg.norm(vertices[res["nasion"]] - vertices[res["gnathion"]]))
    lo, hi = FACE_HEIGHT_RANGE
    if units is None:
        if lo <= h <= hi:
            return 1.0
        for name, guess in (("cm", "centimetres"), ("mm", "millimetres")):
            if lo <= h * UNITS[name] <= hi:
                raise FacejaxError(
                    f"{where}: the face height nasion-gnathion is {h:.4g} units, which looks like "
                    f"{guess}; pass --units {name} (units='{name}')"
                )
        raise FacejaxError(
            f"{where}: the face height nasion-gnathion is {h:.4g} units, which is not a face "
            "in metres, centimetres or millimetres; check the landmarks or pass --units"
        )
    if units not in UNITS:
        raise FacejaxError(f"units '{units}' is not one of {', '.join(UNITS)}")
    hm = h * UNITS[units]
    if not lo <= hm <= hi:
        raise FacejaxError(
            f"{where}: with --units {units} the face height nasion-gnathion is {hm:.4g} m; "
            f"expected {lo}-{hi} m: check --units"
        )
    return UNITS[units]


def _drop_unreferenced(v, f, uv, lm, landmarks_path):
    """Remove vertices no face uses (renumbering faces and landmarks); refuse landmarks on them."""
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    if used.all():
        return v, f, uv, lm
    bad = [k for k, i in lm.items() if not used[i]]
    if bad:
        raise FacejaxError(
            f"landmark file {landmarks_path}: landmark '{bad[0]}' = {lm[bad[0]]} is a vertex no "
            "face uses"
        )
    new = np.cumsum(used) - 1
    uv = uv[used] if uv is not None else None
    return v[used], new[f], uv, {k: int(new[i]) for k, i in lm.items()}


def _drop_far_pieces(v, f, lm, where: str):
    """Drop the connected pieces of the surface that lie away from the face (the piece holding
    the nasion, else the largest): a stray sphere or a second object in the file would otherwise
    get tissue and muscles. Pieces overlapping the face's bounding box (eyeballs, teeth) stay.
    The faces no longer used leave their vertices to :func:`_drop_unreferenced`."""
    n = len(v)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    npiece, label = connected_components(graph, directed=False)
    if npiece == 1:
        return f
    face_label = label[f[:, 0]]
    sizes = np.bincount(face_label, minlength=npiece)
    main = label[lm["nasion"]] if "nasion" in lm else int(np.argmax(sizes))
    core = v[np.unique(f[face_label == main])]
    lo, hi = core.min(0), core.max(0)
    margin = 0.1 * np.linalg.norm(hi - lo)
    far = []
    for k in range(npiece):
        if k == main or sizes[k] == 0:
            continue
        pv = v[np.unique(f[face_label == k])]
        if np.any(pv.max(0) < lo - margin) or np.any(pv.min(0) > hi + margin):
            far.append(k)
    if not far:
        return f
    dropped = np.isin(label, far)
    on = [name for name, i in lm.items() if dropped[i]]
    if on:
        raise FacejaxError(f"{where}: landmark '{on[0]}' lies on a piece of the mesh apart from "
                           "the face; expected every landmark on the face")
    log.warning("%s: dropped %d piece(s) of the mesh lying apart from the face (%d vertices)",
                where, len(far), int(dropped.sum()))
    return f[~np.isin(face_label, far)]


def load_face(mesh_path, landmarks_path, units: str | None = None) -> FaceMesh:
    """Load a face mesh and its landmark file into an annotated :class:`FaceMesh`.

    Args:
      mesh_path: OBJ / PLY / STL / GLB / glTF / OFF file.
      landmarks_path: landmark JSON (see module docstring).
      units: "m", "cm" or "mm"; None means metres, and a face whose size reads as centimetres
        or millimetres is refused with a message saying which ``--units`` to pass.
    Returns:
      the face, moved into the face frame and annotated (thickness, mandible, hinge, Langer).
    """
    mesh_path = Path(mesh_path)
    where = f"mesh file {mesh_path}"
    mesh = _load_trimesh(mesh_path)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    uv, tex = _visuals(mesh)
    keep, remap = merge_duplicates(v)
    # STL has no vertex list of its own: its landmark indices count merged vertices.
    stl = mesh_path.suffix.lower() == ".stl"
    lm = load_landmarks(landmarks_path, nvert=len(keep) if stl else len(v))
    missing = missing_required(lm)
    if missing:
        raise FacejaxError(
            f"landmark file {landmarks_path} lacks landmarks needed to place the skull: "
            + ", ".join(missing)
        )
    if len(keep) < len(v):
        v, f = v[keep], remap[f]
        uv = uv[keep] if uv is not None else None
        if not stl:
            lm = {k: int(remap[i]) for k, i in lm.items()}
    f = _drop_far_pieces(v, f, lm, where)
    check_surface(v, f, where)
    v, f, uv, lm = _drop_unreferenced(v, f, uv, lm, landmarks_path)
    scale = _units_scale(v, lm, units, where)
    return annotate_face(v * scale, f, lm, uv=uv, texture=tex, name=mesh_path.stem)


def save_mesh(vertices: np.ndarray, faces: np.ndarray, path, uv: np.ndarray | None = None,
              texture: np.ndarray | None = None) -> Path:
    """Write a triangle mesh (OBJ, PLY, STL, GLB, OFF) atomically, with UVs and texture if given.

    OBJ writes ``<stem>.mtl`` and ``<stem>.png`` beside the mesh when a texture is given; GLB
    embeds it. Returns the mesh path.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES or suffix == ".gltf":
        raise FacejaxError(
            f"cannot write mesh {path}: unsupported format '{path.suffix}'; expected .obj, .ply, "
            ".stl, .glb or .off"
        )
    visual = None
    if uv is not None:
        img = None
        if texture is not None:
            img = PIL.Image.fromarray(np.asarray(texture, dtype=np.uint8))
        visual = trimesh.visual.TextureVisuals(uv=np.asarray(uv, dtype=np.float64), image=img)
        if img is not None:
            visual.material.name = path.stem
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False,
                           visual=visual)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".obj":
        has_tex = uv is not None and texture is not None
        text, files = export_obj(mesh, include_texture=has_tex, return_texture=True,
                                 mtl_name=f"{path.stem}.mtl" if has_tex else None)
        for name, data in files.items():
            with atomic_path(path.parent / name) as tmp:
                tmp.write_bytes(data)
        with atomic_path(path) as tmp:
            tmp.write_text(text)
        return path
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type=suffix[1:])
    return path


def save_landmarks(landmarks: dict[str, int], path) -> Path:
    """Write name -> vertex index as JSON (iBUG points first, in scheme order)."""
    ib = {k: int(landmarks[k]) for k in (ibug_name(i) for i in range(NUM_IBUG)) if k in landmarks}
    rest = {k: int(v) for k, v in sorted(landmarks.items()) if k not in ib}
    write_json(path, {**ib, **rest})
    return Path(path)


def save_face(face: FaceMesh, path, landmarks_path=None) -> tuple[Path, Path]:
    """Write a face's mesh (with UVs and texture) and its landmarks JSON beside it.

    Args:
      path: mesh file (.obj, .ply, .glb, ...).
      landmarks_path: default ``<stem>.landmarks.json`` next to the mesh.
    Returns:
      (mesh path, landmarks path); ``load_face`` reads the pair back.
    """
    path = Path(path)
    lpath = (Path(landmarks_path) if landmarks_path
             else path.with_name(f"{path.stem}.landmarks.json"))
    save_mesh(face.vertices, face.faces, path, uv=face.uv, texture=face.texture)
    save_landmarks(face.landmarks, lpath)
    return path, lpath
