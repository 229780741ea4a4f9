"""Agent networks, heads, noisy layers and heterogeneous teams (docs/algorithm.md §10 tests 4, 6,
25, 26)."""

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qrainbow_jax.heads import depth_to_space, dueling_combine
from qrainbow_jax.networks import (
    GRUAgent,
    MatmulConv,
    MLPAgent,
    PixelPath,
    QMapNet,
    StateEncoder,
    agent_inputs,
    unroll_gru,
)
from qrainbow_jax.noisy import NoisyDense
from qrainbow_jax.team import PAD_Q, TeamNetworks

KEY = jax.random.key(7)
MAP = (4, 8, 8, 3)  # [agents, S, S, C]: one shape for most map tests (shares eager compilations)
VEC = (4, 7)  # [agents, I]
_PARAMS = {}


def _init(module, x):
    """module.init(KEY, x), cached per (module, shape): initialisation dominates test time."""
    key = (repr(module), x.shape)
    if key not in _PARAMS:
        _PARAMS[key] = module.init(KEY, x)
    return _PARAMS[key]


def _normal(i: int, shape) -> jax.Array:
    """Test data from a per-call key (tests only)."""
    return jax.random.normal(jax.random.fold_in(KEY, i), shape)


def _intermediates(module, params, *args):
    """(output, sown "V" f32[..., K], sown "A" f32[..., A, K])."""
    out, st = module.apply(params, *args, mutable=["intermediates"])
    head = st["intermediates"]["head"]
    return out, head["V"][0], head["A"][0]


# --------------------------------------------------------------------------- shapes


def _shapes(module, *args):
    """Output shapes/dtypes of module.apply(module.init(KEY, *args), *args), without compiling."""
    params = jax.eval_shape(module.init, KEY, *args)
    return params, jax.eval_shape(module.apply, params, *args)


@pytest.mark.parametrize("size", [24, 48])
@pytest.mark.parametrize("channels", [1, 2])
def test_qmapnet_shapes(size, channels):
    obs = jax.ShapeDtypeStruct((2, 3, size, size, 5), jnp.float32)
    for nq in (None, 5):
        _, (q, feats) = _shapes(QMapNet(n_action_channels=channels, n_quantiles=nq), obs)
        tail = () if nq is None else (nq,)
        assert q.shape == (2, 3, channels * size * size, *tail) and q.dtype == jnp.float32
        assert feats.shape == (2, 3, 32)


def test_qmapnet_param_count_independent_of_size_and_bad_size_rejected():
    net = QMapNet(2)
    count = lambda s: sum(x.size for x in jax.tree.leaves(_shapes(net, jnp.zeros(s))[0]))  # noqa: E731
    assert count((24, 24, 5)) == count((48, 48, 5)) == 26881
    with pytest.raises(ValueError, match="divisible"):
        _shapes(net, jnp.zeros((26, 26, 5)))


@pytest.mark.parametrize("n_quantiles", [None, 3])
def test_pixel_path_writes_each_pixel_into_its_own_actions(n_quantiles):
    """Changing obs[i, j] moves exactly the actions c·S·S + i·S + j, every channel c."""
    s, c = 8, 2
    k = 1 if n_quantiles is None else n_quantiles
    path = PixelPath(c, hidden=6, k=k)
    obs, feats = jax.random.uniform(KEY, (s, s, 5)), jnp.ones(8)
    params = path.init(KEY, obs, feats)
    i, j = 5, 2
    delta = np.asarray(
        path.apply(params, obs.at[i, j].add(3.0), feats) - path.apply(params, obs, feats)
    )
    assert delta.shape == (c * s * s, k)
    changed = set(np.flatnonzero(np.abs(delta).sum(axis=-1) > 0))
    assert changed == {ch * s * s + i * s + j for ch in range(c)}


def test_pixel_path_changes_q_and_is_off_by_default():
    obs = jax.random.uniform(KEY, (2, 24, 24, 5))
    plain, fine = QMapNet(2), QMapNet(2, pixel_hidden=16)
    count = lambda n: sum(x.size for x in jax.tree.leaves(n.init(KEY, obs)))  # noqa: E731
    assert count(plain) == 26881 and count(fine) == 26881 + 5 * 16 + 32 * 16 + 16 + 16 * 2 + 2
    params = fine.init(KEY, obs)
    q_with, _ = fine.apply(params, obs)
    trunk = {"params": {k: v for k, v in params["params"].items() if k != "pixel"}}
    q_without, _ = plain.apply(trunk, obs)
    assert q_with.shape == q_without.shape == (2, 2 * 24 * 24)
    assert not np.allclose(q_with, q_without)


def test_depth_to_space_layout_matches_row_major_action_index():
    s, bl, c, k = 3, 4, 2, 2
    a = np.arange(s * s * bl * bl * c * k, dtype=np.float32).reshape(s, s, bl, bl, c, k)
    out = np.asarray(depth_to_space(jnp.asarray(a.reshape(s, s, -1)), bl, c, k))
    big = s * bl
    for ch in range(c):
        for i in range(big):
            for j in range(big):
                expect = a[i // bl, j // bl, i % bl, j % bl, ch]
                np.testing.assert_array_equal(out[ch * big * big + i * big + j], expect)


def test_mlp_gru_state_encoder_shapes():
    x = jnp.zeros((5, 4, 7))
    _, (q, f) = _shapes(MLPAgent(6, n_quantiles=3), x)
    assert q.shape == (5, 4, 6, 3) and f.shape == (5, 4, 64)
    gru = GRUAgent(6)
    _, (h, (q, f)) = _shapes(gru, gru.initial_hidden((5, 4)), x)
    assert h.shape == (5, 4, 64) and q.shape == (5, 4, 6) and f.shape == (5, 4, 64)
    assert _shapes(StateEncoder("map", 48), jnp.zeros((5, 40, 32, 6)))[1].shape == (5, 48)
    assert _shapes(StateEncoder("vector", None), x)[1].shape == x.shape
    assert _shapes(StateEncoder("vector", 16), x)[1].shape == (5, 4, 16)


def test_agent_inputs_one_hots():
    obs = jnp.ones((3, 2))
    x = agent_inputs(obs, jnp.arange(3), 3, jnp.array([-1, 0, 1]), 2)
    expect = np.array([[1, 1, 1, 0, 0, 0, 0], [1, 1, 0, 1, 0, 1, 0], [1, 1, 0, 0, 1, 0, 1]])
    np.testing.assert_array_equal(np.asarray(x), expect)
    with pytest.raises(ValueError, match="n_actions"):
        agent_inputs(obs, jnp.arange(3), 3, jnp.zeros(3, jnp.int32))


# --------------------------------------------------------------------------- GRU


def test_gru_scan_matches_steps_and_reset_zeroes_hidden():
    gru = GRUAgent(5, hidden_dim=16)
    xs = _normal(3, (6, 2, 8))
    resets = jnp.array([[1, 1], [0, 0], [0, 1], [0, 0], [1, 0], [0, 0]], bool)
    h0 = _normal(4, (2, 16))
    params = gru.init(KEY, h0, xs[0])
    h_t, (qs, feats) = jax.jit(lambda p, h, x, r: unroll_gru(gru, p, h, x, r))(
        params, h0, xs, resets
    )
    h = h0
    for t in range(6):
        h, (q, _) = gru.apply(params, h, xs[t], resets[t])
        np.testing.assert_allclose(qs[t], q, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(h_t, h, rtol=1e-5, atol=1e-6)
    _, (q_reset, _) = gru.apply(params, h0, xs[0], jnp.ones(2, bool))
    _, (q_zero, _) = gru.apply(params, jnp.zeros_like(h0), xs[0])
    np.testing.assert_allclose(q_reset, q_zero, rtol=1e-6)
    assert feats.shape == (6, 2, 16)


# --------------------------------------------------------------------------- dueling (test 4)


@pytest.mark.parametrize("n_quantiles", [None, 4])
@pytest.mark.parametrize("kind", ["map", "mlp"])
def test_dueling_mean_is_value_and_argmax_is_advantage_argmax(kind, n_quantiles):
    if kind == "map":
        net, x = QMapNet(2, n_quantiles=n_quantiles), _normal(5, MAP)
    else:
        net, x = MLPAgent(7, n_quantiles=n_quantiles), _normal(5, VEC)
    params = _init(net, x)
    (q, _), v, a = _intermediates(net, params, x)
    q_k = q if n_quantiles else q[..., None]  # [..., A, K]
    np.testing.assert_allclose(jnp.mean(q_k, axis=-2), v, atol=1e-5)
    np.testing.assert_array_equal(jnp.argmax(q_k, axis=-2), jnp.argmax(a, axis=-2))

    def shift_value_bias(path, p):
        name = jax.tree_util.keystr(path)
        return p + 3.0 if "['value']" in name and name.endswith("['bias']") else p

    shifted = jax.tree_util.tree_map_with_path(shift_value_bias, params)
    q2, _ = net.apply(shifted, x)
    np.testing.assert_allclose(q2 - q, 3.0 * jnp.ones_like(q), atol=1e-4)


def test_dueling_combine_mean_over_all_actions_and_off_switch():
    v, a = jnp.array([[2.0]]), jnp.array([[[1.0], [3.0], [8.0]]])
    np.testing.assert_allclose(dueling_combine(v, a)[0, :, 0], [-1.0, 1.0, 6.0])
    params = _init(MLPAgent(4, dueling=False), jnp.zeros(VEC))
    assert "value" not in params["params"]["head"]
    assert "value" not in _init(QMapNet(dueling=False), jnp.zeros(MAP))["params"]["head"]


# --------------------------------------------------------------------------- noisy (test 25)


def test_noisy_dense_init_and_determinism():
    layer = NoisyDense(6, sigma0=0.5)
    x = _normal(6, (4, 9))
    params = layer.init(KEY, x)["params"]
    np.testing.assert_allclose(params["sigma_kernel"], 0.5 / math.sqrt(9), rtol=1e-6)
    np.testing.assert_allclose(params["sigma_bias"], 0.5 / math.sqrt(9), rtol=1e-6)
    assert float(jnp.max(jnp.abs(params["mu_kernel"]))) <= 1 / 3 + 1e-6
    assert float(jnp.max(jnp.abs(params["mu_bias"]))) <= 1 / 3 + 1e-6
    var = {"params": params}
    det = layer.apply(var, x)
    np.testing.assert_allclose(det, x @ params["mu_kernel"] + params["mu_bias"], rtol=1e-5)
    k1, k2 = jax.random.split(jax.random.fold_in(KEY, 99))
    n1 = layer.apply(var, x, False, rngs={"noise": k1})
    n1b = layer.apply(var, x, False, rngs={"noise": k1})
    n2 = layer.apply(var, x, False, rngs={"noise": k2})
    np.testing.assert_array_equal(n1, n1b)
    assert float(jnp.max(jnp.abs(n1 - n2))) > 1e-3
    assert float(jnp.max(jnp.abs(n1 - det))) > 1e-3
    with pytest.raises(Exception, match="noise"):
        layer.apply(var, x, False)


@pytest.mark.parametrize("kind", ["map", "mlp"])
def test_noisy_network_modes(kind):
    if kind == "map":
        net, x = QMapNet(1, noisy=True), _normal(7, MAP)
    else:
        net, x = MLPAgent(5, noisy=True), _normal(7, VEC)
    params = _init(net, x)
    head = params["params"]["head"]
    assert "NoisyDense_0" in head["advantage"] and "NoisyDense_0" in head["value"]
    fan_in = head["advantage"]["NoisyDense_0"]["sigma_kernel"].shape[0]
    np.testing.assert_allclose(
        head["advantage"]["NoisyDense_0"]["sigma_kernel"], 0.5 / math.sqrt(fan_in), rtol=1e-6
    )
    q_det, _ = net.apply(params, x)
    q_det2, _ = net.apply(params, x, True, rngs={"noise": jax.random.key(3)})
    np.testing.assert_array_equal(q_det, q_det2)
    q_a, _ = net.apply(params, x, False, rngs={"noise": jax.random.key(3)})
    q_b, _ = net.apply(params, x, False, rngs={"noise": jax.random.key(3)})
    q_c, _ = net.apply(params, x, False, rngs={"noise": jax.random.key(4)})
    np.testing.assert_array_equal(q_a, q_b)
    assert float(jnp.max(jnp.abs(q_a - q_c))) > 1e-4


def test_noisy_team_gives_each_agent_its_own_noise():
    team = TeamNetworks((0, 0, 0, 0), (MLPAgent(5, noisy=True),))
    obs = jnp.broadcast_to(_normal(8, VEC[1:]), VEC)  # identical observations
    params = team.init(KEY, obs)
    det = team.apply(params, obs).q
    np.testing.assert_allclose(det[0], det[1])
    noisy_apply = jax.jit(lambda p, o, k: team.apply(p, o, key=k, deterministic=False).q)
    noisy = noisy_apply(params, obs, jax.random.key(5))
    assert float(jnp.max(jnp.abs(noisy[0] - noisy[1]))) > 1e-4
    again = noisy_apply(params, obs, jax.random.key(5))
    np.testing.assert_array_equal(noisy, again)
    with pytest.raises(ValueError, match="noise key"):
        team.apply(params, obs, deterministic=False)


# --------------------------------------------------------------------------- heterogeneous (6)


@functools.cache
def _hetero_team():
    """(team, obs [4, 8, 8, 3], params, jitted apply): agents 0, 2 have 1 channel, 1, 3 have 2."""
    team = TeamNetworks((0, 1, 0, 1), (QMapNet(1), QMapNet(2)))
    obs = _normal(9, MAP)
    return team, obs, jax.jit(team.init)(KEY, obs), jax.jit(team.apply)


def test_heterogeneous_padding_mask_and_argmax():
    team, obs, params, apply = _hetero_team()
    assert team.n_actions(params, (8, 8, 3)) == (64, 128)
    out = apply(params, obs)
    assert out.q.shape == (4, 128) and out.features.shape == (4, 32)
    n_real = np.array([64, 128, 64, 128])
    np.testing.assert_array_equal(np.asarray(out.action_mask).sum(1), n_real)
    np.testing.assert_array_equal(out.q[0, 64:], PAD_Q)
    for b in range(5):
        o = apply(params, _normal(20 + b, MAP) * 10)
        # even with only the LAST real action available, the argmax stays real
        avail = np.zeros((4, 128), bool)
        avail[np.arange(4), n_real - 1] = True
        assert np.all(np.asarray(jnp.argmax(o.q, axis=1)) < n_real)
        masked = jnp.where(avail, o.q, -1e10)
        np.testing.assert_array_equal(jnp.argmax(masked, axis=1), n_real - 1)


def test_heterogeneous_per_type_networks_get_only_their_agents():
    team, obs, params, apply = _hetero_team()
    out = apply(params, obs)
    for t, idx in ((0, [0, 2]), (1, [1, 3])):
        q, f = team.modules[t].apply(params[t], obs[np.array(idx)])
        np.testing.assert_allclose(out.q[np.array(idx), : q.shape[1]], q, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(out.features[np.array(idx)], f, rtol=1e-5, atol=1e-6)
    changed = obs.at[1].add(5.0).at[3].add(-5.0)
    out2 = apply(params, changed)
    np.testing.assert_array_equal(out2.q[np.array([0, 2])], out.q[np.array([0, 2])])
    assert float(jnp.max(jnp.abs(out2.q[1] - out.q[1]))) > 0


def test_team_vmap_jit_and_recurrent_team():
    team, obs, params, apply = _hetero_team()
    batch = jax.ShapeDtypeStruct((2, *obs.shape), obs.dtype)
    out = jax.eval_shape(jax.vmap(lambda o: team.apply(params, o)), batch)
    assert out.q.shape == (2, 4, 128) and out.action_mask.shape == (2, 4, 128)
    rteam = TeamNetworks((0, 1, 1), (GRUAgent(3, hidden_dim=8), GRUAgent(5, hidden_dim=8)))
    x = _normal(10, (3, 7))
    p = jax.jit(rteam.init)(KEY, x)
    fn = jax.jit(
        lambda p, x: rteam.apply(p, x, hidden=rteam.initial_hidden(), reset=jnp.ones(3, bool))
    )
    o = fn(p, x)
    assert o.q.shape == (3, 5) and o.hidden.shape == (3, 8)
    np.testing.assert_array_equal(o.q[0, 3:], PAD_Q)
    with pytest.raises(ValueError, match="every type"):
        TeamNetworks((0, 2), (MLPAgent(3), MLPAgent(3)))


def test_different_keys_give_different_params_under_vmap():
    team, obs, _, _ = _hetero_team()
    keys = jax.random.split(jax.random.key(11), 2)
    init = jax.jit(jax.vmap(team.init, in_axes=(0, None)))
    params = init(keys, obs)
    random_leaves = [x for x in jax.tree.leaves(params) if float(jnp.std(x[0])) > 0]
    assert len(random_leaves) >= 8  # every kernel (biases start at 0)
    for leaf in random_leaves:
        assert not np.allclose(leaf[0], leaf[1])
    same = init(jnp.stack([keys[0], keys[0]]), obs)
    for leaf in jax.tree.leaves(same):
        np.testing.assert_array_equal(leaf[0], leaf[1])


# --------------------------------------------------------------------------- timing


@pytest.mark.slow
def test_qmapnet_timing():
    """Forward and forward+backward of the default QMapNet, batch 32 × 4 agents × 24×24×5."""
    net = QMapNet(n_action_channels=2)
    x = _normal(12, (32, 4, 24, 24, 5))
    params = net.init(KEY, x)
    fwd = jax.jit(lambda p, o: net.apply(p, o)[0])
    grad = jax.jit(jax.grad(lambda p, o: jnp.mean(net.apply(p, o)[0] ** 2)))

    def best_ms(fn):
        jax.block_until_ready(fn(params, x))
        times = []
        for _ in range(5):
            start = time.perf_counter()
            for _ in range(20):
                out = fn(params, x)
            jax.block_until_ready(out)
            times.append((time.perf_counter() - start) / 20 * 1e3)
        return min(times)

    n_params = sum(p.size for p in jax.tree.leaves(params))
    t_fwd, t_bwd = best_ms(fwd), best_ms(grad)
    print(f"QMapNet params={n_params} fwd={t_fwd:.2f} ms fwd+bwd={t_bwd:.2f} ms")
    assert t_fwd < 50 and t_bwd < 200


@pytest.mark.parametrize(
    "shape, features, kernel, stride, padding",
    [
        ((24, 24, 5), 64, 4, 4, "VALID"),  # QMapNet's patch embedding
        ((6, 6, 32), 32, 3, 1, "SAME"),  # its trunk
        ((3, 6, 32), 32, 3, 2, "SAME"),  # the state encoder's strided conv
        ((7, 5, 3), 8, 3, 2, "SAME"),  # odd sizes: asymmetric SAME padding
        ((9, 8, 2), 4, 2, 3, "VALID"),  # stride > kernel
    ],
)
def test_matmul_conv_equals_flax_conv(shape, features, kernel, stride, padding):
    import flax.linen as nn

    x = jax.random.normal(jax.random.key(0), (2, 3, *shape))
    ref = nn.Conv(features, (kernel, kernel), strides=stride, padding=padding)
    mine = MatmulConv(features, (kernel, kernel), strides=stride, padding=padding)
    p_ref, p_mine = ref.init(jax.random.key(1), x), mine.init(jax.random.key(1), x)
    same = jax.tree.map(lambda a, b: np.array_equal(a, b), p_ref, p_mine)
    assert all(jax.tree.leaves(same)), "same parameter shapes and initial values"
    p_ref = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(jax.random.key(3), a.shape), p_ref)
    y_ref, y_mine = ref.apply(p_ref, x), mine.apply(p_ref, x)
    assert y_ref.shape == y_mine.shape
    np.testing.assert_allclose(y_mine, y_ref, rtol=1e-5, atol=1e-5)
    w = jax.random.normal(jax.random.key(4), y_ref.shape)
    gr = jax.grad(lambda p: (ref.apply(p, x) * w).sum())(p_ref)
    gm = jax.grad(lambda p: (mine.apply(p, x) * w).sum())(p_ref)
    for a, b in zip(jax.tree.leaves(gr), jax.tree.leaves(gm), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4)
    xla = MatmulConv(features, (kernel, kernel), strides=stride, padding=padding, impl="xla")
    np.testing.assert_allclose(xla.apply(p_ref, x), y_ref, rtol=1e-5, atol=1e-5)


def test_qmapnet_xla_forward_equals_matmul_forward():
    """The learner's no-gradient passes may run QMapNet on lax.conv: the same Q-maps."""
    x = jax.random.uniform(jax.random.key(0), (8, 4, 24, 24, 5))
    net = QMapNet(2)
    params = net.init(jax.random.key(1), x[0])
    q, f = jax.jit(net.apply)(params, x)
    team = TeamNetworks((0, 0, 0, 0), (net,)).with_conv_impl("xla")
    assert team.modules[0].conv_impl == "xla" and net.conv_impl == "matmul"
    q_x, f_x = jax.jit(team.modules[0].apply)(params, x)
    np.testing.assert_allclose(q_x, q, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(f_x, f, rtol=1e-5, atol=1e-5)


def test_xla_forward_under_a_vmap_over_parameter_sets():
    """impl="xla" under vmaps over seeds' parameters (one convolution per seed) and over maps
    only (shared parameters), nested as in the trainer: the same Q-maps as MatmulConv."""
    seeds = 3
    x = jax.random.uniform(jax.random.key(0), (seeds, 2, 4, 24, 24, 5))  # [seed, env, agent]
    net = QMapNet(2)
    params = jax.vmap(lambda k: net.init(k, x[0, 0]))(jax.random.split(jax.random.key(1), seeds))
    xla = net.clone(conv_impl="xla")

    def per_seed(module):
        def run(p, obs):  # the envs share the seed's parameters
            return jax.vmap(lambda o: module.apply(p, o))(obs)

        return jax.jit(jax.vmap(run))

    q, f = per_seed(net)(params, x)
    q_x, f_x = per_seed(xla)(params, x)
    np.testing.assert_allclose(q_x, q, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(f_x, f, rtol=1e-5, atol=1e-5)
    shared_maps = x[0, 0]  # the seeds' parameters on the same maps (the maps not batched)
    q_ref = jax.jit(jax.vmap(net.apply, in_axes=(0, None)))(params, shared_maps)[0]
    q_x = jax.jit(jax.vmap(xla.apply, in_axes=(0, None)))(params, shared_maps)[0]
    np.testing.assert_allclose(q_x, q_ref, rtol=1e-5, atol=1e-5)


def test_matmul_conv_rejects_unknown_padding():
    x = jnp.ones((1, 6, 6, 2))
    with pytest.raises(ValueError, match="'SAME' or 'VALID'.*'FULL'"):
        MatmulConv(4, (3, 3), padding="FULL").init(jax.random.key(0), x)
    with pytest.raises(ValueError, match="'matmul' or 'xla'.*'cuda'"):
        MatmulConv(4, (3, 3), impl="cuda").init(jax.random.key(0), x)
