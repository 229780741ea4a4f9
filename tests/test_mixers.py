"""Mixers: monotonicity, Qatten math, IGM, regulariser, quantiles (docs/algorithm.md §10 tests
1–3, 5, 26)."""

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qrainbow_jax.mixers import MIXER_KINDS, make_mixer, mix_linear
from qrainbow_jax.networks import MLPAgent
from qrainbow_jax.team import TeamNetworks

KEY = jax.random.key(3)
N, U, D, B = 3, 5, 10, 64  # agents, key-feature size, vector-state size, batch


def _normal(i: int, shape) -> jax.Array:
    """Test data from a per-call key (tests only)."""
    return jax.random.normal(jax.random.fold_in(KEY, i), shape)


@functools.cache
def _setup(kind, seed=0, state_kind="vector", **dims):
    """(mixer, params, qs f32[B, N], state, features f32[B, N, U]), cached: init is the slow part.

    One batch size B for every test, so eager-mode op compilations are shared between tests.
    """
    mixer = make_mixer(kind, n_agents=N, state_kind=state_kind, **dims)
    shape = (B, D) if state_kind == "vector" else (B, 16, 16, 3)
    qs = _normal(seed, (B, N))
    state, feats = _normal(seed + 1, shape), _normal(seed + 2, (B, N, U))
    params = mixer.init(jax.random.fold_in(KEY, 100 + seed), qs, state, feats)
    return mixer, params, qs, state, feats


# --------------------------------------------------------------------------- interface


def test_output_shapes_and_aux():
    for kind in MIXER_KINDS:
        mixer, params, qs, state, feats = _setup(kind)
        q_tot, aux = mixer.apply(params, qs, state, feats)
        assert q_tot.shape == ((B, N) if kind == "none" else (B,))
        assert aux["attend_reg"].shape == (B,)
        if kind != "qmix":
            assert aux["weights"].shape == (B, N) and aux["bias"].shape == (B,)
    _, aux = _setup("qatten")[0].apply(*_setup("qatten")[1:])
    for name, shape in [("logits", (B, 4, N)), ("lambdas", (B, 4, N)), ("head_weights", (B, 4))]:
        assert aux[name].shape == shape
    mixer, params, qs, state, feats = _setup("none")
    np.testing.assert_array_equal(mixer.apply(params, qs, state)[0], qs)
    mixer, params, qs, state, feats = _setup("vdn")
    np.testing.assert_allclose(mixer.apply(params, qs, state)[0], qs.sum(1), rtol=1e-6)


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="qatten"):
        make_mixer("qtran", n_agents=3)
    mixer, params, qs, state, _ = _setup("qatten")
    with pytest.raises(ValueError, match="agent_features"):
        mixer.apply(params, qs, state)
    mixer, params, qs, state, feats = _setup("qmix")
    with pytest.raises(ValueError, match="quantiles"):
        mixer.apply(params, jnp.ones((B, N, 5)), state, feats)


def test_map_state_encoder_and_jit():
    mixer, params, qs, state, feats = _setup("qatten", state_kind="map", state_embed_dim=24)
    assert "state_encoder" in params["params"]
    q_tot, _ = jax.jit(mixer.apply)(params, qs, state, feats)
    assert q_tot.shape == (B,) and bool(jnp.all(jnp.isfinite(q_tot)))


def test_different_keys_give_different_params_under_vmap():
    mixer, _, qs, state, feats = _setup("qatten")
    keys = jax.random.split(jax.random.key(1), 2)
    params = jax.jit(jax.vmap(mixer.init, in_axes=(0, None, None, None)))(keys, qs, state, feats)
    random_leaves = [x for x in jax.tree.leaves(params) if float(jnp.std(x[0])) > 0]
    assert len(random_leaves) >= 5
    for leaf in random_leaves:
        assert not np.allclose(leaf[0], leaf[1])


# --------------------------------------------------------------------------- test 1


@pytest.mark.parametrize("kind", ["vdn", "qmix", "qatten"])
@pytest.mark.parametrize("state_kind", ["vector", "map"])
def test_monotone_in_every_agent_q(kind, state_kind):
    for seed in range(3):
        mixer, params, qs, state, feats = _setup(kind, seed * 10, state_kind)
        qs = qs * 5.0
        q_sum = lambda q, m=mixer, p=params, s=state, f=feats: jnp.sum(m.apply(p, q, s, f)[0])  # noqa: E731
        assert float(jnp.min(jax.grad(q_sum)(qs))) >= 0.0


# --------------------------------------------------------------------------- test 2


def test_qatten_is_linear_with_weights_k():
    mixer, params, qs, state, feats = _setup("qatten")
    q_tot, aux = mixer.apply(params, qs, state, feats)
    for i in range(N):
        delta = 0.7
        q2, _ = mixer.apply(params, qs.at[:, i].add(delta), state, feats)
        np.testing.assert_allclose(q2 - q_tot, aux["weights"][:, i] * delta, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(aux["lambdas"].sum(-1), 1.0, rtol=1e-6)
    assert float(aux["lambdas"].min()) >= 0 and float(aux["head_weights"].min()) >= 0
    np.testing.assert_allclose(
        aux["weights"], jnp.einsum("bh,bhn->bn", aux["head_weights"], aux["lambdas"]), rtol=1e-6
    )
    np.testing.assert_allclose(q_tot, mix_linear(aux["weights"], aux["bias"], qs), rtol=1e-5)


def test_qatten_switches_weighted_head_and_state_bias():
    mixer, params, qs, state, feats = _setup("qatten", weighted_head=False)
    _, aux = mixer.apply(params, qs, state, feats)
    np.testing.assert_allclose(aux["weights"].sum(-1), 4.0, rtol=1e-6)
    assert "head_w_0" not in params["params"]
    mixer, params, qs, state, feats = _setup("qatten", state_bias=False)
    q0, aux = mixer.apply(params, jnp.zeros_like(qs), state, feats)
    np.testing.assert_array_equal(q0, 0.0)
    np.testing.assert_array_equal(aux["bias"], 0.0)


def test_qatten_head_init_sum_starts_like_vdn():
    """head_init="sum": the head-weight bias starts at N/H, so Σ_i k_i = N when the hypernet's
    last kernel is zero, and the mean k_i is near 1 at a real init on map states (the "plain"
    init gives small k_i there: the agents barely enter Q_tot)."""
    for init, target in (("sum", N / 4), ("plain", 0.0)):
        mixer, params, qs, state, feats = _setup("qatten", head_init=init)
        np.testing.assert_allclose(params["params"]["head_w_1"]["bias"], target)
        flat = jax.tree_util.tree_map_with_path(
            lambda path, x: (
                jnp.zeros_like(x) if "head_w_1" in str(path) and "kernel" in str(path) else x
            ),
            params,
        )
        _, aux = mixer.apply(flat, qs, state, feats)
        np.testing.assert_allclose(aux["weights"].sum(-1), N * (init == "sum"), atol=1e-5)
    maps = jax.random.uniform(jax.random.fold_in(KEY, 7), (B, 12, 24, 5))
    k = {}
    for init in ("sum", "plain"):
        mixer = make_mixer("qatten", n_agents=N, state_kind="map", head_init=init)
        params = mixer.init(
            jax.random.fold_in(KEY, 8), _normal(0, (B, N)), maps, _normal(2, (B, N, U))
        )
        k[init] = float(
            mixer.apply(params, _normal(0, (B, N)), maps, _normal(2, (B, N, U)))[1][
                "weights"
            ].mean()
        )
    assert abs(k["sum"] - 1.0) < 0.2 and k["plain"] < 0.5, k


def test_qatten_matches_hand_written_reference():
    """Eq. 5 / docs/algorithm.md §3.2 recomputed from the raw parameters with numpy."""
    mixer, params, qs, state, feats = _setup("qatten")
    p = jax.tree.map(np.asarray, params["params"])
    s, u, q = np.asarray(state), np.asarray(feats), np.asarray(qs)
    relu = lambda x: np.maximum(x, 0)  # noqa: E731
    dense = lambda x, name: x @ p[name]["kernel"] + p[name]["bias"]  # noqa: E731
    q_tot = np.zeros(B)
    for b in range(B):
        hidden = relu(dense(s[b], "query_0")).reshape(4, 64)
        w_h = np.abs(dense(relu(dense(s[b], "head_w_0")), "head_w_1"))
        c = dense(relu(dense(s[b], "state_bias_0")), "state_bias_1")[0]
        total = c
        for h in range(4):
            query = hidden[h] @ p["query_1"][h]  # no bias
            keys = u[b] @ p["key"][h]  # [N, d], no bias
            logits = keys @ query
            lam = np.exp(logits / math.sqrt(32) - np.max(logits / math.sqrt(32)))
            lam /= lam.sum()
            total += w_h[h] * np.dot(lam, q[b])
        q_tot[b] = total
    np.testing.assert_allclose(mixer.apply(params, qs, state, feats)[0], q_tot, rtol=1e-4)


def test_qatten_features_are_stop_gradient_and_mask_dead():
    mixer, params, qs, state, feats = _setup("qatten")
    g = jax.grad(lambda f: jnp.sum(mixer.apply(params, qs, state, f)[0]))(feats)
    np.testing.assert_array_equal(g, 0.0)
    alive = jnp.array([[True, False, True]] * B)
    _, aux = mixer.apply(params, qs, state, feats, alive)
    np.testing.assert_allclose(aux["lambdas"][:, :, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(aux["lambdas"].sum(-1), 1.0, rtol=1e-6)


# --------------------------------------------------------------------------- test 5


def test_attention_regulariser_uses_unscaled_logits_and_entropy_bound():
    mixer, params, qs, state, feats = _setup("qatten")
    _, aux = mixer.apply(params, qs * 0, state, feats * 4.0)
    logits = aux["logits"]
    np.testing.assert_allclose(
        aux["lambdas"], jax.nn.softmax(logits / math.sqrt(32), axis=-1), rtol=1e-5
    )
    np.testing.assert_allclose(
        aux["attend_reg"], jnp.sum(jnp.mean(logits**2, axis=-1), axis=-1), rtol=1e-5
    )
    assert float(jnp.max(aux["entropy"])) <= math.log(N) + 1e-5
    assert float(jnp.min(aux["entropy"])) >= 0.0
    lam = aux["lambdas"]
    np.testing.assert_allclose(aux["entropy"], -jnp.sum(lam * jnp.log(lam), -1), rtol=1e-4)
    # that coefficient 0 removes it from the loss: tests/test_learner.py (attend_reg_coef)
    for kind in ("none", "vdn", "qmix"):
        mixer, params, qs, state, feats = _setup(kind)
        np.testing.assert_array_equal(mixer.apply(params, qs, state, feats)[1]["attend_reg"], 0)


# --------------------------------------------------------------------------- test 26


@pytest.mark.parametrize("kind", ["vdn", "qatten", "none"])
def test_quantile_mixing_mean_equals_expected_value_mixing(kind):
    mixer, params, _, state, feats = _setup(kind)
    theta = jnp.sort(_normal(9, (B, N, 7)), axis=-1)
    theta_tot, aux = mixer.apply(params, theta, state, feats)
    q_tot, _ = mixer.apply(params, theta.mean(-1), state, feats)
    np.testing.assert_allclose(theta_tot.mean(-1), q_tot, rtol=1e-5, atol=1e-6)
    if kind != "none":
        assert theta_tot.shape == (B, 7)
        assert bool(jnp.all(jnp.diff(theta_tot, axis=-1) >= -1e-6))  # comonotone: still sorted
        np.testing.assert_allclose(
            theta_tot,
            aux["bias"][:, None] + jnp.einsum("bn,bnk->bk", aux["weights"], theta),
            rtol=1e-5,
            atol=1e-6,
        )


# --------------------------------------------------------------------------- test 3 (IGM)


def _joint_argmax(mixer, params, q, avail, state, feats):
    """Brute-force argmax of Q_tot over the available joint actions. q f32[N, 4]."""
    joint = np.array(list(itertools.product(range(4), repeat=N)))  # [64, N]
    ok = np.all(np.asarray(avail)[np.arange(N), joint], axis=1)
    chosen = q[jnp.arange(N), joint]  # [64, N]
    st = jnp.broadcast_to(state, (64, *state.shape))
    ft = jnp.broadcast_to(feats, (64, *feats.shape))
    q_tot, _ = mixer.apply(params, chosen, st, ft)
    return joint[np.argmax(np.where(ok, np.asarray(q_tot), -np.inf))]


def _random_avail(seed):
    avail = np.array(jax.random.bernoulli(jax.random.fold_in(KEY, 500 + seed), 0.6, (N, 4)))
    avail[np.arange(N), np.arange(N) % 4] = True  # at least one available action each
    return avail


@pytest.mark.parametrize("kind", ["vdn", "qmix", "qatten"])
def test_igm_mixer_alone(kind):
    mixer, params, _, state, feats = _setup(kind)
    for seed in range(4):
        q, avail = _normal(40 + seed, (N, 4)) * 3, _random_avail(seed)
        greedy = np.argmax(np.where(avail, np.asarray(q), -np.inf), axis=1)
        np.testing.assert_array_equal(
            _joint_argmax(mixer, params, q, avail, state[0], feats[0]), greedy
        )


@pytest.mark.parametrize("kind", ["qmix", "qatten"])
def test_igm_agents_plus_mixer(kind):
    team = TeamNetworks((0, 1, 0), (MLPAgent(4, hidden_dim=16), MLPAgent(4, hidden_dim=16)))
    mixer = make_mixer(kind, n_agents=N)

    @jax.jit
    def build(key, obs, state):
        k1, k2 = jax.random.split(key)
        out = team.apply(team.init(k1, obs), obs)
        tile = lambda x: jnp.broadcast_to(x, (B, *x.shape))  # noqa: E731
        return out, mixer.init(k2, tile(out.q[:, 0]), tile(state), tile(out.features))

    for seed in range(3):
        obs, state = _normal(60 + seed, (N, 6)), _normal(70 + seed, (D,))
        out, params = build(jax.random.fold_in(KEY, 80 + seed), obs, state)
        avail = _random_avail(10 + seed) & np.asarray(out.action_mask)
        greedy = np.argmax(np.where(avail, np.asarray(out.q), -np.inf), axis=1)
        joint = _joint_argmax(mixer, params, out.q, avail, state, out.features)
        np.testing.assert_array_equal(joint, greedy)
