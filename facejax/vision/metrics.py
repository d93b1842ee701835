"""Tracking accuracy against known truth (synthetic clips, benchmarks and experiments).

Statistics of the pixel distance between tracked points and their true positions, over the
entries a mask selects (e.g. the points the renderer finds visible).
"""

from __future__ import annotations

import math

import numpy as np


def tracking_error(tracks_uv, truth_uv, mask=None) -> dict:
    """Mean, 95th percentile and max of the pixel distance between two (T, n, 2) tracks over
    the entries where ``mask`` (T, n) is true (all by default)."""
    e = np.linalg.norm(np.asarray(tracks_uv, float) - np.asarray(truth_uv, float), axis=-1)
    m = np.isfinite(e) if mask is None else (np.asarray(mask, bool) & np.isfinite(e))
    v = e[m]
    if v.size == 0:
        return {"mean": math.nan, "p95": math.nan, "max": math.nan, "count": 0}
    return {"mean": float(v.mean()), "p95": float(np.percentile(v, 95)), "max": float(v.max()),
            "count": int(v.size)}
