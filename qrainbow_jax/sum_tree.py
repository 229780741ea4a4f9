"""A float32 sum tree whose internal nodes are always exactly the pairwise sums of their children.

Layout: one flat ``f32[2L]`` array in heap order, ``L = 2**depth >= capacity``. Node 1 is the root,
node ``n`` has children ``2n`` and ``2n + 1``, leaves live at ``[L, 2L)`` (leaf ``i`` is node
``L + i``), and node 0 is unused. Leaves past ``capacity`` stay 0, so they are never drawn.

Two choices make the tree exact instead of drifting (flashbax 0.1.3 propagates ``new - old``
deltas, so its internal nodes accumulate float32 rounding error, issue #52 there):

* **Updates recompute, never accumulate.** After the leaves are written, every ancestor on the
  updated paths is set to ``fl(left + right)`` of its current children, bottom up. The tree is
  therefore bit-identical to :func:`rebuild` of its leaves at all times; no periodic rebuild is
  needed and none can change anything.
* **Sampling descends with a fresh uniform per level.** At node ``n`` the draw goes left with
  probability ``left / tree[n]``, resolved to the float32 uniform's grain (2^-23) plus one
  rounding. For an item whose branch ratios are not tiny that is a relative error of about
  ``depth * 2.4e-7`` (4e-6 at 10^5 items), whatever the capacity. The classic one-uniform
  descent (``u = U * root``, subtract on the way down) and the float32 cumulative-sum +
  ``searchsorted`` sampler both place item boundaries with an *absolute* error of about
  ``1e-7 * root``, i.e. a *relative* error of up to ``capacity * 1e-7`` for an average item
  (1 % at 10^5 items, 10 % at 10^6). A child whose sum is 0 is never entered, so zero-priority
  (and unfilled) leaves are never drawn.

Draws are i.i.d. proportional (as in OpenAI baselines / PyMARL2), not stratified.
All functions are pure, shape-static and work under ``jit``, ``vmap`` and ``lax.scan``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def depth_for(capacity: int) -> int:
    """Number of levels below the root: the smallest ``d >= 1`` with ``2**d >= capacity``."""
    return max(1, math.ceil(math.log2(capacity)))


def init(capacity: int) -> jax.Array:
    """An all-zero tree for ``capacity`` leaves: ``f32[2 * 2**depth_for(capacity)]``."""
    return jnp.zeros((2 * 2 ** depth_for(capacity),), jnp.float32)


def num_leaves(tree: jax.Array) -> int:
    """``L``, the number of leaf slots (a power of two, static)."""
    return tree.shape[-1] // 2


def total(tree: jax.Array) -> jax.Array:
    """The root: the sum of all leaves."""
    return tree[1]


def leaves(tree: jax.Array, capacity: int) -> jax.Array:
    """``f32[capacity]``: the leaf values."""
    size = num_leaves(tree)
    return tree[size : size + capacity]


def last_write_wins(indices: jax.Array) -> jax.Array:
    """``bool[B]``: True where no later position in ``indices`` holds the same index.

    Writing only these positions gives the result of applying the writes one by one, in order,
    with a scatter whose indices are unique (so the result does not depend on scatter order).
    O(B^2) compares, which is nothing for B in the hundreds.
    """
    pos = jnp.arange(indices.shape[0])
    later_same = (indices[None, :] == indices[:, None]) & (pos[None, :] > pos[:, None])
    return ~jnp.any(later_same, axis=1)


def set_leaves(
    tree: jax.Array,
    indices: jax.Array,
    values: jax.Array,
    valid: jax.Array | None = None,
    unique: bool = False,
) -> jax.Array:
    """Write ``values`` to leaves ``indices`` and recompute their ancestors exactly.

    Args:
        tree: ``f32[2L]`` sum tree.
        indices: ``i32[B]`` leaf indices in ``[0, L)``.
        values: ``f32[B]`` new leaf values (>= 0).
        valid: optional ``bool[B]``; positions where it is False are ignored.
        unique: set True only when ``indices`` are known to be distinct (skips the O(B^2)
            duplicate resolution). Otherwise duplicates resolve as "the last one wins".

    Returns:
        The updated tree, bit-identical to ``rebuild`` of its new leaves.
    """
    size = num_leaves(tree)
    depth = size.bit_length() - 1
    indices = indices.astype(jnp.int32)
    keep = jnp.ones(indices.shape, bool) if valid is None else valid
    if not unique:
        keep = keep & last_write_wins(jnp.where(keep, indices, -1))
    drop = 2 * size  # out of range: the scatter drops it
    nodes = jnp.where(keep, size + indices, drop)
    tree = tree.at[nodes].set(values.astype(tree.dtype), mode="drop")
    # Ancestors: positions that share a node write the same value, so duplicates are harmless.
    # Ignored positions recompute the path of leaf 0 instead, which is a no-op.
    nodes = jnp.where(nodes < drop, nodes, size)

    def up_one_level(_: int, carry: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        tree, nodes = carry
        nodes = nodes >> 1
        return tree.at[nodes].set(tree[2 * nodes] + tree[2 * nodes + 1]), nodes

    tree, _ = jax.lax.fori_loop(0, depth, up_one_level, (tree, nodes))
    return tree


def rebuild(tree: jax.Array) -> jax.Array:
    """Recompute every internal node from the leaves (``fl(left + right)``, bottom up)."""
    size = num_leaves(tree)
    level = tree[size:]
    levels = [level]
    while level.shape[0] > 1:
        level = level[0::2] + level[1::2]
        levels.append(level)
    return jnp.concatenate([tree[:1], *levels[::-1]])


def sample(tree: jax.Array, key: jax.Array, batch_size: int) -> jax.Array:
    """``i32[batch_size]`` leaf indices drawn i.i.d. with probability ``leaf / root``.

    Requires ``root > 0``. Each level uses its own uniform, so the per-item error does not grow
    with the capacity (see the module docstring). Never returns a zero leaf.
    """
    size = num_leaves(tree)
    depth = size.bit_length() - 1
    uniforms = jax.random.uniform(key, (depth, batch_size), jnp.float32)

    def down_one_level(level: int, nodes: jax.Array) -> jax.Array:
        left = tree[2 * nodes]
        right = tree[2 * nodes + 1]
        go_right = (left <= 0) | ((right > 0) & (uniforms[level] * tree[nodes] >= left))
        return 2 * nodes + go_right.astype(jnp.int32)

    nodes = jax.lax.fori_loop(0, depth, down_one_level, jnp.ones((batch_size,), jnp.int32))
    return nodes - size
