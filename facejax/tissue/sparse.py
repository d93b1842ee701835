"""The lattice's Hessian as a block-sparse matrix: its pattern (host side), assembly, product.

The implicit solvers' Newton systems are solved by CG, one matrix–vector product per
iteration. An autodiff Hessian–vector product of the whole lattice costs ~18 ms on level 1
(2-core CPU); the same product with the Hessian assembled once per Newton step, as 3×3
blocks in a fixed sparsity pattern (ELL: every free node's row holds the same number of
blocks), costs ~2 ms.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


class HessianPattern(eqx.Module):
    """Where the lattice's Hessian blocks live (host-built, :func:`hessian_pattern`).

    ``cols`` (nfree, K): the free nodes of each row's K blocks (rows with fewer neighbours are
    padded with the row's own node and a zero block). Each element's blocks have a flat slot
    ``row * K + k``: ``spring_slots`` (nspring, 4) for the (i, i), (j, j), (i, j), (j, i)
    blocks of each spring, ``prism_slots`` (nprism, 36) for each prism's corner pairs (a, b)
    in row-major order, and ``diag`` (nfree,) each node's own block. A block that touches a
    bone node (fixed) goes to the dump slot ``nfree * K``.
    """

    cols: jax.Array
    spring_slots: jax.Array
    prism_slots: jax.Array
    diag: jax.Array


def hessian_pattern(spring_ij: np.ndarray, prism_nodes: np.ndarray, nfree: int) -> HessianPattern:
    """The :class:`HessianPattern` of a lattice's springs (nspring, 2) and prisms (nprism, 6),
    node indices with the ``nfree`` free nodes first (numpy, host side)."""
    ij = np.asarray(spring_ij, np.int64)
    pn = np.asarray(prism_nodes, np.int64)
    rows = np.concatenate([ij[:, [0, 1, 0, 1]].ravel(), np.repeat(pn, 6, axis=1).ravel()])
    cols = np.concatenate([ij[:, [0, 1, 1, 0]].ravel(), np.tile(pn, (1, 6)).ravel()])
    valid = (rows < nfree) & (cols < nfree)
    node = np.arange(nfree, dtype=np.int64)
    keys = np.unique(np.concatenate([rows[valid] * nfree + cols[valid], node * nfree + node]))
    krow, kcol = keys // nfree, keys % nfree
    count = np.bincount(krow, minlength=nfree)
    width = int(count.max())
    pos = np.arange(len(keys)) - np.concatenate([[0], np.cumsum(count)[:-1]])[krow]
    ell = np.repeat(node[:, None], width, axis=1)
    ell[krow, pos] = kcol
    flat = krow * width + pos
    dump = nfree * width
    where = np.searchsorted(keys, np.where(valid, rows * nfree + cols, 0))
    slots = np.where(valid, flat[where], dump)
    ns = 4 * len(ij)

    def i32(a):
        return jnp.asarray(a, jnp.int32)

    return HessianPattern(cols=i32(ell), spring_slots=i32(slots[:ns].reshape(-1, 4)),
                          prism_slots=i32(slots[ns:].reshape(-1, 36)),
                          diag=i32(flat[np.searchsorted(keys, node * nfree + node)]))


def assemble(pattern: HessianPattern, spring_blocks: jax.Array, prism_blocks: jax.Array,
             node_blocks: jax.Array) -> jax.Array:
    """(nfree, 3, 3K) N/m: the block-sparse matrix of ``pattern`` from each spring's Hessian
    in its end-to-end vector (nspring, 3, 3), each prism's in its 18 node coordinates
    (nprism, 18, 18) and each free node's own (nfree, 3, 3). Row ``r`` holds its K blocks
    side by side (the rows of node r's three coordinates against the coordinates of
    ``pattern.cols[r]``), the layout whose product XLA:CPU runs fastest (2× the (K, 3, 3)
    one)."""
    nfree, width = pattern.cols.shape
    hs = spring_blocks
    sb = jnp.stack([hs, hs, -hs, -hs], axis=1).reshape(-1, 3, 3)
    pb = prism_blocks.reshape(-1, 6, 3, 6, 3).transpose(0, 1, 3, 2, 4).reshape(-1, 3, 3)
    vals = jnp.concatenate([sb, pb])
    slots = jnp.concatenate([pattern.spring_slots.ravel(), pattern.prism_slots.ravel()])
    flat = jax.ops.segment_sum(vals, slots, nfree * width + 1)[:-1]
    flat = flat.at[pattern.diag].add(node_blocks)
    return flat.reshape(nfree, width, 3, 3).transpose(0, 2, 1, 3).reshape(nfree, 3, 3 * width)


def block_matvec(cols: jax.Array, blocks: jax.Array, v: jax.Array) -> jax.Array:
    """(nfree, 3): the block-sparse matrix (``cols`` (nfree, K), ``blocks`` (nfree, 3, 3K) of
    :func:`assemble`) times ``v`` (nfree, 3)."""
    return jnp.einsum("nim,nm->ni", blocks, v[cols].reshape(v.shape[0], -1))


def projected_product(cols: jax.Array, blocks: jax.Array, basis: jax.Array,
                      chunk: int = 32) -> jax.Array:
    """(r, r): Bᵀ A B for the block-sparse matrix A (``cols`` (nfree, K), ``blocks``
    (nfree, 3, 3K) of :func:`assemble`) and a dense ``basis`` B (nfree, 3, r).

    Rows are taken ``chunk`` nodes at a time (a ``lax.scan``), so the neighbours' rows of B
    that each row gathers, K × 3 × r numbers per node, never exist for the whole lattice at
    once: on level 0 (r = 96) that full gather is 100 MB and XLA:CPU spent ~50 ms on it alone,
    against ~20 ms for the whole chunked product."""
    n, width = cols.shape
    r = basis.shape[-1]
    pad = (-n) % chunk

    def split(a):
        return jnp.pad(a, ((0, pad),) + ((0, 0),) * (a.ndim - 1)).reshape(-1, chunk, *a.shape[1:])

    def rows(h, part):
        c, b, own = part
        ab = jnp.einsum("nim,nmr->nir", b, basis[c].reshape(chunk, 3 * width, r))
        return h + own.reshape(-1, r).T @ ab.reshape(-1, r), None

    h, _ = jax.lax.scan(rows, jnp.zeros((r, r), basis.dtype),
                        (split(cols), split(blocks), split(basis)))
    return h

