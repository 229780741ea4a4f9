"""SMAX adapter and the sequence loss (docs/algorithm.md §10 tests 13, 14, 22, 28)."""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qrainbow_jax import episode_loss, episodes, sequence, unroll
from qrainbow_jax.config import preset
from qrainbow_jax.gru import gru_recurrence
from qrainbow_jax.smax import SmaxEnv, make_env

pytestmark = pytest.mark.compile_heavy

# ------------------------------------------------------------------------------ the adapter


@pytest.fixture(scope="module")
def env3m() -> SmaxEnv:
    return make_env("3m")


class _Out(NamedTuple):
    """One step's outcome (the adapter's step_env tuple, without the observation and state)."""

    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    won: jax.Array
    done: jax.Array


def _step(env: SmaxEnv, key, state, actions):
    """``env.step_env`` (no auto-reset: a rollout runs on past the end, as the tests read it)."""
    ob, state, _, term, trunc, info = env.step_env(key, state, actions)
    return ob, state, _Out(info["team_reward"], term, trunc, info["won"], term | trunc)


def _random_rollout(env: SmaxEnv, key, kill_enemies, n_steps: int):
    """Reset, optionally zero the enemies' health, then ``n_steps`` random available actions."""
    k_reset, k_steps = jax.random.split(key)
    ob0, state = env.reset(k_reset)
    inner = state.state
    health = jnp.where(
        kill_enemies & (jnp.arange(inner.unit_health.shape[0]) >= env.n_agents),
        0.0,
        inner.unit_health,
    )
    state = state.replace(state=inner.replace(unit_health=health))

    def step(carry, k):
        st, ob = carry
        k_a, k_e = jax.random.split(k)
        logits = jnp.where(ob.action_mask, 0.0, -jnp.inf)
        a = jax.random.categorical(k_a, logits).astype(jnp.int32)
        ob2, st, out = _step(env, k_e, st, a)
        return (st, ob2), (ob2, out)

    _, (obs, outs) = jax.lax.scan(step, (state, ob0), jax.random.split(k_steps, n_steps))
    return ob0, obs, outs


@pytest.fixture(scope="module")
def rollouts(env3m):
    f = jax.jit(jax.vmap(partial(_random_rollout, env3m, n_steps=env3m.episode_limit)))
    keys = jax.random.split(jax.random.key(7), 4)
    kill = jnp.array([False, False, False, True])
    return jax.device_get(f(keys, kill))


def test_adapter_shapes(env3m, rollouts):
    ob0, obs, outs = rollouts
    n, a = env3m.n_agents, env3m.n_actions
    assert (n, a, env3m.n_enemies) == (3, 8, 3)
    assert ob0.obs.shape == (4, n, env3m.obs_dim) and ob0.obs.dtype == np.float32
    assert ob0.state.shape == (4, env3m.state_dim)
    assert ob0.action_mask.shape == (4, n, a) and ob0.action_mask.dtype == np.bool_
    assert ob0.features.shape == (4, n, env3m.unit_dim)
    np.testing.assert_array_equal(ob0.features.reshape(4, -1), ob0.state[:, : n * env3m.unit_dim])
    assert obs.obs.shape == (4, env3m.episode_limit, n, env3m.obs_dim)
    assert np.all(np.isfinite(obs.obs)) and np.all(np.isfinite(obs.state))
    n_units = n + env3m.n_enemies
    units = obs.state[..., : n_units * env3m.unit_dim].reshape(4, -1, n_units, env3m.unit_dim)
    assert np.all((units[..., 1:3] >= 0.0) & (units[..., 1:3] <= 1.0))  # positions / map size
    assert ob0.alive.all()


def test_dead_agents_and_unavailable_actions(rollouts, env3m):
    _, obs, _ = rollouts
    dead = ~obs.alive  # [E, T, N]
    assert dead.any(), "random allies never died: the dead-agent checks did not run"
    only_stop = np.zeros(env3m.n_actions, bool)
    only_stop[4] = True
    np.testing.assert_array_equal(
        obs.action_mask[dead], np.broadcast_to(only_stop, obs.action_mask[dead].shape)
    )
    assert np.all(obs.features[dead] == 0.0)  # a dead unit's world-state rows are zero
    live = obs.alive
    assert np.all(obs.action_mask[live][:, :5].sum(-1) >= 1)
    # attack action 5 + j exactly where enemy j is alive and within the agent's attack range,
    # recomputed from the world state (health fraction, position / map size per unit row)
    n, m, u = env3m.n_agents, env3m.n_enemies, env3m.unit_dim
    units = obs.state[..., : (n + m) * u].reshape(*obs.state.shape[:2], n + m, u)
    size = np.array([env3m.env.map_width, env3m.env.map_height])
    pos, alive = units[..., 1:3] * size, units[..., 0] > 0
    dist = np.linalg.norm(pos[..., :n, None, :] - pos[..., None, n:, :], axis=-1)  # [E,T,N,M]
    attack_range = float(env3m.env.unit_type_attack_ranges[0])  # 3m: marines only
    expected = (dist < attack_range) & alive[..., None, n:] & alive[..., :n, None]
    clear = np.abs(dist - attack_range) > 1e-3  # leave out pairs on the boundary (rounding)
    np.testing.assert_array_equal(obs.action_mask[..., 5:][clear], expected[clear])
    assert expected[clear].any() and not expected[clear].all()  # both cases occur


def test_win_flag_and_termination(rollouts, env3m):
    _, obs, outs = rollouts
    # episodes 0-2: random play; every episode ends by a wipe-out or by truncation at T
    done_any = outs.done.any(axis=1)
    assert done_any.all()
    first = outs.done.argmax(axis=1)
    for e in range(4):
        t = first[e]
        assert outs.terminated[e, t] != outs.truncated[e, t]
        if outs.truncated[e, t]:
            assert t == env3m.episode_limit - 1
        if outs.won[e, t]:
            assert outs.terminated[e, t] and obs.alive[e, t].any()
    # episode 3: the enemies were wiped out before the first step -> a win at t = 0
    assert outs.won[3, 0] and outs.terminated[3, 0] and not outs.truncated[3, 0]
    assert outs.reward[3, 0] >= 1.0  # SMAX's won_battle bonus
    assert not outs.won[:3, : first.min()].any()


def test_make_env_rejects_unknown_map():
    with pytest.raises(ValueError, match="2s_vs_1sc.*allowed"):
        make_env("2s_vs_1sc")


# ------------------------------------------------------------------------------ the sequence loss

T, N, A, O, S = 6, 2, 4, 3, 5


def _fake_trainer(algo="qrainbow", **over):
    env = SmaxEnv("fake", None, N, 2, A, O, S, T, unit_dim=3)
    cfg = preset(algo, task="smac", replay__batch_size=2, **over)
    return sequence.build_trainer(cfg, env, sequence.LoopSettings(n_envs=2, capacity=4))


def _episodes(key, b=2, end=4, terminal=True) -> episodes.Episode:
    ks = jax.random.split(key, 6)
    avail = jax.random.bernoulli(ks[0], 0.7, (b, T + 1, N, A)).at[..., 0].set(True)
    filled = jnp.arange(T) < end
    term = (jnp.arange(T) == end - 1) & terminal
    return episodes.Episode(
        obs=jax.random.normal(ks[1], (b, T + 1, N, O)),
        state=jax.random.normal(ks[2], (b, T + 1, S)),
        features=jax.random.normal(ks[3], (b, T + 1, N, 3)),
        avail=avail,
        actions=jax.random.randint(ks[4], (b, T, N), 0, A),
        reward=jax.random.normal(ks[5], (b, T)),
        terminated=jnp.broadcast_to(term, (b, T)),
        filled=jnp.broadcast_to(filled, (b, T)),
        reset=jnp.broadcast_to(jnp.arange(T + 1) == 0, (b, T + 1)),
        won=jnp.zeros((b,), bool),
    )


def _loss_and_grads(tr, params, batch):
    from qrainbow_jax.learner import HyperParams

    hp = HyperParams.from_config(tr.cfg)
    w = jnp.array([1.0, 0.5])
    f = jax.value_and_grad(episode_loss.sequence_loss, has_aux=True)
    (loss, aux), g = f(params, jax.tree.map(lambda x: 0.9 * x, params), batch, w, hp, tr)
    return loss, aux["priorities"], g


@pytest.fixture(scope="module")
def fake():
    tr = _fake_trainer()
    return tr, sequence.init_params(tr, jax.random.key(0))


def test_episode_masks():
    filled = jnp.array([1, 1, 1, 1, 1, 0], bool)
    term = jnp.array([0, 0, 1, 0, 0, 0], bool)
    np.testing.assert_array_equal(episode_loss.episode_masks(filled, term), [1, 1, 1, 0, 0, 0])


def test_lambda_returns_match_hand_computed_values():
    """γ = 0.9, λ = 0.6; q_next[t] is Q⁻ of the observation after transition t.
    Terminal at t = 2 (rows 3-4 padding): G2 = 2 (no bootstrap),
    G1 = 0 + 0.9 (0.4·4 + 0.6·2) = 2.52, G0 = 1 + 0.9 (0.4·3 + 0.6·2.52) = 3.4408.
    Truncated after t = 2 (no terminal), q_next = 2, 3, 4: H2 = 1 + 0.9·4 = 4.6,
    H1 = 1 + 0.9 (0.4·3 + 0.6·4.6) = 4.564, H0 = 1 + 0.9 (0.4·2 + 0.6·4.564) = 4.18456."""
    from qrainbow_jax.targets import lambda_returns

    g = lambda_returns(
        jnp.array([1.0, 0.0, 2.0, 0.5, 0.0]),
        jnp.array([0, 0, 1, 0, 0], bool),
        jnp.array([1, 1, 1, 0, 0], bool),
        jnp.array([3.0, 4.0, 5.0, 6.0, 7.0]),
        0.9,
        0.6,
    )
    np.testing.assert_allclose(g[:3], [3.4408, 2.52, 2.0], rtol=1e-6)
    h = lambda_returns(
        jnp.ones(3), jnp.zeros(3, bool), jnp.ones(3, bool), jnp.array([2.0, 3.0, 4.0]), 0.9, 0.6
    )
    np.testing.assert_allclose(h, [4.18456, 4.564, 4.6], rtol=1e-6)
    # λ = 0 is the one-step target, λ = 1 the discounted return bootstrapped at the end
    q, r = jnp.array([2.0, 3.0, 4.0]), jnp.array([1.0, -1.0, 0.5])
    ones, no = jnp.ones(3, bool), jnp.zeros(3, bool)
    np.testing.assert_allclose(lambda_returns(r, no, ones, q, 0.9, 0.0), r + 0.9 * q, rtol=1e-6)
    full = 1.0 + 0.9 * (-1.0 + 0.9 * (0.5 + 0.9 * 4.0))
    assert float(lambda_returns(r, no, ones, q, 0.9, 1.0)[0]) == pytest.approx(full)


def test_td_lambda_zero_is_the_one_step_loss_and_other_lambdas_differ(fake):
    """Every mixer: multistep='td_lambda' with λ = 0 gives the one-step loss; λ = 0.6 another."""
    for algo in ("qrainbow", "qmix", "vdn"):
        tr = _fake_trainer(algo, multistep="none")
        params = sequence.init_params(tr, jax.random.key(0))
        ep = _episodes(jax.random.key(9), end=T, terminal=False)
        one = _loss_and_grads(tr, params, ep)[0]
        lam0 = _loss_and_grads(
            _fake_trainer(algo, multistep="td_lambda", td_lambda=0.0), params, ep
        )
        lam6 = _loss_and_grads(_fake_trainer(algo, multistep="td_lambda"), params, ep)
        np.testing.assert_allclose(lam0[0], one, rtol=1e-6)
        assert not np.isclose(lam6[0], one)


def test_the_robot_trainer_refuses_td_lambda():
    from qrainbow_jax.train import TrainConfig

    with pytest.raises(ValueError, match="td_lambda.*episode learner.*'none', 'nstep' or 'macro'"):
        TrainConfig(learner=preset("qrainbow", multistep="td_lambda"))


def test_padding_changes_nothing(fake):
    """Test 13 (docs/algorithm.md §10): padded steps change neither loss, nor gradients, nor
    priorities."""
    tr, params = fake
    ep = _episodes(jax.random.key(1), end=4, terminal=True)
    junk = _episodes(jax.random.key(2), end=4, terminal=True)
    pad_o = (jnp.arange(T + 1) >= 4)[None, :, None, None]  # obs 4 is the (terminal) next obs
    pad_t = (jnp.arange(T) >= 4)[None, :, None]
    changed = ep.replace(
        obs=jnp.where(pad_o, 1e3 * junk.obs, ep.obs),
        features=jnp.where(pad_o, junk.features, ep.features),
        state=jnp.where(pad_o[..., 0], junk.state, ep.state),
        avail=jnp.where(pad_o, junk.avail, ep.avail),
        actions=jnp.where(pad_t, junk.actions, ep.actions),
        reward=jnp.where(pad_t[..., 0], 1e3, ep.reward),
    )
    a, b = _loss_and_grads(tr, params, ep), _loss_and_grads(tr, params, changed)
    np.testing.assert_allclose(a[0], b[0], rtol=1e-6)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-6)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7), a[2], b[2])


def test_done_alignment_terminal_flag(fake):
    """Test 14 (docs/algorithm.md §10): bootstrapping stops on the post-step flag; shifting it
    changes the loss."""
    tr, params = fake
    ep = _episodes(jax.random.key(3), end=T, terminal=False)  # truncated: bootstraps at T
    base = _loss_and_grads(tr, params, ep)[0]
    moved_obs = ep.replace(obs=ep.obs.at[:, T].add(1.0))
    assert not np.isclose(_loss_and_grads(tr, params, moved_obs)[0], base)  # T bootstraps
    term = ep.replace(terminated=ep.terminated.at[:, T - 1].set(True))
    l_term = _loss_and_grads(tr, params, term)[0]
    l_term_moved = _loss_and_grads(tr, params, term.replace(obs=term.obs.at[:, T].add(1.0)))[0]
    np.testing.assert_allclose(l_term, l_term_moved, rtol=1e-6)  # terminal: obs T unused
    shifted = ep.replace(terminated=ep.terminated.at[:, T - 2].set(True))
    assert not np.isclose(_loss_and_grads(tr, params, shifted)[0], l_term)


def test_done_alignment_rnn_reset():
    """The GRU resets on the pre-step flag: Q from t = 3 equals a fresh unroll from t = 3."""
    ep = _episodes(jax.random.key(4), end=T, terminal=False)
    reset3 = ep.replace(reset=ep.reset.at[:, 3].set(True))
    tail = jax.tree.map(lambda x: x[:, 3:] if x.ndim > 1 else x, ep)
    tail = tail.replace(reset=tail.reset.at[:, 0].set(True))
    # the last-action input at t = 3 is a_2 in the full sequence but "none" in the tail:
    # compare the recurrent part through Q with the last-action input switched off
    tr2 = _fake_trainer(network__obs_last_action=False)
    p2 = sequence.init_params(tr2, jax.random.key(5))
    q = unroll.unroll_q(tr2, p2["agents"], reset3)
    q_tail = unroll.unroll_q(tr2, p2["agents"], tail)
    np.testing.assert_allclose(q[3:], q_tail, rtol=1e-5, atol=1e-6)
    q_noreset = unroll.unroll_q(tr2, p2["agents"], ep)
    assert not np.allclose(q_noreset[3:], q_tail)


def test_unroll_q_matches_stepping_the_agent(fake):
    """The hoisted GRU unroll of the learner equals stepping ``GRUAgent`` (the acting path)."""
    tr, params = fake
    ep = _episodes(jax.random.key(6), end=T, terminal=False)
    ep = ep.replace(reset=ep.reset.at[:, 3].set(True))
    q = unroll.unroll_q(tr, params["agents"], ep)
    last = jnp.concatenate([jnp.full_like(ep.actions[:, :1], -1), ep.actions], axis=1)
    h = jnp.zeros((2, N, tr.cfg.network.hidden_dim))
    for t in range(T + 1):
        h, q_t = unroll.agent_step(
            tr, params["agents"], h, ep.obs[:, t], last[:, t], ep.reset[:, t]
        )
        np.testing.assert_allclose(q[t], q_t, rtol=1e-5, atol=1e-5)


def _stepped_unroll(tr, agent_params, batch):
    """Reference for ``unroll_q``: ``agent_step`` (the acting path, flax modules) over time."""
    last = jnp.concatenate([jnp.full_like(batch.actions[:, :1], -1), batch.actions], axis=1)

    def step(h, t):
        return unroll.agent_step(
            tr, agent_params, h, batch.obs[:, t], last[:, t], batch.reset[:, t]
        )

    h0 = jnp.zeros((batch.obs.shape[0], N, tr.cfg.network.hidden_dim))
    return jax.lax.scan(step, h0, jnp.arange(batch.obs.shape[1]))[1]


@pytest.mark.parametrize("algo", ["qrainbow", "qmix"])
def test_sequence_gradients_match_autodiff_of_stepping_the_agent(algo, monkeypatch):
    """The learner's fast unroll (split fc1, hand-written GRU VJP) gives autodiff's gradients.

    Reference: the same loss with ``unroll_q`` replaced by stepping ``GRUAgent`` under
    ``lax.scan`` and differentiated by JAX; resets inside the episodes and padding included.
    """
    tr = _fake_trainer(algo)
    params = sequence.init_params(tr, jax.random.key(11))
    ep = _episodes(jax.random.key(12), end=5, terminal=False)
    ep = ep.replace(reset=ep.reset.at[0, 3].set(True))
    fast = jax.jit(partial(_loss_and_grads, tr))(params, ep)
    monkeypatch.setattr(episode_loss, "unroll_q", _stepped_unroll)
    ref = jax.jit(partial(_loss_and_grads, tr))(params, ep)
    np.testing.assert_allclose(fast[0], ref[0], rtol=1e-5)
    np.testing.assert_allclose(fast[1], ref[1], rtol=1e-5, atol=1e-6)
    jax.tree.map(
        lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6), fast[2], ref[2]
    )
    assert float(jnp.abs(fast[2]["agents"]["params"]["gru"]["hn"]["bias"]).max()) > 0


def test_gru_recurrence_vjp_matches_autodiff():
    """``gru_recurrence``'s written-out VJP equals JAX's autodiff of the plain recurrence."""
    m, h = 5, 4
    ks = jax.random.split(jax.random.key(13), 6)
    w_h = 0.5 * jax.random.normal(ks[0], (h, 3 * h))
    b_i, b_hn = jax.random.normal(ks[1], (3 * h,)), jax.random.normal(ks[2], (h,))
    xi = jax.random.normal(ks[3], (7, m, 3 * h))
    resets = jax.random.bernoulli(ks[4], 0.2, (7, m)).at[0].set(True)
    target = jax.random.normal(ks[5], (7, m, h))

    def plain(w_h, b_i, b_hn, xi):
        def step(hid, inp):
            x, r = inp
            hid = jnp.where(r[:, None], 0.0, hid)
            hh = hid @ w_h
            x = x + b_i
            rg = jax.nn.sigmoid(x[:, :h] + hh[:, :h])
            zg = jax.nn.sigmoid(x[:, h : 2 * h] + hh[:, h : 2 * h])
            ng = jnp.tanh(x[:, 2 * h :] + rg * (hh[:, 2 * h :] + b_hn))
            hid = (1.0 - zg) * ng + zg * hid
            return hid, hid

        return jax.lax.scan(step, jnp.zeros((m, h)), (xi, resets))[1]

    def loss(f, *args):
        return jnp.sum((f(*args) - target) ** 2)

    fast = partial(gru_recurrence, resets=resets)
    args = (w_h, b_i, b_hn, xi)
    np.testing.assert_allclose(fast(*args), plain(*args), rtol=1e-6, atol=1e-6)
    g_fast = jax.grad(partial(loss, fast), argnums=(0, 1, 2, 3))(*args)
    g_ref = jax.grad(partial(loss, plain), argnums=(0, 1, 2, 3))(*args)
    for a, b in zip(g_fast, g_ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_episode_priority_formula():
    delta = jnp.array([[1.0, -2.0, 3.0, 9.0]])
    mask = jnp.array([[1.0, 1.0, 1.0, 0.0]])
    np.testing.assert_allclose(episode_loss.episode_priorities(delta, mask), [6.0 / np.sqrt(3.0)])


def test_learn_step_vmap_over_seeds_matches_single():
    """Test 28 of docs/algorithm.md §10 (learner half): seed k in vmap(learn_step) equals
    learn_step alone."""
    tr = _fake_trainer()
    keys = jax.random.split(jax.random.key(9), 2)

    def one(key):
        r = sequence.init_runner(tr, key)
        r = r.replace(buffer=tr.buffer.add(r.buffer, _episodes(key, b=2)))
        return sequence.learn_step(tr, r, key, _hp(tr))[0]

    both = jax.jit(jax.vmap(one))(keys)
    solo = jax.jit(one)(keys[1])
    # float rounding only: the vmapped matmuls sum in another order
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x[1], y, rtol=1e-4, atol=1e-5), both, solo)
    assert not np.allclose(jax.tree.leaves(both)[0][0], jax.tree.leaves(both)[0][1])


def _hp(tr):
    from qrainbow_jax.learner import HyperParams

    return HyperParams.from_config(tr.cfg)


def test_trainer_rejects_unsupported_config(env3m):
    cfg = preset("iql", task="smac")
    with pytest.raises(ValueError, match="mixer.kind='none'"):
        sequence.build_trainer(cfg, env3m, sequence.LoopSettings())


def _member_chunks(learner, steps: int, fields: dict, keys, n: int, **hp_overrides):
    """``n`` iterations of the CLI's SMAX trainer (``smax_backend``) for each key, vmapped as
    the program does. -> (runners, metrics [members, n])."""
    from experiments import smax_backend as sb
    from experiments.program import MEMBER_AXIS
    from qrainbow_jax.learner import HyperParams

    env, _ = sb.make_env("smax:3m", {})
    train = sb.make_train(learner, {"total_decisions": steps, **fields})
    tr = sb.build_trainer(env, None, learner, train)
    hp = HyperParams.from_config(learner, **hp_overrides)

    def one(key):
        return tr.run_chunk(tr.init(key, hp), n)

    return jax.jit(jax.vmap(one, axis_name=MEMBER_AXIS))(keys)


def test_smax_metrics_tell_divergence_from_not_learning_yet():
    """An iteration that took no update reports no loss (NaN) and no divergence; an update
    whose loss is not finite is flagged (the loop then stops the run with exit code 3)."""
    learner = preset("qrainbow", task="smac", replay__batch_size=2)
    keys = jax.random.split(jax.random.key(0), 2)
    fields = {"n_envs": 1, "capacity": 8}
    _, m = _member_chunks(learner, 10_000, fields, keys, 4, lr=1e30)
    learned = np.asarray(m["n_updates"]) > 0
    assert (~learned[:, 0]).all() and learned[:, 1:].all()  # one episode: no batch of 2 yet
    assert (
        np.isnan(np.asarray(m["loss"])[:, 0]).all() and not np.asarray(m["nonfinite"])[:, 0].any()
    )
    assert np.asarray(m["nonfinite"])[:, 1:].any(axis=1).all()


# ------------------------------------------------------------------------------ slow


@pytest.mark.slow
def test_vmap_seeds_match_separate_runs():
    """Test 28 of docs/algorithm.md §10 (whole loop): member k of a vmapped program equals a
    program of that member alone."""
    learner = preset("qrainbow", task="smac", replay__batch_size=4)
    keys = jax.random.split(jax.random.key(3), 2)
    fields = {"n_envs": 4, "capacity": 16}
    both, _ = _member_chunks(learner, 10_000, fields, keys, 3)
    solo, _ = _member_chunks(learner, 10_000, fields, keys[1:], 3)
    leaves = jax.tree.leaves(both.inner.params), jax.tree.leaves(solo.inner.params)
    for x, y in zip(*leaves, strict=True):
        np.testing.assert_allclose(x[1], y[0], rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_qrainbow_beats_random_on_3m(env3m):
    """After 120k env steps Qrainbow's greedy policy on 3m clearly beats a random policy.

    40k steps were not enough (test return 0.45 against random's 0.20, no wins); in a run of
    this configuration tested every 20k steps, one of the two seeds started winning at 80k."""
    from experiments import smax_backend as sb
    from experiments.program import MEMBER_AXIS

    learner = preset("qrainbow", task="smac", replay__batch_size=32, target_period=50)
    fields = {"n_envs": 8, "capacity": 2000, "epsilon_anneal_steps": 20_000}
    keys = jax.random.split(jax.random.key(11), 2)
    # 120k env steps at about 8 × 50 per iteration: 300 iterations, then the greedy test
    runners, _ = _member_chunks(learner, 120_000, fields, keys, 300)
    env, _ = sb.make_env("smax:3m", {})
    train = sb.make_train(learner, {"total_decisions": 120_000, **fields})
    tr = sb.build_trainer(env, None, learner, train)
    test = jax.jit(jax.vmap(lambda r, k: tr.evaluate(r, k, 32), axis_name=MEMBER_AXIS))
    m = test(runners, jax.random.split(jax.random.key(12), 2))
    assert int(np.min(np.asarray(runners.inner.env_steps))) >= 100_000
    params0 = jax.tree.map(lambda x: x[0], runners.inner.params)  # ε = 1 ignores them
    rand = jax.jit(lambda k: episodes.collect(tr.seq, params0, k, 1.0, 64))(keys[0])
    random_return = float(jnp.mean(jnp.sum(rand.reward, -1)))
    assert float(np.mean(m["return"])) > random_return + 0.3, (m, random_return)
    assert float(np.mean(m["won"])) > float(np.mean(rand.won)) + 0.2


# ------------------------------------------------------------------------------ bounded inputs


def _policy_rollout(env: SmaxEnv, key, scripted, n_steps: int):
    """One episode's observations (and SMAX's raw world state) under random play or, where
    ``scripted``, "attack the first available enemy, else move toward the enemies"."""
    k_reset, k_steps = jax.random.split(key)
    ob0, state = env.reset(k_reset)
    moves = jnp.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])  # N, E, S, W

    def act(k, st, ob):
        random = jax.random.categorical(k, jnp.where(ob.action_mask, 0.0, -jnp.inf))
        inner = st.state
        enemy = jnp.arange(inner.unit_alive.shape[0]) >= env.n_agents
        w = (enemy & inner.unit_alive).astype(jnp.float32)
        target = (inner.unit_positions * w[:, None]).sum(0) / jnp.maximum(w.sum(), 1.0)
        toward = jnp.argmax((target - inner.unit_positions[: env.n_agents]) @ moves.T, axis=1)
        can_attack = ob.action_mask[:, 5:].any(axis=1)
        attack = 5 + jnp.argmax(ob.action_mask[:, 5:], axis=1)
        aimed = jnp.where(can_attack, attack, jnp.where(ob.action_mask[:, :4].any(1), toward, 4))
        return jnp.where(scripted, aimed, random).astype(jnp.int32)

    def step(carry, k):
        st, ob = carry
        k_a, k_e = jax.random.split(k)
        ob2, st, out = _step(env, k_e, st, act(k_a, st, ob))
        return (st, ob2), (ob2, out, env.env.get_world_state(st))

    _, (obs, outs, raw) = jax.lax.scan(step, (state, ob0), jax.random.split(k_steps, n_steps))
    return obs, outs, raw


@pytest.mark.parametrize("map_name", ["3m", "3s5z", "3s_vs_5z", "5m_vs_6m"])
def test_every_input_feature_stays_in_its_range_under_random_and_scripted_play(map_name):
    """Agents' observations in [-1, 1], world state and Qatten's features in [0, 1], over whole
    random and scripted episodes on every map of the CPU profile (SMAX's raw cooldown would
    run far below 0 there)."""
    env = make_env(map_name)
    f = jax.jit(jax.vmap(partial(_policy_rollout, env, n_steps=env.episode_limit)))
    obs, outs, raw = jax.device_get(
        f(jax.random.split(jax.random.key(3), 4), jnp.array([False, True, False, True]))
    )
    live = ~np.cumsum(outs.done, axis=1).astype(bool) | outs.done  # steps up to each episode end
    o, s = obs.obs[live], obs.state[live]
    assert o.min() >= -1.0 and o.max() <= 1.0
    assert s.min() >= 0.0 and s.max() <= 1.0
    assert obs.features[live].min() >= 0.0 and obs.features[live].max() <= 1.0
    n_units = env.n_agents + env.n_enemies
    u = env.unit_dim
    rs = raw[live]
    units, raw_units = (x[:, : n_units * u].reshape(-1, n_units, u) for x in (s, rs))
    assert raw_units[..., 3].min() < -5.0  # the raw cooldown does run away
    np.testing.assert_allclose(units[..., 0], raw_units[..., 0], atol=1e-6)  # health fraction
    np.testing.assert_array_equal(units[..., 4:], raw_units[..., 4:])  # type bits
    teams = slice(n_units * u, n_units * (u + 1))
    np.testing.assert_array_equal(s[:, teams], rs[:, teams])
    assert outs.won[1::2].any() or map_name != "3m"  # the scripted 3m team can win


# ------------------------------------------------------------------------------ QMIX stability


def _short_run_loss(env: SmaxEnv, algo: str, steps: int) -> float:
    """Mean TD loss of the learning iterations of a ``steps``-step run (SMAC preset, batch 32)."""
    cfg = preset(algo, task="smac", replay__batch_size=32)
    settings = sequence.LoopSettings(n_envs=8, capacity=256, epsilon_anneal_steps=steps)
    tr = sequence.build_trainer(cfg, env, settings)
    runner = sequence.init_runner(tr, jax.random.key(0))
    _, m = jax.jit(lambda r: sequence.train_until(tr, r, np.int32(steps)))(runner)
    return float(m["loss"])


def test_qmix_td_loss_stays_within_ten_times_vdns_on_a_short_3m_run(env3m):
    """With SMAX's unbounded cooldown in the state, QMIX's hypernetworks scaled Q_tot far
    beyond the returns and its TD loss ran away; on the bounded state it learns like VDN."""
    vdn = _short_run_loss(env3m, "vdn", 6000)
    qmix = _short_run_loss(env3m, "qmix", 6000)
    assert np.isfinite([vdn, qmix]).all() and vdn > 0
    assert qmix < 10 * vdn, (qmix, vdn)


def test_qmix_starts_near_vdns_scale_on_random_play_states():
    """With PyMARL2's initialisation of the hypernetworks, Σ_i ∂Q_tot/∂q_i at initialisation is
    0.1-0.5 per agent on the states of random 3m episodes (flax's LeCun default: about 1.9;
    VDN: exactly 1), and the state bias stays far below the episode return's bound of 2."""
    from scripts.mixer_scale import qmix_gain_at_init

    f = qmix_gain_at_init("3m", inits=3)
    assert 0.1 < f["gain_mean"] / f["n_agents"] < 0.5, f
    assert f["bias_abs_mean"] < 0.5, f
