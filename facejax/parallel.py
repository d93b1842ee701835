"""Batches sharded over devices: a per-item function mapped over a batch split across a mesh.

:func:`sharded_vmap` is ``jax.vmap`` whose batch axis is laid out over every device of a
one-axis mesh (``Mesh(jax.devices(), ("batch",))``) with a :class:`jax.sharding.NamedSharding`:
the batch is padded to a multiple of the device count (with copies of its last item, so padded
items are valid inputs), each device computes its slice, and the result is trimmed back. Items
are independent, so the result equals the unsharded ``vmap`` (tests/test_parallel.py checks it
on 4 CPU devices). Arguments that are not batched (``in_axes`` None: a model, a solver) are
replicated on every device.

On one host the mesh is every local device (GPUs: ``jax.devices()`` of the GPU backend). On
several hosts, call ``jax.distributed.initialize()`` first thing in every process (one process
per host); ``jax.devices()`` is then the global device list, the mesh spans the hosts, every
process passes the same full batch, and the result is gathered back to every process.
On CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before jax is imported)
splits the host into N devices for testing.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def batch_mesh(devices: Sequence | None = None) -> Mesh:
    """A one-axis mesh named ``"batch"`` over ``devices`` (default: all of ``jax.devices()``)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("batch_mesh: no devices")
    return Mesh(np.array(devs), (BATCH_AXIS,))


def padded_size(n: int, ndevice: int) -> int:
    """``n`` rounded up to a multiple of ``ndevice`` (at least ``ndevice``)."""
    return max(1, math.ceil(n / ndevice)) * ndevice


def _pad(x, size: int):
    n = x.shape[0]
    if n == size:
        return x
    reps = jnp.broadcast_to(x[-1:], (size - n, *x.shape[1:]))
    return jnp.concatenate([jnp.asarray(x), reps.astype(x.dtype)])


def _batch_size(args, axes) -> int:
    sizes = {int(leaf.shape[0]) for a, ax in zip(args, axes, strict=True) if ax == 0
             for leaf in jax.tree.leaves(eqx.filter(a, eqx.is_array))}
    if not sizes:
        raise ValueError("sharded_vmap: no batched array argument (in_axes 0)")
    if len(sizes) > 1:
        raise ValueError(f"sharded_vmap: batched arguments disagree on the batch size: "
                         f"{sorted(sizes)}")
    n = sizes.pop()
    if n < 1:
        raise ValueError("sharded_vmap: empty batch")
    return n


def sharded_vmap(fn: Callable, *args, in_axes: int | None | Sequence[int | None] = 0,
                 mesh: Mesh | None = None) -> Any:
    """``jax.vmap(fn, in_axes)(*args)`` with the batch sharded over ``mesh``'s ``"batch"`` axis.

    Args:
      fn: a jittable per-item function of ``args`` (pytrees; equinox modules are fine).
      in_axes: per argument, 0 (batched along the leading axis of every array leaf) or None
        (replicated); one value for all arguments.
      mesh: a mesh with a ``"batch"`` axis (default :func:`batch_mesh`).

    Returns:
      ``fn``'s outputs stacked along a leading batch axis of the input's size (the padding
      trimmed), as arrays sharded over the mesh (gathered to every process on several hosts).
    """
    axes = tuple(in_axes) if isinstance(in_axes, list | tuple) else (in_axes,) * len(args)
    if len(axes) != len(args):
        raise ValueError(f"sharded_vmap: {len(axes)} in_axes for {len(args)} arguments")
    if any(ax not in (0, None) for ax in axes):
        raise ValueError(f"sharded_vmap: in_axes must be 0 or None, got {axes}")
    mesh = batch_mesh() if mesh is None else mesh
    if BATCH_AXIS not in mesh.axis_names:
        raise ValueError(f"sharded_vmap: the mesh has no {BATCH_AXIS!r} axis "
                         f"({mesh.axis_names})")
    n = _batch_size(args, axes)
    size = padded_size(n, mesh.shape[BATCH_AXIS])
    split = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    whole = NamedSharding(mesh, PartitionSpec())

    def place(a, ax):
        if ax == 0:
            return jax.tree.map(lambda x: jax.device_put(_pad(x, size), split)
                                if eqx.is_array(x) else x, a)
        return jax.tree.map(lambda x: jax.device_put(x, whole) if eqx.is_array(x) else x, a)

    placed = [place(a, ax) for a, ax in zip(args, axes, strict=True)]
    out = _mapped(fn, axes)(*placed)
    if jax.process_count() > 1:  # not every shard is addressable here: gather, then trim

        out = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree.map(lambda x: x[:n] if eqx.is_array(x) else x, out)


_CACHE: dict = {}


def _mapped(fn, axes):
    """One compiled ``filter_jit(filter_vmap(fn))`` per (function, in_axes)."""
    key = (fn, axes)
    if key not in _CACHE:
        _CACHE[key] = eqx.filter_jit(eqx.filter_vmap(fn, in_axes=axes))
    return _CACHE[key]
