"""API contract (docs/architecture.md §1): every scenario builds; reset and step under jit and
vmap keep shapes and dtypes; same key gives the same episode; random rollouts reach an episode
end with finite values. The full 16-scenario jit matrix is marked slow."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gridworld

FAST = ("4L-SmallEmpty",)  # the other 15 (mixed teams, dividers) run with -m slow
LONG = 800  # random-play steps: enough for an inactivity end (400 decisions) in both envs
INFO_KEYS = {
    "team_reward", "team_reward_discounted", "duration", "sim_steps", "macro_sim_steps",
    "clock_primitive_steps", "clock_sim_steps", "clock_seconds", "decisions", "cubes_delivered",
    "robot_collisions", "obstacle_collisions", "final_observation",
}  # fmt: skip


@functools.cache
def _env(name):
    return gridworld.make(name)


@functools.cache
def _rollout(env, n_envs: int, n_steps: int):
    """jit(vmap) reset + scan of random steps; returns the initial and final (obs, state) and
    the per-step outputs."""
    params = env.default_params
    reset = jax.vmap(env.reset, in_axes=(0, None))
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def body(carry, key):
        obs, state = carry
        k_a, k_s = jax.random.split(key)
        logits = jnp.where(obs.action_mask, 0.0, -jnp.inf)
        actions = jax.random.categorical(k_a, logits)
        obs, state, reward, term, trunc, info = step(
            jax.random.split(k_s, n_envs), state, actions, params
        )
        info = {k: v for k, v in info.items() if k != "final_observation"}
        return (obs, state), (reward, term, trunc, info, obs.decide)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        first = reset(jax.random.split(k0, n_envs), params)
        last, outs = jax.lax.scan(body, first, jax.random.split(k1, n_steps))
        return first, last, outs

    return run


def _spec(tree):
    return jax.tree.map(lambda x: (x.shape, x.dtype), tree)


@pytest.mark.slow  # ~28 s: builds the tables of all 16 scenarios (default run: 4L-SmallEmpty)
def test_all_scenarios_build_with_static_shapes():
    for name in gridworld.SCENARIOS:
        env = gridworld.make(name)
        s = env.map_size
        assert s == 24 and env.n_actions == 2 * s * s and env.n_robots == 4
        assert env.n_obs_channels == (4 if name.startswith("4R") else 5)
        assert env.n_action_channels == tuple(1 if t == "pushing" else 2 for t in env.robot_types)
        assert env.state_shape[:2] == ((12, 24) if "Small" in name else (24, 24))


def test_composed_scenario_names():
    assert gridworld.parse_scenario("4L-LargeDoors") == (("lifting",) * 4, "LargeDoors")
    team, layout = gridworld.parse_scenario("1L2P1T-SmallDivider")
    assert team == ("lifting", "pushing", "pushing", "throwing") and layout == "SmallDivider"
    env = gridworld.make("1L-SmallEmpty")
    assert env.n_robots == 1 and env.robot_types == ("lifting",)


def test_bad_names_and_parameters_raise():
    for bad in ("4L-Nowhere", "4X-SmallEmpty", "0L-SmallEmpty", "4L", "SmallEmpty"):
        with pytest.raises(ValueError, match="paper's 4L-SmallEmpty.*such as '1L-SmallEmpty'"):
            gridworld.make(bad)
    with pytest.raises(ValueError, match="cannot be mixed"):
        gridworld.make("1R1L-SmallEmpty")
    with pytest.raises(ValueError, match="LargeDoors"):
        gridworld.make_custom("Nowhere", ("lifting",))
    with pytest.raises(ValueError, match="pushing"):
        gridworld.make_custom("SmallEmpty", ("flying",))
    with pytest.raises(ValueError, match="gamma_primitive"):
        gridworld.make("4L-SmallEmpty", colour="red")
    with pytest.raises(ValueError, match="cells_per_metre"):
        gridworld.make("4L-SmallEmpty", cells_per_metre=2.5)
    with pytest.raises(ValueError, match=r"robot_penalty must be a finite number >= 0, got -1"):
        gridworld.make("4L-SmallEmpty", robot_penalty=-1)
    env = gridworld.make("4L-SmallEmpty", robot_penalty=0.25)
    assert float(env.default_params.robot_penalty) == 0.25
    assert float(env.default_params.obstacle_penalty) == 0.25  # the reference's default


def _check_scenario(name, n_steps=6):
    env = _env(name)
    n, s, c = env.n_robots, env.map_size, env.n_obs_channels
    run = _rollout(env, 2, n_steps)
    (obs0, state0), (obs1, state1), (reward, term, trunc, info, decide) = run(jax.random.key(0))
    assert _spec(state0) == _spec(state1) and _spec(obs0) == _spec(obs1)
    assert obs1.local.shape == (2, n, s, s, c) and obs1.local.dtype == jnp.float32
    assert obs1.state.shape == (2, *env.state_shape)
    assert obs1.action_mask.shape == (2, n, env.n_actions) and obs1.decide.dtype == jnp.bool_
    assert bool(obs0.decide.all())
    kept = obs1.kept_action
    assert kept.shape == (2, n) and kept.dtype == jnp.int32
    # a legal action of the robot's own map (pushing robots have no end-effector channel)
    assert bool(jnp.take_along_axis(obs1.action_mask, kept[..., None], axis=-1).all())
    assert reward.shape == (n_steps, 2, n) and term.shape == (n_steps, 2)
    assert info["duration"].dtype == jnp.int32 and bool((info["duration"] >= 1).all())
    assert set(info) | {"final_observation"} == INFO_KEYS
    assert bool(decide.any(axis=-1).all())  # every step hands a decision to some robot
    for leaf in jax.tree.leaves((obs1, reward, info)):
        assert bool(jnp.isfinite(leaf).all())
    return env, run


@pytest.mark.parametrize("name", FAST)
def test_jit_vmap_contract(name):
    _check_scenario(name, LONG if name == "4L-SmallEmpty" else 6)


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in gridworld.SCENARIOS if n not in FAST])
def test_jit_vmap_contract_all(name):
    _check_scenario(name)


def test_same_key_same_episode_and_random_rollout_ends():
    run = _rollout(_env("4L-SmallEmpty"), 2, LONG)
    a = run(jax.random.key(7))
    b = run(jax.random.key(7))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    _, _, (reward, term, trunc, info, _) = a
    assert bool((term | trunc).any(axis=0).all())  # both envs reached an episode end
    assert bool(jnp.isfinite(reward).all()) and bool(jnp.isfinite(info["team_reward"]).all())
    c = run(jax.random.key(8))
    assert not np.array_equal(np.asarray(c[1][1].pos), np.asarray(a[1][1].pos))


@pytest.mark.slow  # ~38 s cold: its own env compile; step_batch is not used by the trainer
def test_batched_step_optimistic_reset():
    """env.step_batch: one reset candidate for 3 envs; ended envs restart (every robot decides,
    counters at 0), the others keep their observation as final_observation."""
    env = _env("4L-SmallEmpty")
    params, n_envs = env.default_params, 3

    def body(carry, key):
        obs, state = carry
        k_a, k_s = jax.random.split(key)
        actions = jax.random.categorical(k_a, jnp.where(obs.action_mask, 0.0, -jnp.inf))
        obs, state, reward, term, trunc, info = env.step_batch(
            k_s, state, actions, params, n_reset=1
        )
        fin = info["final_observation"]
        kept = jnp.all(fin.local == obs.local, axis=(1, 2, 3, 4))
        return (obs, state), (term | trunc, kept, obs.decide.all(-1), state.decisions, reward)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        first = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k0, n_envs), params)
        return jax.lax.scan(body, first, jax.random.split(k1, LONG))[1]

    done, kept, all_decide, decisions, reward = run(jax.random.key(3))
    assert bool(done.any(axis=0).all())  # every env reached an episode end
    assert bool(all_decide[done].all()) and bool((decisions[done] == 0).all())
    assert bool(kept[~done].all())
    assert bool(jnp.isfinite(reward).all())
