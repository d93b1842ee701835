"""The network, its checkpoint folder, and prediction.

``Transducer``: an MLP from standardised inputs (:mod:`facejax.transducer.features`) to
``u = lo + (hi − lo) σ(z)``, so every prediction lies within the controls' bounds. A trained
transducer is a folder::

  transducer.eqx    the MLP's leaves (equinox.tree_serialise_leaves)
  transducer.json   format, hyper-parameters (widths, activation), the input normalisation
                    (mean, std), the bounds, the control names and the feature vertices

:func:`load_transducer` rebuilds the skeleton from the JSON and reads the leaves into it;
:func:`predict` maps a clip's features to controls.
"""

from __future__ import annotations

import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from facejax.atomic import atomic_path, write_json
from facejax.errors import FacejaxError
from facejax.fit.observe import FIT_CONTROLS, NFIT, fit_bounds
from facejax.transducer.features import batch_inputs, neutral_jit

FORMAT = "facejax-transducer"
VERSION = 1
WEIGHTS = "transducer.eqx"
META = "transducer.json"
ACTIVATIONS = {"relu": jax.nn.relu, "gelu": jax.nn.gelu, "tanh": jnp.tanh, "swish": jax.nn.swish}


class MLP(eqx.Module):
    """Linear layers of the given widths with ``activation`` between them (none after the last)."""

    layers: tuple[eqx.nn.Linear, ...]
    activation: str = eqx.field(static=True)

    def __init__(self, nin: int, hidden, nout: int, activation: str, key: jax.Array,
                 dtype=jnp.float32):
        if activation not in ACTIVATIONS:
            raise FacejaxError(f"transducer.activation: expected one of "
                               f"{', '.join(ACTIVATIONS)}, got {activation!r}")
        sizes = [int(nin), *[int(h) for h in hidden], int(nout)]
        keys = jax.random.split(key, len(sizes) - 1)
        self.layers = tuple(eqx.nn.Linear(a, b, key=k, dtype=dtype)
                            for a, b, k in zip(sizes[:-1], sizes[1:], keys, strict=True))
        self.activation = activation

    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        for layer in self.layers[:-1]:
            x = act(layer(x))
        return self.layers[-1](x)


class Transducer(eqx.Module):
    """mlp; x_mean, x_std (nin,): input standardisation; lo, hi (NFIT,): the controls' bounds;
    vertices (n,) int: the mesh vertex of every feature point it was trained on."""

    mlp: MLP
    x_mean: jax.Array
    x_std: jax.Array
    lo: jax.Array
    hi: jax.Array
    vertices: tuple[int, ...] = eqx.field(static=True,
                                          converter=lambda v: tuple(int(i) for i in v))

    def logits(self, x: jax.Array) -> jax.Array:
        """(NFIT,) pre-sigmoid outputs of one raw input ``x`` (nin,)."""
        return self.mlp((x - self.x_mean) / self.x_std)

    def __call__(self, x: jax.Array) -> jax.Array:
        """(NFIT,) controls within their bounds of one raw input ``x`` (nin,)."""
        return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(self.logits(x))


def make_transducer(mlp: MLP, x_mean, x_std, vertices, dtype=jnp.float32) -> Transducer:
    lo, hi = fit_bounds()
    return Transducer(mlp=mlp, x_mean=jnp.asarray(x_mean, dtype), x_std=jnp.asarray(x_std, dtype),
                      lo=jnp.asarray(lo, dtype), hi=jnp.asarray(hi, dtype),
                      vertices=np.asarray(vertices))


def _hyper(tr: Transducer) -> dict:
    layers = tr.mlp.layers
    return {"nin": int(layers[0].in_features),
            "hidden": [int(layer.out_features) for layer in layers[:-1]],
            "nout": int(layers[-1].out_features), "activation": tr.mlp.activation}


def save_transducer(folder: str | Path, tr: Transducer, extra: dict | None = None) -> None:
    """Write ``transducer.eqx`` and ``transducer.json`` into ``folder`` (each atomically)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(folder / WEIGHTS) as tmp:
        eqx.tree_serialise_leaves(tmp, tr.mlp)
    meta = {"format": FORMAT, "version": VERSION, "hyper": _hyper(tr),
            "dtype": str(np.asarray(tr.x_mean).dtype),
            "normalisation": {"x_mean": np.asarray(tr.x_mean, float).tolist(),
                              "x_std": np.asarray(tr.x_std, float).tolist(),
                              "inputs": "pose-free feature displacements / face size "
                                        "(x, y per point), then head rotation (rad)"},
            "bounds": {"lo": np.asarray(tr.lo, float).tolist(),
                       "hi": np.asarray(tr.hi, float).tolist()},
            "control_names": list(FIT_CONTROLS), "vertices": list(tr.vertices),
            **(extra or {})}
    write_json(folder / META, meta)


def load_transducer(path: str | Path) -> Transducer:
    """The :class:`Transducer` saved in folder ``path`` (one-line :class:`FacejaxError` when the
    folder is missing, is not a transducer folder, or its files are damaged)."""
    folder = Path(path)
    where = f"transducer {folder}"
    if not folder.is_dir():
        raise FacejaxError(f"{where}: no such folder (train one with `facejax transducer "
                           "train`)")
    if not (folder / META).is_file() or not (folder / WEIGHTS).is_file():
        raise FacejaxError(f"{where}: not a transducer folder (expected {META} and {WEIGHTS})")
    try:
        meta = json.loads((folder / META).read_text())
    except (OSError, ValueError) as err:
        raise FacejaxError(f"{where}: {META} is not valid JSON ({err})") from None
    try:
        if meta.get("format") != FORMAT:
            raise ValueError(f"format {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("version") != VERSION:
            raise ValueError(f"version {meta.get('version')!r}, expected {VERSION}")
        if list(meta["control_names"]) != list(FIT_CONTROLS):
            raise ValueError("its control names differ from this facejax's")
        h = meta["hyper"]
        dtype = jnp.dtype(meta.get("dtype", "float32"))
        nin, nout = int(h["nin"]), int(h["nout"])
        norm = meta["normalisation"]
        x_mean = np.asarray(norm["x_mean"], float)
        x_std = np.asarray(norm["x_std"], float)
        vertices = np.asarray(meta["vertices"], np.int64)
        if nout != NFIT or x_mean.shape != (nin,) or x_std.shape != (nin,):
            raise ValueError("normalisation or output size does not match the network")
        if nin != 2 * len(vertices) + 3:
            raise ValueError("input size does not match the feature vertices")
        skeleton = MLP(nin, h["hidden"], nout, h["activation"], jax.random.PRNGKey(0), dtype)
    except FacejaxError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise FacejaxError(f"{where}: {META} is not a valid transducer description "
                           f"({err})") from None
    try:
        mlp = eqx.tree_deserialise_leaves(folder / WEIGHTS, skeleton)
    except Exception as err:  # equinox/numpy raise assorted errors on a damaged file
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise FacejaxError(f"{where}: {WEIGHTS} is damaged or does not match {META} "
                           f"({first[:120]})") from None
    tr = make_transducer(mlp, x_mean, x_std, vertices, dtype)
    lo, hi = np.asarray(meta["bounds"]["lo"]), np.asarray(meta["bounds"]["hi"])
    if lo.shape != (NFIT,) or hi.shape != (NFIT,):
        raise FacejaxError(f"{where}: {META} has bounds of the wrong size")
    return eqx.tree_at(lambda t: (t.lo, t.hi), tr, (jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)))


@eqx.filter_jit
def _predict(tr: Transducer, obs, ref, uv, pose, weight):
    x = batch_inputs(obs, ref, uv, pose, weight)
    return jax.vmap(tr)(x.astype(tr.x_mean.dtype))


def check_points(tr: Transducer, obs) -> None:
    """A one-line error unless ``obs`` observes the feature points ``tr`` was trained on."""
    v = tuple(int(i) for i in np.asarray(obs.vertices))
    if v != tr.vertices:
        raise FacejaxError(f"transducer: trained on {len(tr.vertices)} feature points, the "
                           f"observer has {len(v)} different ones (use the same landmark "
                           "scheme, facejax.vision.points.default_landmark_vertices)")


def predict(tr: Transducer, obs, uv, pose, confidence=None, ref=None) -> np.ndarray:
    """(nframe, NFIT) controls, within their bounds, of features ``uv`` (nframe, n, 2) px at
    head poses ``pose`` (nframe, 6), seen through ``obs`` (its face, camera and points).

    confidence (nframe, n): points with 0 (or a non-finite ``uv``) count as unmoved. ref: the
    :class:`~facejax.transducer.features.Neutral` of ``obs`` (computed when not given)."""
    check_points(tr, obs)
    uv = np.asarray(uv, np.float64)
    pose = np.asarray(pose, np.float64)
    if uv.ndim != 3 or uv.shape[1:] != (len(tr.vertices), 2):
        raise FacejaxError(f"transducer: expected features (nframe, {len(tr.vertices)}, 2), "
                           f"got {uv.shape}")
    if pose.shape != (uv.shape[0], 6):
        raise FacejaxError(f"transducer: expected poses ({uv.shape[0]}, 6), got {pose.shape}")
    dtype = np.asarray(obs.basis.origin).dtype
    ref = neutral_jit(obs) if ref is None else ref
    w = None if confidence is None else jnp.asarray(confidence, dtype)
    return np.asarray(_predict(tr, obs, ref, jnp.asarray(uv, dtype), jnp.asarray(pose, dtype),
                               w), np.float64)
