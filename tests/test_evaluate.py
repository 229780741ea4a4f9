"""The evaluation harness: final counters of each episode under jit(vmap), table, recording.

A tiny fake environment with the grid world's contract (auto-reset, cumulative counters in
``info``) checks that the harness reads the step that *ends* the episode and not the state after
the auto-reset; one smoke test runs the real grid world.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from gridworld import evaluate


@struct.dataclass
class _Obs:
    decide: jax.Array
    action_mask: jax.Array


@struct.dataclass
class _State:
    t: jax.Array  # i32[] env steps so far
    limit: jax.Array  # i32[] the episode ends at this step
    delivered: jax.Array  # i32[]


class _FakeEnv:
    """Episode length 3..8 steps drawn at reset; each step delivers a cube on even steps."""

    n_robots = 2
    n_cubes = 10
    name = "fake"
    default_params = jnp.float32(0.25)  # sim seconds per step

    def _obs(self):
        return _Obs(jnp.ones(2, bool), jnp.ones((2, 4), bool))

    def reset(self, key, params):
        limit = jax.random.randint(key, (), 3, 9)
        return self._obs(), _State(jnp.int32(0), limit, jnp.int32(0))

    def step(self, key, state, actions, params):
        t = state.t + 1
        delivered = state.delivered + (t % 2 == 0)
        term = t >= state.limit
        info = {
            "clock_seconds": t.astype(jnp.float32) * params,
            "clock_primitive_steps": t * 3,
            "robot_collisions": t // 3,
            "obstacle_collisions": jnp.int32(0),
            "cubes_delivered": delivered,
            "decisions": 2 * t + jnp.sum(actions) * 0,
            "team_reward": jnp.float32(0.5),  # per step: the return is 0.5 per step
        }
        _, fresh = self.reset(key, params)
        new = jax.tree.map(lambda a, b: jnp.where(term, a, b), fresh, _State(t, state.limit, 0))
        new = new.replace(delivered=jnp.where(term, 0, delivered))
        return self._obs(), new, jnp.zeros(2), term, jnp.bool_(False), info


def _zero_policy(key, obs, state, env):
    return jnp.zeros(obs.decide.shape, jnp.int32)


def test_reads_the_final_step_of_each_episode():
    env = _FakeEnv()
    key = jax.random.key(3)
    res = evaluate.evaluate(env, _zero_policy, key, 7, policy_name="zero")
    keys = jax.random.split(key, 7)
    limits = np.array([int(env.reset(jax.random.split(k)[0], None)[1].limit) for k in keys])
    np.testing.assert_allclose(res.time_cost, 0.25 * limits)
    np.testing.assert_array_equal(res.decisions, 2 * limits)
    np.testing.assert_array_equal(res.cubes_delivered, limits // 2)
    np.testing.assert_array_equal(res.robot_collisions, limits // 3)
    np.testing.assert_allclose(res.ret, 0.5 * limits)  # summed over the episode's steps
    assert res.terminated.all() and not res.truncated.any() and not res.capped.any()
    mean, std = res.mean_std("time_cost")
    assert mean == pytest.approx(0.25 * limits.mean()) and std == pytest.approx(0.25 * limits.std())


def test_cap_flags_unfinished_episodes():
    res = evaluate.evaluate(_FakeEnv(), _zero_policy, jax.random.key(0), 4, max_macro_steps=2)
    assert res.capped.all() and not res.terminated.any()
    np.testing.assert_allclose(res.time_cost, 0.5)


def test_markdown_table_and_summary():
    res = evaluate.evaluate(
        _FakeEnv(), _zero_policy, jax.random.key(1), 5, scenario="s", policy_name="p"
    )
    table = evaluate.markdown_table([res, res])
    lines = table.splitlines()
    assert len(lines) == 4 and lines[0].startswith("| scenario | policy |")
    assert "| s | p | 5 |" in lines[2] and "/ 10" in lines[2] and "5/5" in lines[2]
    summary = res.summary()
    assert summary["episodes"] == 5 and set(summary["time_cost"]) == {"mean", "std"}


def test_rejects_zero_episodes():
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate.evaluate(_FakeEnv(), _zero_policy, jax.random.key(0), 0)


def test_record_episode_marks_the_end():
    rec = evaluate.record_episode(_FakeEnv(), _zero_policy, jax.random.key(2), n_macro_steps=12)
    assert rec["alive"].shape == (13,) and rec["decide"].shape == (13, 2)
    limit = int(rec["state"].limit[0])
    # Steps 1..limit belong to the first episode, the rest to the next one.
    assert rec["alive"][: limit + 1].all() and not rec["alive"][limit + 1 :].any()
    assert rec["info"]["decisions"][limit] == 2 * limit
    assert rec["state_valid"][:limit].all() and not rec["state_valid"][limit:].any()


def test_cli_rejects_bad_values(capsys):
    from experiments import evaluate_scripted as cli

    for argv, needle in (
        (["--scenario", "4X-Nowhere"], "4X-Nowhere"),
        (["--policy", "greedy"], "greedy"),
        (["--episodes", "0"], "--episodes"),
    ):
        with pytest.raises(SystemExit) as err:
            cli.main(argv)
        assert err.value.code == 2
        msg = capsys.readouterr().err
        assert needle in msg and ("allowed" in msg or "positive integer" in msg), msg


def test_cli_help(capsys):
    from experiments import evaluate_scripted as cli

    with pytest.raises(SystemExit) as err:
        cli.main(["--help"])
    assert err.value.code == 0 and "--scenario" in capsys.readouterr().out


@pytest.mark.slow
def test_real_env_smoke():
    import gridworld
    from gridworld import policies

    env = gridworld.make("4R-SmallEmpty")
    res = evaluate.evaluate(env, policies.scripted_policy, jax.random.key(0), 2, max_macro_steps=40)
    assert res.n_cubes == 10 and res.time_cost.shape == (2,)
    # the scripted rescue team marks every cube within 40 macro-steps (33 and 38 decisions)
    assert res.terminated.all() and not (res.truncated | res.capped).any()
    np.testing.assert_array_equal(res.cubes_delivered, 10)
    assert (res.time_cost > 0).all() and (res.decisions > 0).all()
    # five macro-steps are too few: both episodes are capped, with their counters so far
    key = jax.random.key(0)
    short = evaluate.evaluate(env, policies.scripted_policy, key, 2, max_macro_steps=5)
    assert short.capped.all() and not (short.terminated | short.truncated).any()
    assert (short.cubes_delivered < 10).all() and (short.time_cost < res.time_cost).all()


# ------------------------------------------------------------------ the trainer's evaluation


@struct.dataclass
class _AgentObs:
    local: jax.Array  # f32[N, 3]
    decide: jax.Array
    action_mask: jax.Array


class _FakeAgentEnv(_FakeEnv):
    """``_FakeEnv`` with the local observations a team network reads."""

    def _obs(self):
        return _AgentObs(jnp.zeros((2, 3)), jnp.ones(2, bool), jnp.ones((2, 4), bool))


def test_trainer_evaluation_keeps_each_episodes_last_counters_and_freezes_them():
    """``qrainbow_jax.evaluation.evaluate_policy`` (every final-evaluation number): each
    episode's counters are those of the step that ended it, although the env auto-resets and
    the loop runs on until the longest episode ends; a cap leaves the counters of its step."""
    from qrainbow_jax import evaluation
    from qrainbow_jax.networks import MLPAgent

    env, net = _FakeAgentEnv(), MLPAgent(4, hidden_dim=8)
    params = net.init(jax.random.key(0), jnp.zeros((2, 3)))
    key = jax.random.key(5)

    def run(n, max_steps):
        return jax.jit(
            lambda k: evaluation.evaluate_policy(
                k, params, env, env.default_params, net, n, 0.0, max_steps
            )
        )(key)

    res = run(6, 50)
    k_reset = jax.random.split(key)[0]
    limits = np.array([int(env.reset(k, None)[1].limit) for k in jax.random.split(k_reset, 6)])
    assert len(set(limits)) > 1  # episodes of different lengths: the early ones must freeze
    np.testing.assert_allclose(res.time_cost, 0.25 * limits)
    np.testing.assert_array_equal(res.cubes_delivered, limits // 2)
    np.testing.assert_array_equal(res.robot_collisions, limits // 3)
    np.testing.assert_array_equal(res.decisions, 2 * limits)
    np.testing.assert_allclose(res.ret, 0.5 * limits)
    assert np.asarray(res.terminated).all() and not np.asarray(res.capped).any()
    capped = run(6, 3)  # every episode lasts >= 3 steps: a cap of 3 ends only the 3-step ones
    np.testing.assert_array_equal(capped.capped, limits > 3)
    np.testing.assert_allclose(capped.time_cost, 0.25 * 3)
    summary = evaluation.summarise(res)
    assert summary["cubes_delivered"]["mean"] == pytest.approx(np.mean(limits // 2))
