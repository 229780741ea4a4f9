"""Packed episodes: the placement, and the loss, gradient and priorities of the padded batch."""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qrainbow_jax import episode_loss, episodes, packing, sequence
from qrainbow_jax.config import preset
from qrainbow_jax.learner import HyperParams
from qrainbow_jax.smax import SmaxEnv

pytestmark = pytest.mark.compile_heavy

T, N, A, O, S, U = 6, 2, 4, 3, 5, 3
# per episode: transitions, and whether the last one is a true termination (else truncated)
ENDS = (2, 6, 1, 4, 3)
TERMINAL = (True, False, True, False, True)
B = len(ENDS)


def _trainer(algo: str, **over) -> sequence.Trainer:
    env = SmaxEnv("fake", None, N, 2, A, O, S, T, unit_dim=U)
    cfg = preset(algo, task="smac", replay__batch_size=B, **over)
    return sequence.build_trainer(cfg, env, sequence.LoopSettings(n_envs=1, capacity=B))


def _episodes(key) -> episodes.Episode:
    ks = jax.random.split(key, 6)
    t = jnp.arange(T)
    ends = jnp.asarray(ENDS)[:, None]
    filled = t[None] < ends
    term = (t[None] == ends - 1) & jnp.asarray(TERMINAL)[:, None]
    return episodes.Episode(
        obs=jax.random.normal(ks[0], (B, T + 1, N, O)),
        state=jax.random.normal(ks[1], (B, T + 1, S)),
        features=jax.random.normal(ks[2], (B, T + 1, N, U)),
        avail=jax.random.bernoulli(ks[3], 0.7, (B, T + 1, N, A)).at[..., 0].set(True),
        # padding carries arbitrary actions: the packed rows must not read them
        actions=jax.random.randint(ks[4], (B, T, N), 0, A),
        reward=jax.random.normal(ks[5], (B, T)),
        terminated=term,
        filled=filled,
        reset=jnp.broadcast_to(jnp.arange(T + 1) == 0, (B, T + 1)),
        won=jnp.zeros((B,), bool),
    )


def test_first_fit_decreasing_placement():
    # needs (length + 1) 3, 7, 2, 5, 4 in rows of 7: 7 -> row 0; 5 -> row 1; 4 -> row 2;
    # 3 -> row 2 (4 + 3 = 7); 2 -> row 1 (5 + 2 = 7)
    p = packing.plan(jnp.asarray(ENDS), T + 1)
    assert int(p.rows_used) == 3
    ep = np.asarray(p.src_episode).reshape(B, T + 1)
    st = np.asarray(p.src_step).reshape(B, T + 1)
    np.testing.assert_array_equal(ep[0], [1] * 7)
    np.testing.assert_array_equal(ep[1], [3] * 5 + [2] * 2)
    np.testing.assert_array_equal(ep[2], [4] * 4 + [0] * 3)
    assert (ep[3:] == -1).all()
    np.testing.assert_array_equal(st[2], [0, 1, 2, 3, 0, 1, 2])


def test_packed_rows_separate_episodes():
    ep = _episodes(jax.random.key(0))
    mask = episode_loss.episode_masks(ep.filled, ep.terminated)
    p = packing.plan(jnp.sum(ep.filled, -1), T + 1)
    packed, slot = packing.pack(ep, mask, p, 3)
    # row 1 holds episode 3 (4 transitions) in slots 0-4, then episode 2 (1) in slots 5-6
    np.testing.assert_array_equal(packed.reset[1], [1, 0, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(packed.filled[1], [1, 1, 1, 1, 0, 1])
    np.testing.assert_array_equal(slot[1], [3, 3, 3, 3, -1, 2])
    np.testing.assert_array_equal(packed.actions[1, 4], [-1, -1])  # the separating slot
    np.testing.assert_array_equal(packed.obs[1, 5], ep.obs[2, 0])
    np.testing.assert_array_equal(packed.obs[1, 6], ep.obs[2, 1])  # its last observation
    np.testing.assert_array_equal(packed.terminated[1], [0, 0, 0, 0, 0, 1])
    # packed masks equal the padded ones, transition for transition
    packed_mask = episode_loss.episode_masks(packed.filled, packed.terminated, packed.reset[:, :-1])
    assert float(jnp.sum(packed_mask)) == float(jnp.sum(mask)) == sum(ENDS)


def test_reset_restarts_the_termination_product():
    filled = jnp.array([1, 1, 0, 1, 1, 1], bool)
    term = jnp.array([0, 1, 0, 0, 1, 0], bool)
    reset = jnp.array([1, 0, 0, 1, 0, 0], bool)
    masks = episode_loss.episode_masks
    np.testing.assert_array_equal(masks(filled, term), [1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(masks(filled, term, reset), [1, 1, 0, 1, 1, 0])


@pytest.mark.parametrize(
    "algo, over",
    [("qrainbow", {}), ("qrainbow", {"multistep": "none"}), ("qmix", {}), ("vdn", {})],
)
def test_packed_loss_gradient_and_priorities_equal_padded(algo, over):
    tr = _trainer(algo, **over)
    params = sequence.init_params(tr, jax.random.key(1))
    target = jax.tree.map(lambda x: 0.9 * x, params)
    ep = _episodes(jax.random.key(2))
    w = jnp.linspace(0.2, 1.0, B)
    hp = HyperParams.from_config(tr.cfg)
    f = jax.value_and_grad(episode_loss.sequence_loss, has_aux=True)
    (loss, aux), grads = f(params, target, ep, w, hp, tr)
    mask = episode_loss.episode_masks(ep.filled, ep.terminated)
    p = packing.plan(jnp.sum(ep.filled, -1), T + 1)
    for rows in (3, B):
        packed, slot = packing.pack(ep, mask, p, rows)
        (loss_p, aux_p), grads_p = f(params, target, packed, w, hp, tr, slot)
        np.testing.assert_allclose(loss_p, loss, rtol=1e-5)
        np.testing.assert_allclose(aux_p["priorities"], aux["priorities"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(aux_p["td_abs_mean"], aux["td_abs_mean"], rtol=1e-5)
        jax.tree.map(partial(np.testing.assert_allclose, rtol=1e-4, atol=1e-6), grads_p, grads)


@pytest.mark.slow  # ~30 s cold; buckets are a speed option (the quick profile uses one)
def test_row_buckets_change_nothing():
    """A learning step on the fewest packed rows equals the one on all B rows."""
    one = _trainer("qrainbow")
    two = dataclasses.replace(one, settings=dataclasses.replace(one.settings, row_buckets=5))
    assert sequence.row_counts(one) == (B,) and sequence.row_counts(two) == (1, 2, 3, 4, 5)
    ep = _episodes(jax.random.key(8))

    def step(tr):
        r = sequence.init_runner(tr, jax.random.key(0))
        r = r.replace(buffer=tr.buffer.add(r.buffer, ep))
        return sequence.learn_step(tr, r, jax.random.key(1), HyperParams.from_config(tr.cfg))

    a, b = jax.jit(partial(step, one))(), jax.jit(partial(step, two))()
    # float rounding only (the first Adam step turns a 1e-7 relative gradient difference into
    # ~1e-5 on a parameter)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6), a, b)
