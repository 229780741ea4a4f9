"""Targets and losses on plain arrays: golden numbers computed by hand (docs/algorithm.md §10
tests 8, 9, 11, 12, 16, 22, 26), each checked with and without jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qrainbow_jax import losses, targets

JIT = pytest.mark.parametrize("use_jit", [False, True], ids=["eager", "jit"])


def _f(fn, use_jit, static=()):
    return jax.jit(fn, static_argnames=static) if use_jit else fn


# ------------------------------------------------------------------ bootstrap actions (8, 9)


@JIT
def test_masked_argmax_never_picks_unavailable(use_jit):
    q = jnp.array([[5.0, 1.0, 3.0], [0.0, 9.0, 2.0]])
    avail = jnp.array([[False, True, True], [True, False, False]])
    np.testing.assert_array_equal(_f(targets.masked_argmax, use_jit)(q, avail), [2, 0])


@JIT
def test_double_q_uses_online_argmax(use_jit):
    """Test 8 (array level): online prefers 0, target prefers 1."""
    online = jnp.array([[2.0, 1.0, 0.0]])
    target = jnp.array([[0.0, 3.0, 1.0]])
    avail = jnp.ones((1, 3), bool)
    done = jnp.array([True])
    act = jnp.array([2])
    fn = _f(targets.bootstrap_actions, use_jit, static=("double_q",))
    assert int(fn(online, target, avail, done, act, double_q=True)[0]) == 0
    assert int(fn(online, target, avail, done, act, double_q=False)[0]) == 1


@JIT
def test_undone_agent_keeps_action_without_avail_mask(use_jit):
    """Test 9 (array level): agent 2 is undone with action a=0 although a is unavailable and the
    online Q prefers b=1; the others take the masked argmax. Flipping done_next[2] changes it."""
    online = jnp.array([[0.0, 1.0, 2.0], [3.0, 0.0, 1.0], [0.0, 5.0, 1.0]])
    avail = jnp.array([[True, True, False], [True, True, True], [False, True, True]])
    act = jnp.array([2, 2, 0])
    done = jnp.array([True, True, False])
    fn = _f(targets.bootstrap_actions, use_jit, static=("double_q",))
    np.testing.assert_array_equal(fn(online, online, avail, done, act, double_q=True), [1, 0, 0])
    flipped = fn(online, online, avail, jnp.array([True, True, True]), act, double_q=True)
    np.testing.assert_array_equal(flipped, [1, 0, 1])


# ------------------------------------------------------------------ discounts (11, 12)


def _reference_records(rewards, ends, gamma):
    """MacroMARL-style accumulator over a primitive trace (independent of targets.py).

    rewards[t] is the team reward of primitive step t; ends[t] is True when at least one agent's
    macro-action ends after step t (a joint boundary). Returns [(rc, dur)] per joint transition.
    """
    out, accu, k = [], 0.0, 0
    for t, r in enumerate(rewards):
        accu += gamma**k * r
        k += 1
        if ends[t] or t == len(rewards) - 1:  # the episode end is always a boundary
            out.append((accu, k))
            accu, k = 0.0, 0  # restart after EVERY joint boundary
    return out


def test_gamma_duration_matches_brute_force():
    """Test 11: r^c = Σ γ^k r_k, bootstrap γ^dur; chaining the records reproduces Σ_t γ^t r_t."""
    rng = np.random.default_rng(3)
    gamma = 0.9
    t_len = 40
    rewards = rng.normal(size=t_len).astype(np.float32)
    # three agents with macro-actions of random lengths 1..6: joint boundary = any agent ends
    ends = np.zeros(t_len, bool)
    for _ in range(3):
        t = -1
        while True:
            t += int(rng.integers(1, 7))
            if t >= t_len:
                break
            ends[t] = True
    ref = _reference_records(rewards, ends, gamma)
    assert sum(d for _, d in ref) == t_len and len(ref) > 5
    start = 0
    chained, disc = 0.0, 1.0
    for rc_ref, dur in ref:
        rc = float(
            targets.macro_reward(jnp.asarray(rewards[start : start + dur]), gamma, "duration")
        )
        np.testing.assert_allclose(rc, rc_ref, rtol=1e-5, atol=1e-6)
        g, factor = targets.one_step_return(
            jnp.float32(rc), jnp.int32(dur), jnp.bool_(False), gamma, "duration"
        )
        np.testing.assert_allclose(float(factor), gamma**dur, rtol=1e-6)
        chained += disc * float(g)
        disc *= float(factor)
        start += dur
    mc = sum(gamma**t * r for t, r in enumerate(rewards))
    np.testing.assert_allclose(chained, mc, rtol=1e-4, atol=1e-4)


def test_per_decision_equals_duration_when_dur_is_one():
    rewards = jnp.array([0.3])
    for g in (0.85, 0.5):
        a = targets.one_step_return(jnp.float32(0.3), jnp.int32(1), jnp.bool_(False), g, "duration")
        b = targets.one_step_return(
            jnp.float32(0.3), jnp.int32(1), jnp.bool_(False), g, "per_decision"
        )
        np.testing.assert_array_equal(np.array(a), np.array(b))
        assert float(targets.macro_reward(rewards, g, "duration")) == float(
            targets.macro_reward(rewards, g, "per_decision")
        )
    # with dur > 1 they differ: per_decision discounts once per decision
    _, f_dur = targets.one_step_return(
        jnp.float32(0), jnp.int32(3), jnp.bool_(False), 0.5, "duration"
    )
    _, f_dec = targets.one_step_return(
        jnp.float32(0), jnp.int32(3), jnp.bool_(False), 0.5, "per_decision"
    )
    assert float(f_dur) == 0.125 and float(f_dec) == 0.5


def test_terminal_and_truncation_flags():
    """Test 12: termination never bootstraps; truncation bootstraps iff the flag is set."""
    t, f = jnp.bool_(True), jnp.bool_(False)
    assert bool(targets.no_bootstrap(t, f, True)) and bool(targets.no_bootstrap(t, f, False))
    assert not bool(targets.no_bootstrap(f, t, True))
    assert bool(targets.no_bootstrap(f, t, False))
    assert not bool(targets.no_bootstrap(f, f, False))
    _, factor = targets.one_step_return(jnp.float32(2.0), jnp.int32(4), t, 0.9, "duration")
    assert float(factor) == 0.0


# ------------------------------------------------------------------ n-step (16)


@JIT
def test_nstep_golden(use_jit):
    """γ = 0.5, rc = [1, 2, 4], dur = [1, 2, 1]; numbers worked out by hand."""
    fn = _f(targets.nstep_return, use_jit, static=("discount_mode",))
    rc = jnp.array([1.0, 2.0, 4.0])
    dur = jnp.array([1, 2, 1], jnp.int32)
    no = jnp.zeros(3, bool)
    ones = jnp.ones(3, jnp.float32)
    # G = 1 + 0.5·2 + 0.5^(1+2)·4 = 2.5 ; bootstrap 0.5^(1+2+1) = 0.0625 from record 2
    g, f, last = fn(rc, dur, no, ones, 0.5, discount_mode="duration")
    np.testing.assert_allclose([float(g), float(f)], [2.5, 0.0625])
    assert int(last) == 2
    # terminal in record 1: G = 1 + 0.5·2 = 2, no bootstrap, last = 1 (record 2 is ignored)
    g, f, last = fn(rc, dur, jnp.array([False, True, False]), ones, 0.5, discount_mode="duration")
    np.testing.assert_allclose([float(g), float(f)], [2.0, 0.0])
    assert int(last) == 1
    # record 2 belongs to another episode / padding: G = 2, bootstrap 0.5^3 from record 1
    g, f, last = fn(rc, dur, no, jnp.array([1.0, 1.0, 0.0]), 0.5, discount_mode="duration")
    np.testing.assert_allclose([float(g), float(f)], [2.0, 0.125])
    assert int(last) == 1
    # per_decision: G = 1 + 0.5·2 + 0.25·4 = 3, bootstrap 0.5^3
    g, f, last = fn(rc, dur, no, ones, 0.5, discount_mode="per_decision")
    np.testing.assert_allclose([float(g), float(f)], [3.0, 0.125])
    # terminal in record 0: only rc_0
    g, f, last = fn(rc, dur, jnp.array([True, False, False]), ones, 0.5, discount_mode="duration")
    np.testing.assert_allclose([float(g), float(f)], [1.0, 0.0])
    assert int(last) == 0


def test_nstep_with_n1_is_one_step():
    for term in (False, True):
        for d in (1, 3):
            g1, f1 = targets.one_step_return(
                jnp.float32(1.7), jnp.int32(d), jnp.bool_(term), 0.9, "duration"
            )
            gn, fn, last = targets.nstep_return(
                jnp.array([1.7]),
                jnp.array([d], jnp.int32),
                jnp.array([term]),
                jnp.ones(1),
                0.9,
                "duration",
            )
            assert float(g1) == float(gn) and float(f1) == float(fn) and int(last) == 0


def test_macro_window_ends_once_every_agent_has_redecided():
    """Agent 0 finishes in record 1, agent 1 in record 0: records 0 and 1 are used, 2 and 3
    not; a window in which some agent never finishes keeps every valid record."""
    t, f = True, False
    done = jnp.array([[f, t], [t, f], [f, t], [t, t]])
    ones = jnp.ones(4, jnp.float32)
    np.testing.assert_array_equal(np.asarray(targets.macro_window(done, ones)), [1, 1, 0, 0])
    never = jnp.array([[f, t], [f, f], [f, t], [f, f]])
    np.testing.assert_array_equal(np.asarray(targets.macro_window(never, ones)), [1, 1, 1, 1])
    padded = jnp.array([1.0, 0.0, 0.0, 0.0])  # record 1 is another episode's
    np.testing.assert_array_equal(np.asarray(targets.macro_window(done, padded)), [1, 0, 0, 0])
    both = jnp.array([[t, t], [f, f], [f, f], [f, f]])  # everyone finishes in record 0: 1-step
    np.testing.assert_array_equal(np.asarray(targets.macro_window(both, ones)), [1, 0, 0, 0])


# ------------------------------------------------------------------ losses (22, 26)


@JIT
def test_td_losses_golden(use_jit):
    fn = _f(losses.td_loss, use_jit, static=("kind",))
    assert float(fn(jnp.float32(2.0), kind="mse")) == 4.0
    assert float(fn(jnp.float32(-2.0), kind="huber")) == 1.5  # |x| − 0.5
    assert float(fn(jnp.float32(0.5), kind="huber")) == 0.125  # 0.5 x²


@JIT
def test_quantile_huber_golden(use_jit):
    """N = 2, τ̂ = (0.25, 0.75), pred = (0, 1), target = (0.5, 3).

    u = target_j − pred_i: i=0: (0.5, 3) → 0.25·0.125 + 0.25·2.5 ; i=1: (−0.5, 2) →
    |0.75 − 1|·0.125 + 0.75·1.5; sum 1.8125 over 4 pairs = 0.453125.
    """
    fn = _f(losses.quantile_huber_loss, use_jit)
    np.testing.assert_allclose(
        float(fn(jnp.array([0.0, 1.0]), jnp.array([0.5, 3.0]))), 0.453125, rtol=1e-6
    )
    np.testing.assert_allclose(np.array(losses.quantile_fractions(4)), [0.125, 0.375, 0.625, 0.875])


def test_quantile_loss_zero_when_equal_and_positive_otherwise():
    # prediction and target coincide (the same point mass): zero loss
    p = jnp.full((5,), 2.0)
    assert float(losses.quantile_huber_loss(p, p)) == 0.0
    assert float(losses.quantile_huber_loss(p, p + 0.1)) > 0.0


def test_quantile_loss_minimised_by_true_quantiles():
    """Gradient descent on pred against samples converges to the sample quantiles (κ → small)."""
    samples = jnp.arange(1.0, 101.0)  # uniform 1..100
    pred = jnp.zeros(4)
    grad = jax.jit(jax.grad(lambda p: losses.quantile_huber_loss(p, samples, kappa=0.01)))
    for _ in range(3000):
        pred = pred - 50.0 * grad(pred)
    np.testing.assert_allclose(np.array(pred), [13.0, 38.0, 63.0, 88.0], atol=1.0)


def test_weighted_mean_and_priorities():
    per = jnp.array([1.0, 2.0, 3.0])
    w = jnp.array([1.0, 0.5, 1.0])
    m = jnp.array([1.0, 1.0, 0.0])
    assert float(losses.weighted_mean(per, w, m)) == 1.0  # (1 + 1) / 2, the padded 3 ignored
    p = losses.priorities(jnp.array([0.5, 0.0, 7.0]), m, 1e-6)
    np.testing.assert_allclose(np.array(p), [0.5 + 1e-6, 1e-6, 1e-6])
    assert bool(jnp.all(p > 0))
