"""Baseline policies: legal actions under jit/vmap, the action mapping, and scripted ≫ random."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gridworld
from gridworld import evaluate, policies


@pytest.fixture(scope="module")
def env_lift():
    return gridworld.make("4L-SmallEmpty")


def _batch_reset(env, n, seed):
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.vmap(env.reset, in_axes=(0, None))(keys, env.default_params)


@pytest.mark.parametrize(
    "scenario, policy",
    [
        ("4L-SmallEmpty", policies.random_policy),
        ("4L-SmallEmpty", policies.scripted_policy),
        ("4P-SmallEmpty", policies.scripted_policy),
        # mixed team with throwers: one more env compile (~25 s cold), so behind -m slow
        pytest.param("2L2T-LargeEmpty", policies.scripted_policy, marks=pytest.mark.slow),
    ],
)
def test_actions_are_legal_under_jit_vmap(scenario, policy):
    env = gridworld.make(scenario)
    obs, state = _batch_reset(env, 3, 0)
    keys = jax.random.split(jax.random.key(1), 3)
    act = jax.jit(jax.vmap(lambda k, o, s: policy(k, o, s, env)))(keys, obs, state)
    assert act.shape == (3, env.n_robots) and act.dtype == jnp.int32
    legal = np.take_along_axis(np.asarray(obs.action_mask), np.asarray(act)[..., None], -1)
    assert legal.all()


def test_scripted_policy_jits_for_a_lone_pusher():
    """Regression: XLA:CPU failed to compile (LLVM IR translation) the gather in ``_dir8``
    fused into the egocentric-action arithmetic when the team was one pushing robot."""
    env = gridworld.make_custom("SmallEmpty", ("pushing",))
    obs, state = jax.jit(env.reset)(jax.random.key(0), env.default_params)
    act = jax.jit(lambda k, o, s: policies.scripted_policy(k, o, s, env))(
        jax.random.key(1), obs, state
    )
    assert act.shape == (1,) and bool(obs.action_mask[0, act[0]])


def test_random_policy_covers_the_mask():
    env = gridworld.make("4P-SmallEmpty")
    obs, state = jax.jit(env.reset)(jax.random.key(0), env.default_params)
    keys = jax.random.split(jax.random.key(1), 400)
    acts = jax.jit(jax.vmap(lambda k: policies.random_policy(k, obs, state, env)))(keys)
    s2 = env.map_size**2
    assert int(acts.max()) < s2  # pushing robots: channel 0 only
    assert len(np.unique(np.asarray(acts))) > 300  # spread over the map


def test_egocentric_action_hits_the_target_cell(env_lift):
    params = env_lift.default_params
    crop = np.asarray(params.crop)
    s = env_lift.map_size
    rng = np.random.default_rng(0)
    for _ in range(40):
        head = int(rng.integers(8))
        pos = jnp.array([5.0, 12.0])
        off = rng.integers(-8, 9, size=2)
        target = pos + jnp.asarray(off, jnp.float32)
        a, clipped = policies.egocentric_action(env_lift, pos, jnp.int32(head), target, 1)
        a = int(a)
        assert not bool(clipped) and a // (s * s) == 1
        i, j = divmod(a % (s * s), s)
        assert np.abs(crop[head, i, j] - off).max() <= 1, (head, off, crop[head, i, j])


def test_egocentric_action_clips_far_targets(env_lift):
    s = env_lift.map_size
    pos = jnp.array([5.0, 0.0])
    a, clipped = policies.egocentric_action(
        env_lift, pos, jnp.int32(0), pos + jnp.array([0.0, 40.0]), 1
    )
    assert bool(clipped) and int(a) < s * s  # end-effector channel dropped on the way


def test_hooked_robot_moves_onto_the_cubes_line_then_takes_it():
    """Regression: the sideways move onto a row/column through the cube clicked two cells
    short of the line (on the robot's side), so the robot did not move (stop 0) and only the
    repeat escape's random move got it going. It must click two cells beyond the line cell
    (``_stop_at``), stop on the line, then rescue the cube from there."""
    env = gridworld.make_custom("SmallEmpty", ("rescue",))
    params = env.default_params
    obs, state = env.place(params, np.array([[10, 5]]), np.array([4]), np.array([[7, 1]]))
    act = jax.jit(lambda k, o, s: policies.scripted_policy(k, o, s, env))
    step = jax.jit(env.step)
    obs, state, *_ = step(jax.random.key(0), state, act(jax.random.key(1), obs, state), params)
    assert int(state.path_stop[0]) > 0  # it moved ...
    pos = np.asarray(state.pos[0])
    assert pos[0] == 7 or pos[1] == 1, pos  # ... onto the cube's row or column
    obs, state, _, _, _, info = step(
        jax.random.key(2), state, act(jax.random.key(3), obs, state), params
    )
    assert int(info["cubes_delivered"]) == 1


def _compare(scenario, episodes, seed):
    env = gridworld.make(scenario)
    key = jax.random.key(seed)
    scripted = evaluate.evaluate(
        env, policies.scripted_policy, key, episodes, policy_name="scripted"
    )
    rand = evaluate.evaluate(env, policies.random_policy, key, episodes, policy_name="random")
    return scripted, rand


def _assert_beats(scripted, rand, min_fraction=0.7, time=True, cube_margin=2, time_ratio=0.6):
    s_cubes, r_cubes = scripted.mean_std("cubes_delivered")[0], rand.mean_std("cubes_delivered")[0]
    s_time, r_time = scripted.mean_std("time_cost")[0], rand.mean_std("time_cost")[0]
    table = evaluate.markdown_table([scripted, rand])
    assert s_cubes >= r_cubes + cube_margin and s_cubes >= min_fraction * scripted.n_cubes, table
    if time:
        assert s_time < time_ratio * r_time, table


@pytest.mark.slow
def test_scripted_beats_random_lifting():
    _assert_beats(*_compare("4L-SmallEmpty", 3, 0))


@pytest.mark.slow
def test_scripted_beats_random_rescue():
    # Random rescue robots rescue almost every cube (9.0 of 10 over these 3 episodes) because
    # each rescue restarts the inactivity count and the stop cell keeps the target on the
    # pick-up cells; the scripted team's advantage is time (5.2 s against 211 s), so the
    # cube margin is 0 and the time bound is tighter than for the other teams.
    _assert_beats(*_compare("4R-SmallEmpty", 3, 0), cube_margin=0, time_ratio=0.2)


@pytest.mark.slow
def test_scripted_beats_random_pushing_on_cubes():
    # A pushing robot needs two free cells behind a cube, so cubes within three cells of a
    # wall only move along it (slides and drags, gridworld/README.md) and get stuck in the
    # corners: scripted pushing episodes stall with a few cubes left and end by the
    # inactivity cutoff like random ones; only cubes delivered are compared here.
    _assert_beats(*_compare("4P-SmallEmpty", 3, 0), min_fraction=0.3, time=False)
