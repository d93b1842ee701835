"""Tracks imported from another tool (``--import-tracks``).

A table read by :func:`facejax.vision.tracks_io.read_tracks` (iBUG-68 ids, or named points
with a correspondence map to mesh vertices) becomes a :class:`~facejax.vision.track.Tracks`,
so that the fit takes it like the tracker's own output.
"""

from __future__ import annotations

import numpy as np

from facejax.errors import FacejaxError
from facejax.vision.track import Tracks
from facejax.vision.tracks_io import NIBUG, SCHEME


def tracks_from_table(table, face, vertex_map: dict | None, width: int, height: int,
                      fps: float = 0.0, nframe: int | None = None) -> Tracks:
    """:class:`~facejax.vision.track.Tracks` from imported tracks
    (:func:`facejax.vision.tracks_io.read_tracks`).

    Points are identified by iBUG-68 id (0-67, tied to ``face.ibug68``) when no ``vertex_map``
    is given — the file must then hold exactly the 68 iBUG ids — or by name/id through the
    ``vertex_map`` (point → vertex). Missing (frame, point) rows are carried as confidence 0.
    """
    src = table.source
    keys = list(table.keys)
    if vertex_map is None:
        bad = [k for k in keys if not (isinstance(k, int) and 0 <= k < NIBUG)]
        if bad:
            raise FacejaxError(f"{src}: point {bad[0]!r} is not an iBUG-68 id (0-67); give a "
                               "correspondence map (--correspondence) for other point names")
        if len(keys) != NIBUG:
            raise FacejaxError(f"{src}: has {len(keys)} distinct landmarks; expected the "
                               f"{NIBUG} iBUG-68 points (ids 0-67)")
        order = np.argsort(np.asarray(keys))
        ids = np.asarray(keys)[order]
        vertices = face.ibug68[ids]
        names = None
        scheme = SCHEME
    else:
        vm = {str(k): int(v) for k, v in vertex_map.items()}
        missing = [k for k in keys if str(k) not in vm]
        if missing:
            raise FacejaxError(f"{src}: point {missing[0]!r} is not in the correspondence map "
                               f"({len(vm)} points)")
        order = np.arange(len(keys))
        ids = np.arange(len(keys))
        vertices = np.array([vm[str(k)] for k in keys], dtype=np.int64)
        names = tuple(str(k) for k in keys)
        scheme = "named"
    uv = table.uv[:, order]
    conf = table.confidence[:, order]
    if nframe is not None and uv.shape[0] < nframe:
        pad = nframe - uv.shape[0]
        uv = np.concatenate([uv, np.full((pad, *uv.shape[1:]), np.nan)])
        conf = np.concatenate([conf, np.zeros((pad, conf.shape[1]))])
    conf = np.where(np.isfinite(uv).all(-1), conf, 0.0)
    if not np.any(conf > 0):
        raise FacejaxError(f"{src}: every track has confidence 0")
    return Tracks(ids=np.asarray(ids, np.int64), vertices=np.asarray(vertices, np.int64),
                  uv=uv, confidence=conf, head_pose=None, pose_rms=None, width=int(width),
                  height=int(height), fps=float(fps), method="imported", scheme=scheme,
                  names=names, settings={}, info={"source": src})
