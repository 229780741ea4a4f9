"""Replay buffers in device arrays: proportional prioritised (PER) and uniform, flashbax-style.

``make_prioritised_buffer(...)`` / ``make_uniform_buffer(...)`` validate their static arguments
eagerly and return a frozen dataclass of pure functions over a ``flax.struct`` state::

    buffer = make_prioritised_buffer(capacity=10_000, sample_batch_size=32, alpha=0.6)
    state = buffer.init(example_item)                  # one item, no leading axis
    state = buffer.add(state, items)                   # leading axis k <= capacity, wraps around
    state = buffer.add(state, items, keep)             # keep: bool[]; False leaves state as is
    batch = buffer.sample(state, key, beta)            # Sample(items, indices, weights, probs)
    state = buffer.set_priorities(state, batch.indices, jnp.abs(td_error))
    ok = buffer.can_sample(state, min_size)

Items are arbitrary pytrees (e.g. the Mac-JERT record of docs/architecture.md §2); every leaf is
stored in the dtype of the example item (keep maps ``uint8``/``bfloat16`` to save memory).
Everything works under ``jit`` (donate the state), ``lax.scan`` and ``vmap`` over a leading seed
axis of the whole state. There is no Python control flow on traced values.

Priorities (docs/algorithm.md §4.5):

* ``set_priorities`` takes raw priorities ``|δ|`` and stores the leaf ``(|δ| + eps)**alpha``:
  alpha is applied once, here, and nowhere else. A leaf whose ``|δ| + eps`` is 0 stays 0, so with
  ``eps=0`` an item can be made unsampleable (also when ``alpha == 0``).
* New items get exactly ``max_priority``, the running maximum of every leaf ever stored
  (initially 1.0, as in the PER paper, PyMARL2 and flashbax), in float32, never truncated
  (flashbax 0.1.3 gives ``floor(max)``).
* Duplicate indices in one ``set_priorities`` call give the result of applying the writes one by
  one in order: the last value wins, and every value counts towards ``max_priority``.
  Indices outside the filled slots are ignored.
* Importance weights ``w_b = (N P_b)**-beta / max_k (N P_k)**-beta = (p_ref / p_b)**beta`` with
  ``p_ref`` the smallest leaf in the batch (``is_norm="batch"``: the batch maximum is exactly 1)
  or over the whole buffer (``is_norm="buffer"``, PyMARL2: maximum <= 1). N cancels.

Sampler choice (task brief: exact, no float64). Two exact-in-expectation float32 samplers were
measured on this machine's CPU under ``jit`` with a donated state, batch 32 (see the report of
issue 3 for the full table): a sum tree with per-level uniforms (``sum_tree.py``) and an O(N)
cumulative sum over the leaf array + ``jnp.searchsorted``. The tree is the one used:

* **faster**: one learner step's ``set_priorities`` 32 + sample 32 took 16-22 us with the tree
  vs 80-170 us with the cumsum at 10^4 items, and 84-250 us vs 0.8-1.4 ms at 10^5 (a loaded
  2-core CPU, inside one jitted loop): the tree is O(B log N) per call, the cumsum O(N) per
  sample (its O(B) scatter update does not make up for it);
* **more exact**: with one uniform per tree level, an average item's probability is
  ``leaf / root`` to ~``depth * 2.4e-7`` relative (4e-6 at 10^5), while a float32 cumsum places
  item boundaries with an absolute error ~``1e-7 * total``, i.e. up to ~``N * 1e-7`` relative
  per item (1 % at 10^5);
* **no drift**: internal nodes are recomputed as ``left + right`` (never updated by deltas), so
  the tree always equals a from-scratch rebuild bit for bit (docs/algorithm.md §10, test 23).

Draws are i.i.d. with replacement (duplicates in a batch are possible, as in PER).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, Literal

import chex
import jax
import jax.numpy as jnp
from flax import struct

from qrainbow_jax import sum_tree

Item = Any  # a pytree of arrays
_MAX_CAPACITY = 2**30  # int32 indices and heap nodes (2 * 2**depth) must not overflow


@struct.dataclass
class ReplayState:
    """Uniform-buffer state; every field is a device array (vmap it for a seed axis).

    Attributes:
        items: pytree like the example item, each leaf ``[capacity, *leaf.shape]``, same dtype.
        write_index: ``i32[]`` slot the next added item goes to.
        size: ``i32[]`` number of filled slots (``<= capacity``); slots ``[0, size)`` are filled.
    """

    items: Item
    write_index: jax.Array
    size: jax.Array


@struct.dataclass
class PrioritisedReplayState(ReplayState):
    """Prioritised-buffer state: ``ReplayState`` plus the sum tree.

    Attributes:
        tree: ``f32[2L]`` sum tree (heap layout, ``L = 2**ceil(log2(capacity))``); leaf ``i``
            is ``tree[L + i] = p_i**alpha`` (0 for unfilled slots); ``tree[1]`` is the total.
        max_priority: ``f32[]`` running max of the leaves ever stored (``p**alpha`` space),
            given to new items. Starts at 1.0.
    """

    tree: jax.Array
    max_priority: jax.Array


@struct.dataclass
class Sample:
    """A sampled batch.

    Attributes:
        items: pytree like the example item, each leaf ``[B, *leaf.shape]``.
        indices: ``i32[B]`` buffer slots, to pass back to ``set_priorities``.
        weights: ``f32[B]`` normalised importance weights in ``(0, 1]`` (all 1 for uniform).
        probabilities: ``f32[B]`` P(b) = leaf_b / total (``1 / size`` for uniform).
    """

    items: Item
    indices: jax.Array
    weights: jax.Array
    probabilities: jax.Array


@dataclasses.dataclass(frozen=True)
class UniformBuffer:
    """Pure functions of a uniform buffer (see the module docstring); config for reference.

    ``sample(state, key, beta=None)`` ignores ``beta`` and ``set_priorities`` returns the state
    unchanged, so a trainer can call both buffers the same way.
    """

    init: Callable[[Item], ReplayState]
    add: Callable[..., ReplayState]
    sample: Callable[..., Sample]
    set_priorities: Callable[[ReplayState, jax.Array, jax.Array], ReplayState]
    can_sample: Callable[..., jax.Array]
    capacity: int
    sample_batch_size: int


@dataclasses.dataclass(frozen=True)
class PrioritisedBuffer:
    """Pure functions of a proportional prioritised buffer; config fields for reference.

    ``priorities(state)`` returns the ``f32[capacity]`` leaves ``p**alpha`` (0 = unsampleable).
    """

    init: Callable[[Item], PrioritisedReplayState]
    add: Callable[..., PrioritisedReplayState]
    sample: Callable[[PrioritisedReplayState, jax.Array, Any], Sample]
    set_priorities: Callable[[PrioritisedReplayState, jax.Array, jax.Array], PrioritisedReplayState]
    can_sample: Callable[..., jax.Array]
    priorities: Callable[[PrioritisedReplayState], jax.Array]
    capacity: int
    sample_batch_size: int
    alpha: float
    eps: float
    is_norm: str


# --------------------------------------------------------------------------- validation


def _check_int(name: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name}={value!r}: must be an integer in [{low}, {high}]")
    return value


def _check_float(name: str, value: Any, low: float, high: float) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or not low <= value <= high:
        raise ValueError(f"{name}={value!r}: must be a finite number in [{low}, {high}]")
    return float(value)


# --------------------------------------------------------------------------- shared pieces


def _init_items(example_item: Item, capacity: int) -> Item:
    def alloc(x: Any) -> jax.Array:
        x = jnp.asarray(x)
        return jnp.zeros((capacity, *x.shape), x.dtype)

    return jax.tree.map(alloc, example_item)


def _counters() -> tuple[jax.Array, jax.Array]:
    # Two distinct buffers: a state passed with donate_argnums must not alias one array twice.
    return jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32)


def _write(
    state: ReplayState, batch: Item, capacity: int, keep: jax.Array | None
) -> tuple[Item, jax.Array, int]:
    """Trace-time checks, then write ``batch`` at the write position (wrapping). Returns slots.

    With ``keep`` (``bool[]``) False the slots get their old contents back: only those ``k``
    slots are read and written, never the whole store (a ``where`` over it would copy it).
    """
    leaves = jax.tree.leaves(batch)
    if not leaves:
        raise ValueError("add: the item batch has no array leaves")
    k = jnp.shape(leaves[0])[0] if jnp.ndim(leaves[0]) else 0
    if not 1 <= k <= capacity:
        raise ValueError(f"add: batch size {k} must be in [1, capacity={capacity}]")
    chex.assert_trees_all_equal_structs(batch, state.items)
    chex.assert_trees_all_equal_dtypes(batch, state.items)
    jax.tree.map(lambda b, s: chex.assert_shape(b, (k, *s.shape[1:])), batch, state.items)
    slots = (state.write_index + jnp.arange(k, dtype=jnp.int32)) % capacity
    if keep is not None:
        old = _gather(state.items, slots)
        batch = jax.tree.map(lambda b, o: jnp.where(keep, b, o), batch, old)
    items = jax.tree.map(lambda s, b: s.at[slots].set(b, unique_indices=True), state.items, batch)
    return items, slots, k


def _advance(
    state: ReplayState, k: int, capacity: int, keep: jax.Array | None
) -> dict[str, jax.Array]:
    k = k if keep is None else jnp.where(keep, k, 0)
    return {
        "write_index": ((state.write_index + k) % capacity).astype(jnp.int32),
        "size": jnp.minimum(state.size + k, capacity).astype(jnp.int32),
    }


def _can_sample(state: ReplayState, min_size: Any = 1) -> jax.Array:
    return (state.size >= min_size) & (state.size > 0)


def _gather(items: Item, indices: jax.Array) -> Item:
    return jax.tree.map(lambda x: x[indices], items)


def _power(p: jax.Array, alpha: float) -> jax.Array:
    """``p**alpha`` with the common exponents exact (alpha is static)."""
    if alpha == 1.0:
        return p
    if alpha == 0.0:
        return jnp.ones_like(p)
    if alpha == 0.5:
        return jnp.sqrt(p)
    return p ** jnp.float32(alpha)


# --------------------------------------------------------------------------- uniform


def make_uniform_buffer(capacity: int, sample_batch_size: int) -> UniformBuffer:
    """A uniform replay buffer (sampling with replacement over the filled slots).

    Args:
        capacity: number of slots, in [1, 2**30].
        sample_batch_size: items per ``sample``, >= 1.

    Raises:
        ValueError: naming the bad argument and its allowed range.
    """
    capacity = _check_int("capacity", capacity, 1, _MAX_CAPACITY)
    batch_size = _check_int("sample_batch_size", sample_batch_size, 1, _MAX_CAPACITY)

    def init(example_item: Item) -> ReplayState:
        return ReplayState(_init_items(example_item, capacity), *_counters())

    def add(state: ReplayState, items: Item, keep: jax.Array | None = None) -> ReplayState:
        new_items, _, k = _write(state, items, capacity, keep)
        return state.replace(items=new_items, **_advance(state, k, capacity, keep))

    def sample(state: ReplayState, key: jax.Array, beta: Any = None) -> Sample:
        del beta
        # An empty buffer gives slot 0 with weight and probability 0: call can_sample.
        size = jnp.maximum(state.size, 1)
        indices = jax.random.randint(key, (batch_size,), 0, size, dtype=jnp.int32)
        weights = jnp.full((batch_size,), state.size > 0, jnp.float32)
        prob = weights / size.astype(jnp.float32)
        return Sample(_gather(state.items, indices), indices, weights, prob)

    def set_priorities(state: ReplayState, indices: jax.Array, raw: jax.Array) -> ReplayState:
        del indices, raw
        return state

    return UniformBuffer(init, add, sample, set_priorities, _can_sample, capacity, batch_size)


# --------------------------------------------------------------------------- prioritised


def make_prioritised_buffer(
    capacity: int,
    sample_batch_size: int,
    alpha: float = 0.6,
    eps: float = 1e-6,
    is_norm: Literal["batch", "buffer"] = "batch",
) -> PrioritisedBuffer:
    """A proportional prioritised replay buffer (PER, Schaul et al. 2016) with an exact sampler.

    Args:
        capacity: number of slots, in [1, 2**30].
        sample_batch_size: items per ``sample``, >= 1.
        alpha: priority exponent in [0, 1]; leaves are ``(|δ| + eps)**alpha``.
        eps: added to raw priorities, >= 0 (docs/algorithm.md §4.5: 1e-6).
        is_norm: importance-weight normalisation, ``"batch"`` (max over the batch, default) or
            ``"buffer"`` (max over all filled, sampleable items).

    Raises:
        ValueError: naming the bad argument and its allowed range.
    """
    capacity = _check_int("capacity", capacity, 1, _MAX_CAPACITY)
    batch_size = _check_int("sample_batch_size", sample_batch_size, 1, _MAX_CAPACITY)
    alpha = _check_float("alpha", alpha, 0.0, 1.0)
    eps = _check_float("eps", eps, 0.0, math.inf)
    if is_norm not in ("batch", "buffer"):
        raise ValueError(f"is_norm={is_norm!r}: must be one of 'batch', 'buffer'")
    n_leaves = 2 ** sum_tree.depth_for(capacity)

    def init(example_item: Item) -> PrioritisedReplayState:
        write_index, size = _counters()
        return PrioritisedReplayState(
            items=_init_items(example_item, capacity),
            write_index=write_index,
            size=size,
            tree=sum_tree.init(capacity),
            max_priority=jnp.ones((), jnp.float32),
        )

    def add(
        state: PrioritisedReplayState, items: Item, keep: jax.Array | None = None
    ) -> PrioritisedReplayState:
        new_items, slots, k = _write(state, items, capacity, keep)
        leaf = jnp.broadcast_to(state.max_priority, (k,))
        valid = None if keep is None else jnp.broadcast_to(keep, (k,))
        tree = sum_tree.set_leaves(state.tree, slots, leaf, valid=valid, unique=True)
        advanced = _advance(state, k, capacity, keep)
        return state.replace(items=new_items, tree=tree, **advanced)

    def sample(state: PrioritisedReplayState, key: jax.Array, beta: Any) -> Sample:
        total = sum_tree.total(state.tree)
        # An empty (all-zero) tree gives slot 0 with weight and probability 0: call can_sample.
        indices = jnp.where(total > 0, sum_tree.sample(state.tree, key, batch_size), 0)
        leaf = state.tree[n_leaves + indices]
        positive = leaf > 0
        if is_norm == "batch":
            ref = jnp.min(jnp.where(positive, leaf, jnp.inf))
        else:
            all_leaves = sum_tree.leaves(state.tree, capacity)
            ref = jnp.min(jnp.where(all_leaves > 0, all_leaves, jnp.inf))
        ratio = jnp.where(positive, ref / jnp.where(positive, leaf, 1.0), 0.0)
        weights = jnp.where(positive, ratio ** jnp.asarray(beta, jnp.float32), 0.0)
        prob = jnp.where(positive, leaf / jnp.where(positive, total, 1.0), 0.0)
        return Sample(_gather(state.items, indices), indices, weights, prob)

    def set_priorities(
        state: PrioritisedReplayState, indices: jax.Array, raw_priorities: jax.Array
    ) -> PrioritisedReplayState:
        chex.assert_rank([indices, raw_priorities], 1)
        chex.assert_equal_shape([indices, raw_priorities])
        indices = indices.astype(jnp.int32)
        p = jnp.abs(raw_priorities.astype(jnp.float32)) + jnp.float32(eps)
        leaf = jnp.where(p > 0, _power(p, alpha), 0.0)
        valid = (indices >= 0) & (indices < state.size)
        tree = sum_tree.set_leaves(state.tree, indices, leaf, valid=valid)
        new_max = jnp.max(jnp.where(valid, leaf, 0.0), initial=0.0)
        return state.replace(tree=tree, max_priority=jnp.maximum(state.max_priority, new_max))

    def priorities(state: PrioritisedReplayState) -> jax.Array:
        return sum_tree.leaves(state.tree, capacity)

    return PrioritisedBuffer(
        init,
        add,
        sample,
        set_priorities,
        _can_sample,
        priorities,
        capacity,
        batch_size,
        alpha,
        eps,
        is_norm,
    )


# --------------------------------------------------------------------------- beta schedule


def linear_beta_schedule(beta0: float = 0.4, num_steps: int = 1) -> Callable[[Any], jax.Array]:
    """``step -> beta``, linear from ``beta0`` at step 0 to 1 at ``num_steps``, then 1 (pure).

    Args:
        beta0: initial beta in [0, 1] (Rainbow: 0.4).
        num_steps: annealing length, >= 1 (e.g. the number of learner updates).
    """
    beta0 = _check_float("beta0", beta0, 0.0, 1.0)
    num_steps = _check_int("num_steps", num_steps, 1, 2**62)

    def schedule(step: Any) -> jax.Array:
        frac = jnp.clip(jnp.asarray(step, jnp.float32) / num_steps, 0.0, 1.0)
        return jnp.float32(beta0) + (1.0 - jnp.float32(beta0)) * frac

    return schedule
