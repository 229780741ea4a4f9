"""Learner update, Mac-JERT targets and decentralised acting (docs/algorithm.md §10 tests 7–13,
16, 24–26, 28).

Crafted cases use a tabular agent: the observation is a one-hot row index and Q is that row of
a parameter table, so every Q value of the test is a number written in the test.
"""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qrainbow_jax import acting, targets
from qrainbow_jax.config import preset
from qrainbow_jax.learner import (
    HyperParams,
    build_mixer,
    init_learner,
    loss_fn,
    stack_hyperparams,
    team_init,
    update,
)
from qrainbow_jax.mixers import make_mixer
from qrainbow_jax.networks import MLPAgent, QMapNet
from qrainbow_jax.team import TeamNetworks
from qrainbow_jax.types import MacTransition

pytestmark = pytest.mark.compile_heavy

# ------------------------------------------------------------------ helpers


class TableAgent(nn.Module):
    """q = obs @ W (W: [O, A] or [O, A, K]); features = obs. obs is a one-hot row selector."""

    n_obs: int
    n_actions: int
    n_quantiles: int | None = None

    @nn.compact
    def __call__(self, obs, deterministic=True):
        shape = (self.n_obs, self.n_actions) + (
            () if self.n_quantiles is None else (self.n_quantiles,)
        )
        w = self.param("w", nn.initializers.normal(1.0), shape)
        return jnp.tensordot(obs, w, axes=1), obs


def onehot(rows, n_obs):
    return jax.nn.one_hot(jnp.asarray(rows), n_obs)


def record(obs_rows, next_rows, act, n_obs, n_actions, **kw):
    """One Mac-JERT with leading batch axis 1 (obs rows are one-hot table indices)."""
    n = len(act)
    base = dict(
        obs=onehot(obs_rows, n_obs),
        state=jnp.zeros((3,)),
        act=jnp.asarray(act, jnp.int32),
        decide=jnp.ones((n,), bool),
        rc=jnp.float32(0.0),
        dur=jnp.int32(1),
        terminal=jnp.bool_(False),
        done_next=jnp.ones((n,), bool),
        avail_next=jnp.ones((n, n_actions), bool),
        next_obs=onehot(next_rows, n_obs),
        next_state=jnp.zeros((3,)),
    )
    for k, v in kw.items():
        base[k] = jnp.asarray(v, base[k].dtype if k in base else None)
    return jax.tree.map(lambda x: x[None], MacTransition(**base))


def set_table(ls, table):
    """Set online AND target tables to ``table`` ([O, A(, K)])."""
    p = {"agents": {"params": {"w": jnp.asarray(table, jnp.float32)}}, "mixer": ls.params["mixer"]}
    return ls.replace(params=p, target_params=jax.tree.map(jnp.array, p))


def vdn_cfg(**kw):
    base = dict(mixer__kind="vdn", dueling=False, per=False, gamma=0.5, optimiser="sgd")
    base.update(kw)
    return preset("qrainbow", **base)


def loss_aux(ls, batch, name):
    """``loss_fn``'s aux value ``name`` for ``batch`` with unit importance weights."""
    hp = HyperParams.from_config(ls.spec.cfg)
    keys = (jax.random.key(1), jax.random.key(2))
    _, aux = loss_fn(
        ls.params, ls.target_params, batch, jnp.ones(batch.rc.shape[:1]), keys, hp, ls.spec
    )
    return float(aux[name])


def target_of(ls, batch):
    return loss_aux(ls, batch, "target")


def tabular(cfg, table, example, n_quantiles=None):
    o, a = table.shape[:2]
    agent = TableAgent(o, a, n_quantiles)
    mixer = build_mixer(cfg, example.act.shape[-1])
    ls = init_learner(jax.random.key(0), cfg, agent, mixer, example)
    return set_table(ls, table)


def random_batch(key, b=8, n=3, o=6, a=4, s=5, n_steps=None):
    ks = jax.random.split(key, 8)
    lead = (b,) if n_steps is None else (b, n_steps)
    return MacTransition(
        obs=jax.random.normal(ks[0], (*lead, n, o)),
        state=jax.random.normal(ks[1], (*lead, s)),
        act=jax.random.randint(ks[2], (*lead, n), 0, a),
        decide=jnp.ones((*lead, n), bool),
        rc=jax.random.normal(ks[3], lead),
        dur=jax.random.randint(ks[4], lead, 1, 4),
        terminal=jax.random.uniform(ks[5], lead) < 0.1,
        done_next=jax.random.uniform(ks[6], (*lead, n)) < 0.6,
        avail_next=jnp.ones((*lead, n, a), bool).at[..., 0].set(False),
        next_obs=jax.random.normal(ks[7], (*lead, n, o)),
        next_state=jax.random.normal(ks[1], (*lead, s)) + 1.0,
    )


def mlp_learner(cfg, batch, key=0):
    n, o = batch.obs.shape[-2:]
    agent = MLPAgent(int(batch.avail_next.shape[-1]), hidden_dim=16, dueling=cfg.dueling)
    mixer = build_mixer(cfg, n)
    return init_learner(jax.random.key(key), cfg, agent, mixer, batch)


def leaves_equal(a, b):
    return all(
        bool(jnp.array_equal(x, y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


# ------------------------------------------------------------------ 7: target network


@pytest.mark.parametrize("mixer", ["qatten", "qmix", "vdn", "none"])
def test_target_gets_no_gradient_and_updates_on_period(mixer):
    cfg = preset("qrainbow", mixer__kind=mixer, target_period=3, optimiser="adam", lr=1e-2)
    batch = random_batch(jax.random.key(0))
    ls = mlp_learner(cfg, batch)
    hp = HyperParams.from_config(cfg)
    w = jnp.ones((8,))
    keys = (jax.random.key(1), jax.random.key(2))
    g_target = jax.grad(lambda t: loss_fn(ls.params, t, batch, w, keys, hp, ls.spec)[0])(
        ls.target_params
    )
    assert all(bool(jnp.all(g == 0)) for g in jax.tree.leaves(g_target))
    assert len(jax.tree.leaves(g_target)) > 0
    init_target = ls.target_params
    step = jax.jit(update)
    for i in range(1, 4):
        ls, m, _ = step(ls, batch, w, jax.random.key(i), hp)
        if i < 3:
            assert leaves_equal(ls.target_params, init_target), i
            assert not leaves_equal(ls.params, init_target)
            assert float(m["target_updated"]) == 0.0
        else:
            assert leaves_equal(ls.target_params, ls.params)
            assert float(m["target_updated"]) == 1.0
    assert int(ls.step) == 3


def test_soft_target_update():
    cfg = preset("qrainbow", mixer__kind="vdn", tau=0.25, target_period=1)
    batch = random_batch(jax.random.key(0))
    ls = mlp_learner(cfg, batch)
    old = ls.target_params
    ls2, _, _ = jax.jit(update)(
        ls, batch, jnp.ones(8), jax.random.key(1), HyperParams.from_config(cfg)
    )
    for t, o, p in zip(
        jax.tree.leaves(ls2.target_params),
        jax.tree.leaves(old),
        jax.tree.leaves(ls2.params),
        strict=True,
    ):
        np.testing.assert_allclose(np.array(t), np.array(0.25 * p + 0.75 * o), rtol=1e-6, atol=1e-7)


# ------------------------------------------------------------------ 8: double Q


def test_double_q_crafted():
    """Next-state row 1: online argmax = action 0 (2.0), target argmax = action 1 (5.0)."""
    online = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0]])
    tgt = np.array([[0.0, 0.0, 0.0], [1.0, 5.0, 0.0]])
    batch = record([0], [1], [0], 2, 3, rc=1.0)
    for double, expect in ((True, 1.0 + 0.5 * 1.0), (False, 1.0 + 0.5 * 5.0)):
        ls = tabular(vdn_cfg(double_q=double), online, batch)
        ls = ls.replace(
            target_params={"agents": {"params": {"w": jnp.asarray(tgt, jnp.float32)}}, "mixer": {}}
        )
        assert target_of(ls, batch) == pytest.approx(expect)


# ------------------------------------------------------------------ 9, 10: undone agents


def _three_agent_table():
    # rows 0..2: obs of agents 0..2 at t_j; rows 3..5: at t_{j+1}
    t = np.zeros((6, 3))
    t[3] = [0.0, 1.0, 0.0]  # agent 0 next: prefers 1
    t[4] = [4.0, 0.0, 0.0]  # agent 1 next: prefers 0
    t[5] = [-3.0, 7.0, 0.0]  # agent 2 next: prefers 1, executes 0
    return t


@pytest.mark.parametrize("double_q", [True, False])
def test_undone_agent_keeps_action_in_target(double_q):
    table = _three_agent_table()
    avail = np.ones((3, 3), bool)
    avail[2, 0] = False  # agent 2's running action is unavailable at t_{j+1}
    batch = record(
        [0, 1, 2], [3, 4, 5], [2, 2, 0], 6, 3, done_next=[True, True, False], avail_next=avail
    )
    ls = tabular(vdn_cfg(double_q=double_q), table, batch)
    # y = 0.5 · (Q_0(1) + Q_1(0) + Q_2(0)) = 0.5 · (1 + 4 − 3)
    assert target_of(ls, batch) == pytest.approx(1.0)
    flipped = batch.replace(done_next=jnp.ones((1, 3), bool))
    assert target_of(ls, flipped) == pytest.approx(0.5 * (1 + 4 + 7))
    # synchronous mode ignores done_next (every agent re-plans every step)
    sync = tabular(vdn_cfg(double_q=double_q, async_macro=False), table, batch)
    assert target_of(sync, batch) == pytest.approx(0.5 * (1 + 4 + 7))


def test_undone_agent_bootstraps_from_next_act_when_given():
    """busy_obs="current": the running action is re-expressed at t_{j+1} (``next_act``); the
    target takes it for undone agents only, and re-planning agents ignore it."""
    table = _three_agent_table()
    batch = record([0, 1, 2], [3, 4, 5], [2, 2, 0], 6, 3, done_next=[True, True, False])
    ls = tabular(vdn_cfg(), table, batch)
    moved = batch.replace(next_act=jnp.asarray([[0, 2, 1]], jnp.int32))
    # agents 0 and 1 re-plan (1 and 0), agent 2 runs on with action 1 in its new frame: Q = 7
    assert target_of(ls, moved) == pytest.approx(0.5 * (1 + 4 + 7))
    assert target_of(ls, batch) == pytest.approx(0.5 * (1 + 4 - 3))  # None: act as run


def test_off_by_one_of_undone_mask():
    """Test 10: agent 1 re-plans at t_j (decide_j = 1) but not at t_{j+1} (done_next_j = 0).

    Trace: t_0 (both decide) → t_1 (agent 0 ends, agent 1 keeps action 2) → t_2. Record j = 0
    must hold agent 1's action 2 fixed in its target. A version that reads the
    decide-at-t_j mask (Alg. 1's m^u_j taken literally) frees agent 1 and gets another target.
    """
    t = np.zeros((4, 3))
    t[2] = [0.0, 3.0, 1.0]  # agent 0 at t_1: picks 1 → 3
    t[3] = [9.0, 0.0, -2.0]  # agent 1 at t_1: free argmax would be 0 → 9; held action 2 → −2
    decide_j = np.array([True, True])
    done_next_j = np.array([True, False])
    batch = record([0, 1], [2, 3], [0, 2], 4, 3, decide=decide_j, done_next=done_next_j)
    ls = tabular(vdn_cfg(), t, batch)
    right = target_of(ls, batch)
    assert right == pytest.approx(0.5 * (3.0 - 2.0))
    wrong = target_of(ls, batch.replace(done_next=jnp.asarray(decide_j)[None]))
    assert wrong == pytest.approx(0.5 * (3.0 + 9.0))
    assert wrong != pytest.approx(0.5 * (3.0 - 2.0))  # the decide-at-t_j version fails


# ------------------------------------------------------------------ 11, 12: discount, ends


def test_duration_discount_and_per_decision():
    t = np.zeros((2, 2))
    t[1] = [2.0, 0.0]  # Q_tot(next) = 2 (one agent)
    batch = record([0], [1], [0], 2, 2, rc=1.5, dur=3)
    gam = 0.9
    ls = tabular(vdn_cfg(gamma=gam), t, batch)
    assert target_of(ls, batch) == pytest.approx(1.5 + gam**3 * 2.0)
    pd = tabular(vdn_cfg(gamma=gam, discount_mode="per_decision"), t, batch)
    assert target_of(pd, batch) == pytest.approx(1.5 + gam * 2.0)
    one = batch.replace(dur=jnp.ones((1,), jnp.int32))
    assert target_of(ls, one) == target_of(pd, one)


@pytest.mark.parametrize("flag", [True, False])
def test_episode_end_bootstrap(flag):
    t = np.zeros((2, 2))
    t[1] = [2.0, 0.0]
    ls = tabular(vdn_cfg(bootstrap_on_truncation=flag), t, record([0], [1], [0], 2, 2))
    # termination mid macro-action: final record, done_next ≡ 1, remaining reward, no bootstrap
    term = targets.no_bootstrap(jnp.bool_(True), jnp.bool_(False), flag)
    b = record([0], [1], [0], 2, 2, rc=0.7, terminal=term)
    assert target_of(ls, b) == pytest.approx(0.7)
    trunc = targets.no_bootstrap(jnp.bool_(False), jnp.bool_(True), flag)
    b = record([0], [1], [0], 2, 2, rc=0.7, terminal=trunc)
    assert target_of(ls, b) == pytest.approx(0.7 + (0.5 * 2.0 if flag else 0.0))


# ------------------------------------------------------------------ 13: padding


@pytest.mark.parametrize("n_steps", [None, 3])
def test_padding_contributes_nothing(n_steps):
    kw = {} if n_steps is None else dict(multistep="nstep", n_steps=n_steps)
    cfg = preset("qrainbow", **kw)  # qatten: the regulariser must ignore padding too
    batch = random_batch(jax.random.key(3), b=6, n_steps=n_steps)
    lead = batch.rc.shape
    mask = jnp.ones(lead).at[4:].set(0.0)
    if n_steps is not None:
        mask = mask.at[1, 2].set(0.0)  # window of item 1 ends early (another episode)
    batch = batch.replace(mask=mask)
    ls = mlp_learner(cfg, batch)
    hp = HyperParams.from_config(cfg)
    keys = (jax.random.key(1), jax.random.key(2))

    @jax.jit
    def run(b):
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(
            ls.params, ls.target_params, b, jnp.ones(6), keys, hp, ls.spec
        )
        return loss, aux, g

    loss, aux, g = run(batch)
    junk = jax.tree.map(
        lambda x: (
            x.at[4:].set((x[4:] * 7 + 3).astype(x.dtype))
            if x.dtype != jnp.bool_
            else x.at[4:].set(~x[4:])
        ),
        batch.replace(mask=None),
    ).replace(mask=mask)
    if n_steps is not None:  # also scramble the padded tail of item 1's window
        junk = junk.replace(rc=junk.rc.at[1, 2].set(1e3), next_obs=junk.next_obs.at[1, 2].set(-5.0))
    loss2, aux2, g2 = run(junk)
    assert float(loss) == pytest.approx(float(loss2), rel=1e-6)
    assert float(aux["attend_reg"]) == pytest.approx(float(aux2["attend_reg"]), rel=1e-6)
    assert float(aux["attend_reg"]) > 0
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(np.array(a), np.array(b), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(np.array(aux["td_abs"][4:]), 0.0)
    assert bool(jnp.all(aux["td_abs"][:4] > 0))


# ------------------------------------------------------------------ 16: n-step in the learner


def test_nstep_learner_golden_and_n1():
    # one agent; rows 0..3 = obs at t_j..t_{j+3}; record k goes row k → row k+1
    t = np.zeros((4, 2))
    t[1] = [1.0, 0.0]
    t[2] = [0.0, 3.0]
    t[3] = [8.0, 0.0]
    recs = [
        record([k], [k + 1], [0], 4, 2, rc=r, dur=d)
        for k, (r, d) in enumerate([(1.0, 1), (2.0, 2), (4.0, 1)])
    ]
    window = jax.tree.map(lambda *x: jnp.stack(x, axis=1), *recs)  # [1, 3, ...]
    ls3 = tabular(vdn_cfg(multistep="nstep", n_steps=3), t, window)
    # G = 1 + 0.5·2 + 0.5^3·4 = 2.5 ; + 0.5^4 · max Q(row 3) = 0.0625 · 8
    assert target_of(ls3, window) == pytest.approx(2.5 + 0.0625 * 8.0)
    cut = window.replace(terminal=window.terminal.at[0, 1].set(True))
    assert target_of(ls3, cut) == pytest.approx(2.0)
    # n = 1 (window of one) reproduces the 1-step learner exactly
    first = jax.tree.map(lambda x: x[:, :1], window)
    ls1 = tabular(vdn_cfg(multistep="nstep", n_steps=1), t, first)
    plain = tabular(vdn_cfg(), t, recs[0])
    assert target_of(ls1, first) == target_of(plain, recs[0])
    assert target_of(plain, recs[0]) == pytest.approx(1.0 + 0.5 * 1.0)


def test_macro_window_target_skips_the_held_self_term():
    """Two agents, VDN, γ = 0.5. Agent 1 finishes in record 0 and starts a new macro-action
    (row 3, action 0) that is still running at the end of record 1; agent 0 runs one
    macro-action from row 0 until the end of record 1. The "macro" target ends there:
    y = 1 + 0.5·2 + 0.5^3 (max Q(row 2) + Q(row 3, 0)) = 2 + 0.125 · 3.25; it never uses
    agent 0's held Q(row 0, 0), which the 1-step target bootstraps on, nor record 2."""
    table = np.array([[0.5, 0.0], [0.0, 2.0], [3.0, 1.0], [0.25, 4.0], [6.0, 0.0]])
    t, f = True, False
    recs = [
        record([0, 1], [0, 3], [0, 1], 5, 2, rc=1.0, dur=1, done_next=[f, t]),
        record([0, 3], [2, 3], [0, 0], 5, 2, rc=2.0, dur=2, done_next=[t, f], decide=[f, t]),
        record([2, 3], [4, 4], [1, 0], 5, 2, rc=8.0, dur=1, done_next=[t, t]),
    ]
    window = jax.tree.map(lambda *x: jnp.stack(x, axis=1), *recs)  # [1, 3, ...]
    macro = tabular(vdn_cfg(multistep="macro", n_steps=3), table, window)
    assert target_of(macro, window) == pytest.approx(2.0 + 0.125 * 3.25)
    nstep = tabular(vdn_cfg(multistep="nstep", n_steps=3), table, window)
    assert target_of(nstep, window) == pytest.approx(2.0 + 0.125 * 8.0 + 0.0625 * 12.0)
    plain = tabular(vdn_cfg(), table, recs[0])
    assert target_of(plain, recs[0]) == pytest.approx(1.0 + 0.5 * (0.5 + 4.0))


# ------------------------------------------------------------------ synchronous = double Q


def test_synchronous_case_equals_ordinary_double_q():
    """All dur 1, all done: the Mac-JERT loss equals a hand-written PyMARL double-Q loss."""
    cfg = preset("qrainbow", gamma=0.99)
    b = random_batch(jax.random.key(5))
    b = b.replace(
        dur=jnp.ones_like(b.dur),
        done_next=jnp.ones_like(b.done_next),
        avail_next=jax.random.uniform(jax.random.key(9), b.avail_next.shape) < 0.7,
    )
    b = b.replace(avail_next=b.avail_next.at[..., 1].set(True))
    ls = mlp_learner(cfg, b)
    ls = ls.replace(target_params=jax.tree.map(lambda x: x * 0.9 + 0.01, ls.params))
    hp = HyperParams.from_config(cfg)
    keys = (jax.random.key(1), jax.random.key(2))
    w = jnp.linspace(0.5, 1.0, 8)
    async_loss = loss_fn(ls.params, ls.target_params, b, w, keys, hp, ls.spec)[0]
    sync = init_learner(
        jax.random.key(0),
        dataclasses.replace(cfg, async_macro=False),
        ls.spec.team_networks,
        ls.spec.mixer,
        b,
    )
    sync_loss = loss_fn(ls.params, ls.target_params, b, w, keys, hp, sync.spec)[0]

    agent, mixer = ls.spec.team_networks, ls.spec.mixer

    def q_of(p, obs):
        return jax.vmap(lambda o: agent.apply(p, o)[0])(obs), jax.vmap(
            lambda o: agent.apply(p, o)[1]
        )(obs)

    q, f = q_of(ls.params["agents"], b.obs)
    qn_on, _ = q_of(ls.params["agents"], b.next_obs)
    qn_tg, fn_tg = q_of(ls.target_params["agents"], b.next_obs)
    chosen = jnp.take_along_axis(q, b.act[..., None], -1)[..., 0]
    a_star = jnp.argmax(jnp.where(b.avail_next, qn_on, -9999999.0), -1)
    nxt = jnp.take_along_axis(qn_tg, a_star[..., None], -1)[..., 0]
    q_tot, aux = mixer.apply(ls.params["mixer"], chosen, b.state, f)
    q_next, _ = mixer.apply(ls.target_params["mixer"], nxt, b.next_state, fn_tg)
    y = b.rc + 0.99 * (1 - b.terminal) * q_next
    ref = jnp.mean(w * (y - q_tot) ** 2) + 0.01 * jnp.mean(aux["attend_reg"])
    np.testing.assert_allclose(float(async_loss), float(ref), rtol=1e-5)
    np.testing.assert_allclose(float(sync_loss), float(ref), rtol=1e-5)


# ------------------------------------------------------------------ switches


def test_attend_reg_coef_adds_the_regulariser_to_the_loss_and_zero_removes_it():
    cfg = preset("qrainbow")  # qatten
    b = random_batch(jax.random.key(4))
    ls = mlp_learner(cfg, b)
    keys = (jax.random.key(1), jax.random.key(2))

    def loss_and_aux(coef):
        hp = HyperParams.from_config(cfg, attend_reg_coef=coef)
        return loss_fn(ls.params, ls.target_params, b, jnp.ones(8), keys, hp, ls.spec)

    loss0, aux0 = loss_and_aux(0.0)
    loss1, aux1 = loss_and_aux(0.5)
    assert float(aux0["attend_reg"]) > 0.0  # there is a regulariser to remove
    assert float(loss0) == pytest.approx(float(aux0["td_loss"]), rel=1e-6)
    assert float(loss1) == pytest.approx(
        float(aux1["td_loss"]) + 0.5 * float(aux1["attend_reg"]), rel=1e-6
    )


def test_importance_weights_scale_loss():
    cfg = preset("qrainbow", mixer__kind="vdn")
    b = random_batch(jax.random.key(0))
    ls = mlp_learner(cfg, b)
    hp = HyperParams.from_config(cfg)
    keys = (jax.random.key(1), jax.random.key(2))
    l1 = loss_fn(ls.params, ls.target_params, b, jnp.ones(8), keys, hp, ls.spec)[0]
    l2 = loss_fn(ls.params, ls.target_params, b, 0.5 * jnp.ones(8), keys, hp, ls.spec)[0]
    w0 = jnp.zeros(8).at[0].set(1.0)
    l3, aux = loss_fn(ls.params, ls.target_params, b, w0, keys, hp, ls.spec)
    assert float(l2) == pytest.approx(0.5 * float(l1), rel=1e-6)
    assert float(l3) == pytest.approx(float(aux["td_abs"][0]) ** 2 / 8, rel=1e-5)


def test_huber_and_grad_clip():
    cfg = preset(
        "qrainbow",
        mixer__kind="vdn",
        loss="huber",
        optimiser="sgd",
        momentum=0.0,
        weight_decay=0.0,
        grad_clip=1e-3,
        lr=1.0,
    )
    b = random_batch(jax.random.key(0)).replace(rc=jnp.full((8,), 50.0))
    ls = mlp_learner(cfg, b)
    ls2, m, td = jax.jit(update)(
        ls, b, jnp.ones(8), jax.random.key(0), HyperParams.from_config(cfg)
    )
    diff = jax.tree.map(lambda a, c: a - c, ls2.params, ls.params)
    step_norm = float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(diff))))
    assert float(m["grad_norm"]) > 1e-3
    assert step_norm == pytest.approx(1e-3, rel=1e-3)  # lr · clip with plain SGD
    # huber: the loss grows linearly in |δ| for large δ
    assert float(m["td_loss"]) < float(jnp.mean(td**2)) / 4


def test_iql_per_agent_rewards_and_loss():
    table = np.zeros((4, 2))
    table[2] = [1.0, 0.0]
    table[3] = [0.0, 4.0]
    b = record([0, 1], [2, 3], [0, 0], 4, 2, rc=10.0, rc_agents=[1.0, 2.0])
    team = tabular(preset("iql", gamma=0.5), table, b)
    own = tabular(preset("iql", gamma=0.5, iql_reward="agent"), table, b)
    # target metric = mean over agents of y_i
    assert target_of(team, b) == pytest.approx(10.0 + 0.5 * (1.0 + 4.0) / 2)
    assert target_of(own, b) == pytest.approx((1.0 + 2.0) / 2 + 0.5 * (1.0 + 4.0) / 2)


def _td_loss(ls, batch):
    return loss_aux(ls, batch, "td_loss")


def test_iql_own_transitions_train_only_the_agents_whose_action_ends():
    """A busy agent (done_next False) adds nothing under "own": the loss is that of the record
    with the finishing agent alone; under "joint" the busy agent's held target counts."""
    table = np.arange(12, dtype=np.float32).reshape(6, 2) / 4.0
    kw = dict(gamma=0.5, iql_reward="agent", discount_mode="per_decision")
    own_cfg = preset("iql", iql_transitions="own", **kw)
    joint_cfg = preset("iql", **kw)
    both = record([0, 1], [2, 1], [1, 0], 6, 2, rc_agents=[1.5, 0.0], done_next=[True, False])
    busy_changed = both.replace(
        rc_agents=both.rc_agents.at[0, 1].set(-7.0), obs=both.obs.at[0, 1].set(onehot(4, 6))
    )
    alone = record([0], [2], [1], 6, 2, rc_agents=[1.5], done_next=[True])
    own = tabular(own_cfg, table, both)
    solo = _td_loss(tabular(own_cfg, table, alone), alone)
    assert _td_loss(own, both) == pytest.approx(solo)
    assert _td_loss(own, busy_changed) == pytest.approx(solo)
    joint = tabular(joint_cfg, table, both)
    assert _td_loss(joint, both) != pytest.approx(_td_loss(joint, busy_changed))


@pytest.mark.parametrize(
    "bad",
    [
        {"mixer__kind": "vdn"},
        {"iql_reward": "team"},
        {"multistep": "nstep"},
        {"busy_obs": "current"},
        {"discount_mode": "duration"},
    ],
)
def test_iql_own_transitions_reject_settings_they_do_not_define(bad):
    with pytest.raises(ValueError, match="iql_transitions='own' needs"):
        preset("iql_sim", **bad)


def test_iql_own_transitions_discount_once_per_macro_action_whatever_the_record_length():
    """A robot's own transition bootstraps with γ, not γ ** dur of the joint record it ends in
    (the record may be the last short segment of a long macro-action)."""
    table = np.arange(12, dtype=np.float32).reshape(6, 2) / 4.0
    cfg = preset("iql_sim", gamma=0.5)
    for dur in (1, 3, 7):
        b = record([0], [2], [1], 6, 2, rc_agents=[1.5], dur=dur)
        want = 1.5 + 0.5 * table[2].max()  # double Q with equal online and target tables
        assert target_of(tabular(cfg, table, b), b) == pytest.approx(want)


@pytest.mark.slow  # ~14 s cold; quantile mixing is an extension, not part of Qrainbow
def test_distributional_qr():
    """θ_tot = c + Σ k_i θ_i; loss 0 when the target distribution equals the prediction."""
    k = 5
    table = np.zeros((4, 2, k))
    table[0, 0] = [1, 2, 3, 4, 5]
    table[1, 1] = [0, 0, 1, 1, 3]
    b = record([0, 1], [2, 3], [0, 1], 4, 2, rc=0.0)
    cfg = vdn_cfg(distributional="qr", n_quantiles=k, gamma=0.0)
    ls = tabular(cfg, table, b, n_quantiles=k)
    hp = HyperParams.from_config(cfg).replace(gamma=jnp.float32(0.0))
    keys = (jax.random.key(1), jax.random.key(2))
    same = b.replace(rc=jnp.zeros(1), terminal=jnp.ones(1, bool))
    # pred quantiles = [1, 2, 4, 5, 8]; a terminal target equal to each... use a point mass:
    _, aux = loss_fn(ls.params, ls.target_params, same, jnp.ones(1), keys, hp, ls.spec)
    assert float(aux["q_taken"]) == pytest.approx(4.0)  # mean of θ_tot = Σ_i mean θ_i
    table2 = np.zeros((4, 2, k))
    table2[0, 0] = 2.0
    table2[1, 1] = 1.0
    ls2 = tabular(cfg, table2, b, n_quantiles=k)
    _, aux2 = loss_fn(
        ls2.params,
        ls2.target_params,
        b.replace(rc=jnp.full((1,), 3.0), terminal=jnp.ones(1, bool)),
        jnp.ones(1),
        keys,
        hp,
        ls2.spec,
    )
    assert float(aux2["td_loss"]) == 0.0 and float(aux2["td_abs"][0]) == 0.0
    # qatten mixes quantiles too; the update runs and the priority is the per-item loss
    cfgq = preset("qrainbow", distributional="qr", n_quantiles=k)
    rb = random_batch(jax.random.key(0))
    agent = MLPAgent(4, hidden_dim=16, n_quantiles=k)
    lsq = init_learner(jax.random.key(0), cfgq, agent, build_mixer(cfgq, 3), rb)
    lsq2, m, td = jax.jit(update)(
        lsq, rb, jnp.ones(8), jax.random.key(0), HyperParams.from_config(cfgq)
    )
    assert td.shape == (8,) and bool(jnp.all(jnp.isfinite(td))) and float(m["loss"]) > 0


@pytest.mark.slow  # ~9 s cold; noisy nets are an extension (acting with them: default run)
def test_noisy_update_uses_keys_and_dueling_switch():
    cfg = preset("qrainbow", mixer__kind="vdn", noisy=True)
    b = random_batch(jax.random.key(0))
    agent = MLPAgent(4, hidden_dim=16, noisy=True)
    ls = init_learner(jax.random.key(0), cfg, agent, build_mixer(cfg, 3), b)
    hp = HyperParams.from_config(cfg)
    f = jax.jit(update)
    _, m1, _ = f(ls, b, jnp.ones(8), jax.random.key(1), hp)
    _, m2, _ = f(ls, b, jnp.ones(8), jax.random.key(2), hp)
    _, m3, _ = f(ls, b, jnp.ones(8), jax.random.key(1), hp)
    assert float(m1["loss"]) != float(m2["loss"]) and float(m1["loss"]) == float(m3["loss"])
    plain = mlp_learner(dataclasses.replace(cfg, noisy=False, dueling=False), b)
    _, p1, _ = f(plain, b, jnp.ones(8), jax.random.key(1), hp)
    _, p2, _ = f(plain, b, jnp.ones(8), jax.random.key(2), hp)
    assert float(p1["loss"]) == float(p2["loss"])
    assert "value" not in plain.params["agents"]["params"]["head"]
    assert "value" in ls.params["agents"]["params"]["head"]


def test_heterogeneous_qmap_team_with_map_state():
    """Robot-task stack: two robot types (1 and 2 action channels), Qatten on a state map."""
    s, c = 8, 3
    team = TeamNetworks((0, 1, 1), (QMapNet(1, width=8), QMapNet(2, width=8)))
    cfg = preset("qrainbow")
    mixer = make_mixer("qatten", n_agents=3, state_kind="map", state_embed_dim=16)
    ks = jax.random.split(jax.random.key(0), 4)
    a_max = 2 * s * s
    avail = jnp.ones((4, 3, a_max), bool).at[:, 0, s * s :].set(False)
    b = MacTransition(
        obs=jax.random.uniform(ks[0], (4, 3, s, s, c)),
        state=jax.random.uniform(ks[1], (4, 16, 16, c)),
        act=jnp.array([[3, 70, 5]] * 4, jnp.int32),
        decide=jnp.ones((4, 3), bool),
        rc=jnp.ones(4),
        dur=jnp.array([1, 2, 3, 4], jnp.int32),
        terminal=jnp.zeros(4, bool),
        done_next=jnp.array([[True, False, True]] * 4),
        avail_next=avail,
        next_obs=jax.random.uniform(ks[2], (4, 3, s, s, c)),
        next_state=jax.random.uniform(ks[3], (4, 16, 16, c)),
    )
    ls = init_learner(jax.random.key(1), cfg, team, mixer, b)
    hp = HyperParams.from_config(cfg)
    ls2, m, td = jax.jit(update)(ls, b, jnp.ones(4), jax.random.key(2), hp)
    assert all(bool(jnp.isfinite(v)) for v in m.values()) and td.shape == (4,)
    # lax.conv in the passes without gradient (train.forward_networks): the same update
    fwd = init_learner(jax.random.key(1), cfg, team, mixer, b, team.with_conv_impl("xla"))
    assert fwd.spec.forward_networks.modules[1].conv_impl == "xla"
    fwd2, m_x, td_x = jax.jit(update)(fwd, b, jnp.ones(4), jax.random.key(2), hp)
    np.testing.assert_allclose(td_x, td, rtol=1e-5, atol=1e-6)
    for a, c in zip(jax.tree.leaves(ls2.params), jax.tree.leaves(fwd2.params), strict=True):
        np.testing.assert_allclose(c, a, rtol=1e-5, atol=1e-6)
    assert float(m["attend_reg"]) > 0
    acts = acting.greedy_actions(team, ls2.params["agents"], b.obs[0], avail[0])
    assert int(acts[0]) < s * s  # the pushing robot never picks a padded / masked action


# ------------------------------------------------------------------ 24: acting


def test_acting_only_deciders_change_and_only_available_actions():
    n, a = 4, 6
    team = MLPAgent(a, hidden_dim=8)
    obs = jax.random.normal(jax.random.key(0), (n, 5))
    params = team.init(jax.random.key(1), obs)
    mask = jnp.array(
        [[True] * 6, [False, True, False, True, False, False], [True] + [False] * 5, [True] * 6]
    )
    decide = jnp.array([True, True, True, False])
    current = jnp.array([5, 5, 5, 2], jnp.int32)
    pick = jax.jit(
        lambda k, e: acting.select_actions(team, params, obs, mask, decide, current, e, k)
    )
    draws = np.array(jax.vmap(lambda k: pick(k, 1.0))(jax.random.split(jax.random.key(2), 2000)))
    assert np.all(draws[:, 3] == 2)  # undone agent never changes
    assert set(draws[:, 1]) == {1, 3} and set(draws[:, 2]) == {0}
    assert len(set(draws[:, 0])) == 6  # uniform over all six available actions
    greedy = np.array(jax.vmap(lambda k: pick(k, 0.0))(jax.random.split(jax.random.key(3), 50)))
    expect = np.array(acting.greedy_actions(team, params, obs, mask))
    assert np.all(greedy[:, :3] == expect[:3]) and np.all(greedy[:, 3] == 2)
    assert acting.linear_epsilon(0, 1.0, 0.01, 100) == 1.0
    assert float(acting.linear_epsilon(50, 1.0, 0.0, 100)) == pytest.approx(0.5)
    assert float(acting.linear_epsilon(1000, 1.0, 0.01, 100)) == pytest.approx(0.01)


def test_acting_noisy_forces_greedy_with_per_agent_noise():
    n, a = 3, 5
    net = MLPAgent(a, hidden_dim=8, noisy=True)
    obs = jnp.ones((n, 5))  # identical observations: only the noise can separate agents
    mask = jnp.ones((n, a), bool)
    for team in (net, TeamNetworks((0, 0, 0), (net,))):
        params = team_init(team, jax.random.key(0), obs)
        q, _ = acting.agent_q_local(team, params, obs, jax.random.key(4))
        assert not np.allclose(np.array(q[0]), np.array(q[1]))  # different agents, different noise
        q_det, _ = acting.agent_q_local(team, params, obs)
        np.testing.assert_allclose(np.array(q_det[0]), np.array(q_det[1]))
        decide = jnp.ones(n, bool)
        cur = jnp.zeros(n, jnp.int32)
        # ε = 1 is ignored in noisy mode: the action is the argmax of the noisy Q
        out = acting.select_actions(
            team, params, obs, mask, decide, cur, 1.0, jax.random.key(7), noisy=True
        )
        k_noise, _ = jax.random.split(jax.random.key(7))
        qn, _ = acting.agent_q_local(team, params, obs, k_noise)
        np.testing.assert_array_equal(np.array(out), np.array(jnp.argmax(qn, -1)))


# ------------------------------------------------------------------ 28-lite: vmap


def test_vmap_over_seeds_and_hyperparameters():
    cfg = preset("qrainbow")
    b = random_batch(jax.random.key(0))
    agent = MLPAgent(4, hidden_dim=16)
    mixer = build_mixer(cfg, 3)
    keys = jax.random.split(jax.random.key(42), 3)
    states = jax.vmap(lambda k: init_learner(k, cfg, agent, mixer, b))(keys)
    leaves = jax.tree.leaves(states.params)
    random_leaves = [x for x in leaves if float(x[0].std()) > 0]
    assert len(random_leaves) >= 3
    for x in random_leaves:
        assert not bool(jnp.array_equal(x[0], x[1])) and not bool(jnp.array_equal(x[1], x[2]))

    ls = init_learner(jax.random.key(0), cfg, agent, mixer, b)
    hp_a = HyperParams.from_config(cfg, lr=0.01, gamma=0.9, attend_reg_coef=0.0, target_period=2)
    hp_b = HyperParams.from_config(cfg, lr=0.001, gamma=0.5, attend_reg_coef=0.1, target_period=1)
    w = jnp.ones(8)

    def run(state, hp):
        def body(st, k):
            st, m, td = update(st, b, w, k, hp)
            return st, (m["loss"], td)

        state, (loss, td) = jax.lax.scan(body, state, jax.random.split(jax.random.key(5), 2))
        return state, loss, td[-1]

    sep = [jax.jit(run)(ls, hp) for hp in (hp_a, hp_b)]
    both = jax.jit(jax.vmap(run, in_axes=(None, 0)))(ls, stack_hyperparams(hp_a, hp_b))
    for i in range(2):
        np.testing.assert_allclose(np.array(both[1][i]), np.array(sep[i][1]), rtol=1e-5)
        np.testing.assert_allclose(np.array(both[2][i]), np.array(sep[i][2]), rtol=1e-5, atol=1e-6)
        for x, y in zip(
            jax.tree.leaves(both[0].target_params),
            jax.tree.leaves(sep[i][0].target_params),
            strict=True,
        ):
            np.testing.assert_allclose(np.array(x[i]), np.array(y), rtol=1e-5, atol=1e-6)
    assert float(sep[0][1][0]) != float(sep[1][1][0])
