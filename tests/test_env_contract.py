"""Every environment of the package meets one contract (docs/architecture.md).

``reset(key, params) -> (obs, state)``; ``step(key, state, actions, params) -> (obs, state,
reward f32[N], terminated bool[], truncated bool[], info)`` with auto-reset and
``info["final_observation"]``; ``step_env`` the same without the reset; ``default_params``;
``obs.action_mask`` bool[N, A]; everything jit-able.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest


def _grid():
    import gridworld

    return gridworld.make("4L-SmallEmpty", cells_per_metre=8)


def _smax():
    from qrainbow_jax.smax import make_env

    return make_env("3m")


ENVS = {"gridworld": _grid, "smax": _smax}


def _random_actions(key, mask):
    """A uniformly random available action per agent."""
    return jax.random.categorical(key, jnp.where(mask, 0.0, -jnp.inf)).astype(jnp.int32)


@pytest.mark.parametrize("name", list(ENVS))
def test_every_environment_meets_the_contract(name):
    """Signatures, shapes and dtypes, traced without compiling (``jax.eval_shape``)."""
    env = ENVS[name]()
    params = env.default_params
    key = jax.random.key(0)
    obs, state = jax.eval_shape(env.reset, key, params)
    n, a = obs.action_mask.shape
    assert obs.action_mask.dtype == jnp.bool_
    actions = jax.ShapeDtypeStruct((n,), jnp.int32)
    for fn, resets in ((env.step, True), (env.step_env, False)):
        out = jax.eval_shape(fn, key, state, actions, params)
        assert len(out) == 6
        obs2, state2, reward, terminated, truncated, info = out
        assert jax.tree.structure(obs2) == jax.tree.structure(obs)
        assert jax.tree.structure(state2) == jax.tree.structure(state)
        assert reward.shape == (n,) and reward.dtype == jnp.float32
        assert terminated.shape == truncated.shape == () and terminated.dtype == jnp.bool_
        assert isinstance(info, dict) and ("final_observation" in info) == resets
        if resets:
            assert jax.tree.structure(info["final_observation"]) == jax.tree.structure(obs)


def test_smax_auto_resets_where_an_episode_ends_and_step_env_does_not():
    """Random play on 3m past the end of 4 episodes (each ends within its 100 steps)."""
    env = _smax()

    def run(step):
        def body(carry, key):
            obs, state = carry
            k_a, k_s = jax.random.split(key)
            actions = _random_actions(k_a, obs.action_mask)
            obs, state, _, term, trunc, info = step(k_s, state, actions)
            final = info.get("final_observation", obs)
            return (obs, state), (term | trunc, obs.state, final.state)

        def episode(key):
            carry = env.reset(key)
            return jax.lax.scan(body, carry, jax.random.split(key, env.episode_limit + 5))[1]

        return jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(3), 4))

    done, states, finals = (np.asarray(x) for x in run(env.step))
    first = done.argmax(axis=1)
    assert done.any(axis=1).all()
    for e, t in enumerate(first):  # the step after an end belongs to a fresh episode
        assert not np.array_equal(states[e, t], finals[e, t]) and not done[e, t + 1]
    done_env, _, _ = (np.asarray(x) for x in run(env.step_env))
    for e, t in enumerate(done_env.argmax(axis=1)):  # without the reset an end stays an end
        assert done_env[e, t:].all()
