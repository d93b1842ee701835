"""The edge graph of a triangle mesh: distances over its surface (numpy + scipy, no OpenCV).

Distances over the skin, not through the air, keep neighbourhoods on their own side of the
mouth slit and the eye openings. The tracker takes its point neighbours and template masks
from them (:mod:`facejax.vision.points`, :mod:`facejax.vision.templates`), and the fit's window
stencils (:mod:`facejax.fit.stencil`) the reach of each tracked point's window.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def mesh_graph(vertices, faces):
    """(nvert, nvert) sparse graph of a triangle mesh's edges weighted by their length (m):
    distances over the surface (scipy's ``dijkstra``)."""
    f = np.asarray(faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    return sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                         shape=(n, n)).tocsr()
