"""Replay buffers: docs/algorithm.md §10 tests 18-23 and 29, plus the flashbax-style buffer
contract."""

import dataclasses
import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from qrainbow_jax import replay, sum_tree

SIGNIFICANCE = 1e-3  # chi-squared tests: reject at p < 0.001 (deterministic keys, no flakes)


def _jit(buf):
    """The buffer with its functions jitted (eager op-by-op dispatch is slow to test)."""
    names = ["init", "add", "sample", "set_priorities", "can_sample"]
    if isinstance(buf, replay.PrioritisedBuffer):
        names.append("priorities")
    return dataclasses.replace(buf, **{n: jax.jit(getattr(buf, n)) for n in names})


@functools.cache  # same config, same jitted functions: compiled once per test session
def _per(*args, **kwargs):
    return _jit(replay.make_prioritised_buffer(*args, **kwargs))


@functools.cache
def _uniform(*args, **kwargs):
    return _jit(replay.make_uniform_buffer(*args, **kwargs))


def _item():
    return {
        "obs": jnp.zeros((2, 3), jnp.uint8),
        "map": jnp.zeros((2, 2), jnp.bfloat16),
        "act": jnp.zeros((2,), jnp.int32),
        "rc": jnp.zeros((), jnp.float32),
        "terminal": jnp.zeros((), bool),
    }


def _batch(start, k):
    """k items whose fields all encode their sequence number start, start+1, ..."""
    ids = start + jnp.arange(k)
    return {
        "obs": jnp.broadcast_to(ids[:, None, None], (k, 2, 3)).astype(jnp.uint8),
        "map": jnp.broadcast_to(ids[:, None, None], (k, 2, 2)).astype(jnp.bfloat16),
        "act": jnp.broadcast_to(ids[:, None], (k, 2)).astype(jnp.int32),
        "rc": ids.astype(jnp.float32),
        "terminal": ids % 2 == 0,
    }


def _filled(buf, n, raw=None):
    """A buffer holding n items (ids 0..n-1), optionally with raw priorities set."""
    state = buf.add(buf.init(_item()), _batch(0, n))
    if raw is not None:
        state = buf.set_priorities(state, jnp.arange(n), jnp.asarray(raw, jnp.float32))
    return state


def _draw_counts(buf, state, n_batches, seed=0):
    """Counts of each slot over n_batches samples (one jitted scan)."""

    def body(counts, key):
        idx = buf.sample(state, key, 1.0).indices
        return counts + jnp.bincount(idx, length=buf.capacity), None

    keys = jax.random.split(jax.random.key(seed), n_batches)
    counts, _ = jax.jit(lambda k: jax.lax.scan(body, jnp.zeros(buf.capacity, jnp.int32), k))(keys)
    return np.asarray(counts)


def _chi2_pvalue(counts, expected_p):
    support = expected_p > 0
    assert counts[~support].sum() == 0
    total = counts.sum()
    return stats.chisquare(counts[support], total * expected_p[support]).pvalue


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"capacity": 0}, "capacity=0"),
        ({"capacity": -5}, "capacity=-5"),
        ({"capacity": 10.0}, "capacity=10.0"),
        ({"sample_batch_size": 0}, "sample_batch_size=0"),
        ({"alpha": 1.5}, r"alpha=1.5.*\[0.0, 1.0\]"),
        ({"alpha": -0.1}, "alpha=-0.1"),
        ({"alpha": float("nan")}, "alpha=nan"),
        ({"eps": -1e-6}, "eps=-1e-06"),
        ({"is_norm": "global"}, "is_norm='global'"),
    ],
)
def test_prioritised_factory_validates_eagerly(kwargs, match):
    args = {"capacity": 8, "sample_batch_size": 4, **kwargs}
    with pytest.raises(ValueError, match=match):
        replay.make_prioritised_buffer(**args)


def test_uniform_factory_and_schedule_validate():
    with pytest.raises(ValueError, match="capacity=0"):
        replay.make_uniform_buffer(0, 4)
    with pytest.raises(ValueError, match="sample_batch_size=-1"):
        replay.make_uniform_buffer(4, -1)
    with pytest.raises(ValueError, match="beta0=1.2"):
        replay.linear_beta_schedule(1.2, 10)
    with pytest.raises(ValueError, match="num_steps=0"):
        replay.linear_beta_schedule(0.4, 0)


def test_add_rejects_wrong_dtype_shape_and_oversized_batch():
    # test 29: bool vs int32 must fail, as flashbax's dtype assert does
    buf = _per(4, 2)
    state = buf.init(_item())
    bad_dtype = {**_batch(0, 2), "terminal": jnp.zeros((2,), jnp.int32)}
    with pytest.raises(AssertionError):
        buf.add(state, bad_dtype)
    bad_shape = {**_batch(0, 2), "obs": jnp.zeros((2, 3, 2), jnp.uint8)}
    with pytest.raises(AssertionError):
        buf.add(state, bad_shape)
    with pytest.raises(ValueError, match="batch size 5"):
        buf.add(state, _batch(0, 5))


# --------------------------------------------------------------------------- IS weights (18)


def test_is_weights_batch_norm_max_exactly_one():
    buf = _per(64, 16, alpha=0.7)
    raw = jax.random.uniform(jax.random.key(1), (64,), minval=0.01, maxval=5.0)
    state = _filled(buf, 64, raw)
    for i, beta in enumerate([0.4, 0.7, 1.0]):
        s = buf.sample(state, jax.random.key(i), beta)
        w = np.asarray(s.weights)
        assert w.max() == 1.0
        assert np.all(w > 0) and np.all(w <= 1.0)
        # formula with N equals the N-free form (and the probabilities are leaf / total)
        leaves = np.asarray(buf.priorities(state), np.float64)
        p = leaves[np.asarray(s.indices)] / leaves.sum()
        np.testing.assert_allclose(np.asarray(s.probabilities), p, rtol=1e-5)
        w_n = (64 * p) ** -beta
        np.testing.assert_allclose(w, w_n / w_n.max(), rtol=1e-5)


def test_is_weights_one_for_beta_zero_or_uniform_priorities():
    buf = _per(32, 8, alpha=0.6)
    skewed = _filled(buf, 32, jnp.arange(1.0, 33.0))
    assert np.all(np.asarray(buf.sample(skewed, jax.random.key(0), 0.0).weights) == 1.0)
    flat = _filled(buf, 32, jnp.full((32,), 3.0))
    assert np.all(np.asarray(buf.sample(flat, jax.random.key(0), 1.0).weights) == 1.0)
    fresh = _filled(buf, 32)  # all at the initial max priority
    assert np.all(np.asarray(buf.sample(fresh, jax.random.key(0), 0.5).weights) == 1.0)


def test_is_weights_hand_computed():
    # alpha=1, eps=0: leaves = p = [1, 2, 4, 8], total 15, N = 4.
    buf = _per(4, 64, alpha=1.0, eps=0.0)
    state = _filled(buf, 4, [1.0, 2.0, 4.0, 8.0])
    s = buf.sample(state, jax.random.key(3), 0.5)
    idx = np.asarray(s.indices)
    assert set(idx.tolist()) == {0, 1, 2, 3}  # 64 draws: every item appears
    # P = p/15; w = (N P)^-0.5 / max = (p_min / p)^0.5 with p_min = 1 in this batch
    np.testing.assert_allclose(np.asarray(s.probabilities), np.array([1, 2, 4, 8])[idx] / 15.0)
    hand = {0: 1.0, 1: 1 / math.sqrt(2), 2: 0.5, 3: 1 / math.sqrt(8)}
    np.testing.assert_allclose(np.asarray(s.weights), [hand[i] for i in idx], rtol=1e-6)


def test_is_weights_buffer_norm():
    buf = _per(16, 4, alpha=1.0, eps=0.0, is_norm="buffer")
    raw = jnp.array([1.0] + [5.0 + i for i in range(15)])  # slot 0 is the min, rarely drawn
    state = _filled(buf, 16, raw)
    s = buf.sample(state, jax.random.key(0), 1.0)
    w = np.asarray(s.weights)
    assert np.all(w > 0) and np.all(w <= 1.0)
    np.testing.assert_allclose(w, 1.0 / np.asarray(raw)[np.asarray(s.indices)], rtol=1e-6)
    # with the min item in the batch the max is exactly 1
    only_min = buf.set_priorities(state, jnp.arange(1, 16), jnp.zeros(15))
    only_min = buf.set_priorities(only_min, jnp.array([0]), jnp.array([0.5]))
    assert np.max(np.asarray(buf.sample(only_min, jax.random.key(1), 1.0).weights)) == 1.0


# --------------------------------------------------------------------------- proportions (19)


@pytest.mark.parametrize("alpha", [0.0, 0.5, 1.0])
def test_sampling_frequencies_follow_p_alpha(alpha):
    """chi^2 goodness of fit at SIGNIFICANCE over 20 * 2048 draws, with a wrong exponent rejected.

    Slot 3 has priority 0 (eps=0) and slots 20..23 are unfilled: neither may ever be drawn.
    """
    buf = _per(24, 2048, alpha=alpha, eps=0.0)
    raw = np.linspace(0.2, 6.0, 20).astype(np.float32)
    raw[3] = 0.0
    state = _filled(buf, 20, raw)
    counts = _draw_counts(buf, state, 20, seed=int(alpha * 10))
    assert counts[3] == 0 and counts[20:].sum() == 0

    def expected(exponent):
        p = np.zeros(24)
        p[:20] = np.where(raw > 0, raw.astype(np.float64) ** exponent, 0.0)
        return p / p.sum()

    assert _chi2_pvalue(counts, expected(alpha)) > SIGNIFICANCE
    # the test has power: the exponent applied twice (alpha^2), or a neighbouring one, is rejected
    wrong = alpha**2 if 0.0 < alpha < 1.0 else abs(alpha - 0.25)
    assert _chi2_pvalue(counts, expected(wrong)) < SIGNIFICANCE


def test_zero_priority_items_never_drawn():
    buf = _per(64, 512, alpha=0.5, eps=0.0)
    raw = np.zeros(64, np.float32)
    raw[[0, 17, 63]] = [1e-6, 1.0, 1e6]  # extreme spread, many zeros
    state = _filled(buf, 64, raw)
    counts = _draw_counts(buf, state, 50)
    assert set(np.flatnonzero(counts).tolist()) <= {0, 17, 63}
    assert counts[63] > 0


# --------------------------------------------------------------------------- priorities (20-22)


@pytest.mark.parametrize("alpha", [0.3, 0.5, 1.0])
def test_exponent_applied_once(alpha):
    eps = 1e-6
    buf = _per(8, 2, alpha=alpha, eps=eps)
    raw = np.array([0.0, 0.5, 1.0, 2.0, 3.0, 7.0, 10.0, 100.0], np.float32)
    state = _filled(buf, 8, raw)
    leaves = np.asarray(buf.priorities(state))
    once = (raw.astype(np.float64) + eps) ** alpha
    np.testing.assert_allclose(leaves, once, rtol=2e-6)
    if alpha != 1.0:
        assert not np.allclose(leaves, (raw + eps) ** (alpha * alpha), rtol=1e-3)
    # priorities stay > 0 with eps > 0 (test 22), and abs is taken
    assert np.all(leaves > 0)
    neg = buf.set_priorities(state, jnp.arange(8), -jnp.asarray(raw))
    np.testing.assert_array_equal(np.asarray(buf.priorities(neg)), leaves)


def test_new_items_get_exact_running_max():
    buf = _per(8, 2, alpha=1.0, eps=0.0)
    state = _filled(buf, 3)
    np.testing.assert_array_equal(np.asarray(buf.priorities(state))[:3], 1.0)  # initial max 1
    state = buf.set_priorities(state, jnp.arange(3), jnp.array([0.5, 2.7, 1.3]))
    state = buf.add(state, _batch(3, 2))
    new = np.asarray(buf.priorities(state))[3:5]
    np.testing.assert_array_equal(new, np.float32(2.7))  # flashbax 0.1.3 gives floor(2.7) = 2
    # the max is a running max: lowering every priority does not lower it
    state = buf.set_priorities(state, jnp.arange(5), jnp.full((5,), 0.1))
    state = buf.add(state, _batch(5, 1))
    assert np.asarray(buf.priorities(state))[5] == np.float32(2.7)
    # non-trivial alpha: new leaves equal the largest leaf ever stored, bit for bit
    buf = _per(8, 2, alpha=0.6)
    state = _filled(buf, 3, [0.3, 7.29, 1.1])
    state = buf.add(state, _batch(3, 1))
    leaves = np.asarray(buf.priorities(state))
    assert leaves[3] == leaves[:3].max() == np.asarray(state.max_priority)


def test_duplicate_indices_last_write_wins_and_totals_consistent():
    buf = _per(8, 2, alpha=1.0, eps=0.0)
    state = _filled(buf, 8)
    idx = jnp.array([3, 5, 3, 3, 5, 0])
    raw = jnp.array([9.0, 2.0, 4.0, 6.0, 0.25, 3.0])
    out = buf.set_priorities(state, idx, raw)
    seq = state
    for i, p in zip(idx.tolist(), raw.tolist(), strict=True):  # one write at a time
        seq = buf.set_priorities(seq, jnp.array([i]), jnp.array([p]))
    np.testing.assert_array_equal(np.asarray(out.tree), np.asarray(seq.tree))
    leaves = np.asarray(buf.priorities(out))
    assert leaves[3] == 6.0 and leaves[5] == 0.25 and leaves[0] == 3.0
    assert float(sum_tree.total(out.tree)) == leaves.sum()
    assert float(out.max_priority) == 9.0  # every written value counts, as sequentially
    np.testing.assert_array_equal(np.asarray(sum_tree.rebuild(out.tree)), np.asarray(out.tree))


def test_set_priorities_ignores_unfilled_and_out_of_range_slots():
    buf = _per(8, 2, alpha=1.0, eps=0.0)
    state = _filled(buf, 3)
    out = buf.set_priorities(state, jnp.array([5, -1, 8, 1]), jnp.array([7.0, 7.0, 7.0, 2.0]))
    np.testing.assert_array_equal(np.asarray(buf.priorities(out)), [1, 2, 1, 0, 0, 0, 0, 0])
    assert float(out.max_priority) == 2.0


# --------------------------------------------------------------------------- tree (23)


def test_tree_consistent_after_many_random_updates():
    capacity = 1000  # not a power of two: 24 padding leaves
    buf = _per(capacity, 32, alpha=0.6)
    state = buf.add(buf.init({"x": jnp.zeros((), jnp.float32)}), {"x": jnp.zeros((capacity,))})

    def body(s, key):
        k1, k2 = jax.random.split(key)
        idx = jax.random.randint(k1, (32,), 0, capacity)  # duplicates included
        raw = jnp.exp(jax.random.uniform(k2, (32,), minval=-10.0, maxval=10.0))
        return buf.set_priorities(s, idx, raw), None

    keys = jax.random.split(jax.random.key(7), 3000)
    state, _ = jax.jit(lambda s, k: jax.lax.scan(body, s, k))(state, keys)
    tree = np.asarray(state.tree)
    leaves = np.asarray(buf.priorities(state), np.float64)
    assert np.all(tree[1024 + capacity :] == 0)
    np.testing.assert_allclose(tree[1], leaves.sum(), rtol=1e-5)
    # internal nodes are recomputed, never accumulated: equal to a from-scratch rebuild, bitwise
    np.testing.assert_array_equal(np.asarray(sum_tree.rebuild(state.tree)), tree)
    np.testing.assert_array_equal(tree[1:1024], tree[2:2048:2] + tree[3:2048:2])


# --------------------------------------------------------------------------- buffer contract


@pytest.mark.parametrize("make", ["prioritised", "uniform"])
def test_wraparound_size_and_can_sample(make):
    buf = _per(5, 4) if make == "prioritised" else _uniform(5, 4)
    state = buf.init(_item())
    assert not bool(buf.can_sample(state, 1)) and not bool(buf.can_sample(state, 0))
    add = buf.add
    sizes, writes, ok = [], [], []
    for step in range(4):
        state = add(state, _batch(2 * step, 2))  # ids 0..7 into 5 slots
        sizes.append(int(state.size))
        writes.append(int(state.write_index))
        ok.append(bool(buf.can_sample(state, 4)))
    assert sizes == [2, 4, 5, 5] and writes == [2, 4, 1, 3] and ok == [False, True, True, True]
    np.testing.assert_array_equal(np.asarray(state.items["rc"]), [5, 6, 7, 3, 4])
    np.testing.assert_array_equal(np.asarray(state.items["act"])[:, 1], [5, 6, 7, 3, 4])


@pytest.mark.parametrize("make", ["prioritised", "uniform"])
def test_add_with_keep_false_changes_nothing(make):
    """``add(state, items, keep)``: True is a plain add; False (also traced, under a vmap over
    runs) leaves items, counters, tree and running max as they were, also after wrapping."""
    buf = _per(5, 4) if make == "prioritised" else _uniform(5, 4)
    state = _filled(buf, 4)
    if make == "prioritised":
        state = buf.set_priorities(state, jnp.arange(4), jnp.asarray([0.5, 3.0, 1.0, 2.0]))
    batch = _batch(10, 3)  # wraps: slots 4, 0, 1
    chex.assert_trees_all_equal(buf.add(state, batch, jnp.bool_(True)), buf.add(state, batch))
    chex.assert_trees_all_equal(buf.add(state, batch, jnp.bool_(False)), state)
    both = jax.vmap(buf.add, in_axes=(None, None, 0))(state, batch, jnp.asarray([False, True]))
    chex.assert_trees_all_equal(jax.tree.map(lambda x: x[0], both), state)
    chex.assert_trees_all_equal(jax.tree.map(lambda x: x[1], both), buf.add(state, batch))
    assert int(both.size[1]) == 5 and int(both.write_index[1]) == 2


@pytest.mark.parametrize("make", ["prioritised", "uniform"])
def test_only_filled_slots_sampled_and_items_match_indices(make):
    args = (16, 256)
    buf = _per(*args) if make == "prioritised" else _uniform(*args)
    state = _filled(buf, 3)
    s = buf.sample(state, jax.random.key(0), 0.5)
    idx = np.asarray(s.indices)
    assert idx.min() >= 0 and idx.max() < 3 and len(set(idx.tolist())) == 3
    np.testing.assert_array_equal(np.asarray(s.items["rc"]), idx.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(s.items["obs"])[:, 1, 2], idx)
    np.testing.assert_array_equal(np.asarray(s.probabilities), np.float32(1 / 3))
    np.testing.assert_array_equal(np.asarray(s.weights), 1.0)


@pytest.mark.parametrize("make", ["prioritised", "uniform"])
def test_sampling_an_empty_buffer_is_harmless(make):
    # under vmap, lax.cond(can_sample, learn, skip) runs both branches: no NaN, no bad index
    buf = _per(4, 3) if make == "prioritised" else _uniform(4, 3)
    s = buf.sample(buf.init(_item()), jax.random.key(0), 0.5)
    np.testing.assert_array_equal(np.asarray(s.indices), 0)
    np.testing.assert_array_equal(np.asarray(s.weights), 0.0)
    np.testing.assert_array_equal(np.asarray(s.probabilities), 0.0)


@pytest.mark.parametrize("make", ["prioritised", "uniform"])
def test_dtypes_preserved(make):
    buf = _per(4, 3) if make == "prioritised" else _uniform(4, 3)
    state = buf.add(buf.init(_item()), _batch(0, 3))
    chex.assert_trees_all_equal_dtypes(state.items, _item())
    chex.assert_trees_all_equal_shapes(
        state.items, jax.tree.map(lambda x: jnp.zeros((4, *x.shape)), _item())
    )
    s = buf.sample(state, jax.random.key(0), 1.0)
    chex.assert_trees_all_equal_dtypes(s.items, _item())
    assert s.indices.dtype == jnp.int32 and s.weights.dtype == jnp.float32
    assert s.probabilities.dtype == jnp.float32


@pytest.mark.parametrize("make", ["prioritised", "uniform"])
def test_jit_scan_and_vmap_over_seeds(make):
    make_buffer = (
        replay.make_prioritised_buffer if make == "prioritised" else (replay.make_uniform_buffer)
    )
    buf = make_buffer(32, 8)

    def train(key):
        """A little loop: add 4, learn (sample + priorities) once can_sample."""
        state = buf.init(_item())

        def step(carry, i):
            state, key = carry
            key, k_sample, k_td = jax.random.split(key, 3)
            state = buf.add(state, _batch(4 * i, 4))
            batch = buf.sample(state, k_sample, 0.4)
            td = jax.random.uniform(k_td, (8,)) * 3.0
            learned = buf.set_priorities(state, batch.indices, td)
            state = jax.lax.cond(buf.can_sample(state, 8), lambda: learned, lambda: state)
            return (state, key), batch.indices

        (state, _), indices = jax.lax.scan(step, (state, key), jnp.arange(12))
        return state, indices

    keys = jnp.stack([jax.random.key(1), jax.random.key(2), jax.random.key(1)])
    states, indices = jax.jit(jax.vmap(train))(keys)
    assert indices.shape == (3, 12, 8)
    assert not np.array_equal(indices[0], indices[1])  # different seeds differ
    np.testing.assert_array_equal(indices[0], indices[2])  # same seed, same run
    # each vmapped seed equals its own un-vmapped run (no state shared across seeds)
    single_state, single_idx = jax.jit(train)(jax.random.key(2))
    np.testing.assert_array_equal(indices[1], single_idx)
    chex.assert_trees_all_equal(jax.tree.map(lambda x: x[1], states), single_state)
    assert np.all(np.asarray(states.size) == 32)


def test_vmapped_sample_keys():
    buf = _per(64, 16, alpha=0.6)
    one = _filled(buf, 64, jnp.linspace(0.1, 4.0, 64))
    two = jax.tree.map(lambda x: jnp.stack([x, x]), one)
    keys = jnp.stack([jax.random.key(0), jax.random.key(1)])
    s = jax.jit(jax.vmap(buf.sample, in_axes=(0, 0, None)))(two, keys, 0.5)
    assert not np.array_equal(s.indices[0], s.indices[1])
    same = jax.jit(jax.vmap(buf.sample, in_axes=(0, None, None)))(two, keys[0], 0.5)
    np.testing.assert_array_equal(same.indices[0], same.indices[1])
    np.testing.assert_array_equal(same.indices[0], buf.sample(one, keys[0], 0.5).indices)


def test_uniform_sampling_is_uniform_and_ignores_priorities():
    plain = replay.make_uniform_buffer(24, 2048)
    buf = _jit(plain)
    state = _filled(buf, 20)
    assert plain.set_priorities(state, jnp.arange(3), jnp.ones(3)) is state
    counts = _draw_counts(buf, state, 10)
    expected = np.r_[np.full(20, 1 / 20), np.zeros(4)]
    assert _chi2_pvalue(counts, expected) > SIGNIFICANCE
    skew = np.r_[np.linspace(1.0, 1.4, 20), np.zeros(4)]
    assert _chi2_pvalue(counts, skew / skew.sum()) < SIGNIFICANCE


def test_linear_beta_schedule():
    schedule = replay.linear_beta_schedule(0.4, 100)
    betas = jax.jit(jax.vmap(schedule))(jnp.array([0, 50, 100, 1000]))
    np.testing.assert_allclose(np.asarray(betas), [0.4, 0.7, 1.0, 1.0], rtol=1e-6)
    assert float(replay.linear_beta_schedule(1.0, 5)(0)) == 1.0
