"""Learning tests: tiny cooperative games with known optima, learned with the real update.

Data are uniform-exploration datasets (every joint action equally often), trained full-batch;
the greedy decentralised policy is then rolled out. With uniform data the fixed point of each
value factorisation is a least-squares projection, so which optimum each mixer reaches is
predictable, and asserted:

1. QMIX's two-step game (Rashid et al. 2018, §6.1). State 1: agent 0's action picks the next
   state (A → 2A, B → 2B); 2A pays 7 for every joint action; 2B pays [[0, 1], [1, 8]]; γ = 0.99.
   The optimum 8 needs Q_tot(2B, B, B) > 7. Within one state Qatten is c(s) + Σ k_i(s) Q_i, an
   additive function like VDN's, whose least-squares fit of 2B gives Q_tot(B, B) = 4.5 + 4.5 − 2.5
   = 6.5 < 7: **VDN, Qatten and IQL reach 7; QMIX (monotone but nonlinear) reaches 8.**

2. A macro-action game with different durations where the asynchronous target is needed.
   Agent 0's macro-actions last 2 primitive steps, agent 1's last 4, so the joint transitions are
   t0 → t2 (agent 1 undone) → t4 (terminal). Agent 1 picks S (pays c = 1.5 at once) or R (pays 5
   at t2 iff agent 0 then picks action 1); γ = 0.9 per primitive step. The optimum is R with agent
   0 → 1: 0.9² · 5 = 4.05 > 1.5. The Mac-JERT target holds agent 1's running action at t2 and
   every learner (IQL, VDN, QMIX, Qatten) finds R. The synchronous target (every agent free at
   t2, i.e. ``done_next`` ≡ 1) bootstraps agent 1 from max_m Q_1, so S and R get the same
   bootstrap and S wins by c: **every mixer then picks S (1.5)**.

Observations: agents see [one-hot position (3), one-hot agent id (2)]; the mixer's state is
[one-hot position (3), 0, 0]. The state does NOT reveal agent 1's running macro-action (if it
did, QMIX and Qatten could recover it through c(s) and k_i(s) and the synchronous target would
no longer fail), so the only carrier of that information at t2 is the held action in the
Mac-JERT target. Both games share
shapes (2 agents × 2 actions, 16 records, the two-step game padded with mask 0) so one compiled
update per mixer trains all datasets and seeds under vmap.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qrainbow_jax import acting
from qrainbow_jax.config import preset
from qrainbow_jax.learner import HyperParams, build_mixer, init_learner, update
from qrainbow_jax.networks import MLPAgent
from qrainbow_jax.types import MacTransition

N_REC = 16
GAMMA_TWO_STEP = 0.99
GAMMA_MACRO = 0.9
C_SAFE = 1.5


def _obs(pos):
    return np.stack([np.r_[np.eye(3)[pos[i]], np.eye(2)[i]] for i in range(2)]).astype(np.float32)


def _state(pos):
    return np.r_[np.eye(3)[pos], np.zeros(2)].astype(np.float32)


def _rec(obs, state, act, rc, dur, terminal, done_next, next_obs, next_state, mask=1.0):
    return dict(
        obs=obs,
        state=state,
        act=np.asarray(act, np.int32),
        decide=np.ones(2, bool),
        rc=np.float32(rc),
        dur=np.int32(dur),
        terminal=np.bool_(terminal),
        done_next=np.asarray(done_next, bool),
        avail_next=np.ones((2, 2), bool),
        next_obs=next_obs,
        next_state=next_state,
        mask=np.float32(mask),
    )


def _stack(recs):
    return MacTransition(**{k: jnp.asarray(np.stack([r[k] for r in recs])) for k in recs[0]})


TWO_STEP_PAYOFF = {1: np.full((2, 2), 7.0), 2: np.array([[0.0, 1.0], [1.0, 8.0]])}


def two_step_dataset():
    recs = []
    for a0 in range(2):
        for a1 in range(2):
            nxt = 1 + a0  # position 1 = 2A, 2 = 2B
            recs.append(_rec(_obs([0, 0]), _state(0), [a0, a1], 0.0, 1, False, [1, 1],
                             _obs([nxt, nxt]), _state(nxt)))  # fmt: skip
    for pos in (1, 2):
        for a0 in range(2):
            for a1 in range(2):
                r = TWO_STEP_PAYOFF[pos][a0, a1]
                recs.append(_rec(_obs([pos, pos]), _state(pos), [a0, a1], r, 1, True, [1, 1],
                                 _obs([pos, pos]), _state(pos)))  # fmt: skip
    pad = dict(recs[-1], mask=np.float32(0.0))
    return _stack(recs + [pad] * (N_REC - len(recs)))


def macro_dataset(synchronous_target=False):
    """Agent 0 = fast (2 primitive steps), agent 1 = slow (4); positions 0 = t0, 1 = t2."""
    recs = []
    for m1 in range(2):  # 0 = S, 1 = R
        for a0_t0 in range(2):
            for a0_t2 in range(2):
                rc0 = C_SAFE if m1 == 0 else 0.0
                done0 = [1, 1] if synchronous_target else [1, 0]
                recs.append(_rec(_obs([0, 0]), _state(0), [a0_t0, m1], rc0, 2, False, done0,
                                 _obs([1, 1]), _state(1)))  # fmt: skip
                rc1 = 5.0 if (m1 == 1 and a0_t2 == 1) else 0.0
                recs.append(_rec(_obs([1, 1]), _state(1), [a0_t2, m1], rc1, 2, True, [1, 1],
                                 _obs([1, 1]), _state(1)))  # fmt: skip
    return _stack(recs)


def _config(mixer):
    return preset(
        "qrainbow",
        mixer__kind=mixer,
        dueling=False,
        per=False,
        optimiser="adam",
        lr=3e-3,
        momentum=0.0,
        weight_decay=0.0,
        grad_clip=10.0,
        target_period=10,
        gamma=GAMMA_MACRO,
    )


AGENT = MLPAgent(2, hidden_dim=32, dueling=False)


def train(mixer, datasets, gammas, seeds, n_updates):
    """vmap over (dataset, gamma, seed) rows; returns the final agent params per row."""
    cfg = _config(mixer)
    mixer_mod = build_mixer(cfg, 2)
    hp0 = HyperParams.from_config(cfg)

    def run(batch, gamma, key):
        k_init, k_upd = jax.random.split(key)
        ls = init_learner(k_init, cfg, AGENT, mixer_mod, batch)
        hp = hp0.replace(gamma=gamma)
        w = jnp.ones((N_REC,))

        def body(ls, k):
            ls, m, _ = update(ls, batch, w, k, hp)
            return ls, m["td_loss"]

        ls, curve = jax.lax.scan(body, ls, jax.random.split(k_upd, n_updates))
        return ls.params["agents"], curve[-1]

    return jax.jit(jax.vmap(run))(datasets, gammas, seeds)


def greedy(params, pos):
    return np.array(
        acting.greedy_actions(AGENT, params, jnp.asarray(_obs([pos, pos])), jnp.ones((2, 2), bool))
    )


def two_step_return(params):
    a = greedy(params, 0)
    nxt = 1 + int(a[0])
    b = greedy(params, nxt)
    return TWO_STEP_PAYOFF[nxt][b[0], b[1]]


def macro_return(params):
    m1 = int(greedy(params, 0)[1])
    a0_t2 = int(greedy(params, 1)[0])
    if m1 == 0:
        return C_SAFE
    return GAMMA_MACRO**2 * (5.0 if a0_t2 == 1 else 0.0)


EXPECTED_TWO_STEP = {"qmix": 8.0, "vdn": 7.0, "qatten": 7.0, "none": 7.0}
OPTIMUM_MACRO = GAMMA_MACRO**2 * 5.0


def _run(mixer, n_seeds, n_updates):
    rows = [two_step_dataset(), macro_dataset(False), macro_dataset(True)]
    gam = [GAMMA_TWO_STEP, GAMMA_MACRO, GAMMA_MACRO]
    data = jax.tree.map(lambda *x: jnp.stack(x), *[r for r in rows for _ in range(n_seeds)])
    gammas = jnp.asarray([g for g in gam for _ in range(n_seeds)], jnp.float32)
    seeds = jax.random.split(jax.random.key(17), 3 * n_seeds)
    params, final_loss = train(mixer, data, gammas, seeds, n_updates)
    per_row = [jax.tree.map(lambda x, i=i: x[i], params) for i in range(3 * n_seeds)]
    two = [two_step_return(p) for p in per_row[:n_seeds]]
    mac = [macro_return(p) for p in per_row[n_seeds : 2 * n_seeds]]
    syn = [macro_return(p) for p in per_row[2 * n_seeds :]]
    return two, mac, syn, np.asarray(final_loss)


@pytest.mark.parametrize("mixer", ["qmix", "vdn", "qatten", "none"])
def test_each_mixer_reaches_its_optimum(mixer):
    two, mac, syn, _ = _run(mixer, n_seeds=2, n_updates=600)
    assert two == [EXPECTED_TWO_STEP[mixer]] * 2, (mixer, two)
    np.testing.assert_allclose(mac, OPTIMUM_MACRO, err_msg=f"{mixer} async macro game")
    np.testing.assert_allclose(syn, C_SAFE, err_msg=f"{mixer} synchronous target must fail")


@pytest.mark.slow
@pytest.mark.parametrize("mixer", ["qmix", "vdn", "qatten", "none"])
def test_each_mixer_reaches_its_optimum_many_seeds(mixer):
    two, mac, syn, _ = _run(mixer, n_seeds=8, n_updates=3000)
    assert two == [EXPECTED_TWO_STEP[mixer]] * 8, (mixer, two)
    np.testing.assert_allclose(mac, OPTIMUM_MACRO)
    np.testing.assert_allclose(syn, C_SAFE)
