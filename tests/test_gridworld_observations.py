"""Observation geometry on the hand-drawn world: robot-up crop, codes k/8, mist and occlusion,
intention ramp, and the action <-> cell mapping."""

import jax
import jax.numpy as jnp
import numpy as np
from gridworld_helpers import act, place, run, world

import gridworld

S = 24
C_OVER, C_ROBOT, C_RECEP, C_SELF, C_INTENT = range(5)


def test_local_map_is_robot_up_with_codes_and_mist():
    env, params, _ = world()
    obs, state = place(env, params, {0: (9, 5, 2)}, cubes=[(6, 5)])  # facing north
    over = np.asarray(obs.local[0, ..., C_OVER]) * 8
    assert over[S // 2, S // 2] == 5  # the robot itself (group 0)
    assert over[S // 2 - 3, S // 2] == 4  # the cube, 3 cells ahead, is seen
    assert over[S // 2 + 3, S // 2] == 0  # behind the robot: never seen
    assert over[S // 2 - 9, S // 2] == 2  # the top wall, 9 cells ahead
    assert np.asarray(obs.local[0, S // 2, S // 2, C_ROBOT]) == 0.5  # empty lifter
    # the wall piece at col 11 hides the cells behind it (east of it) from a robot facing east
    obs, state = place(env, params, {0: (6, 8, 0)})
    mem = np.asarray(state.memory[0]).reshape(19, 24)
    assert mem[6, 11] == 2 and mem[6, 13] == 0 and mem[2, 13] == 1


def test_distance_channels_are_shifted_to_zero():
    env, params, _ = world()
    obs, _ = place(env, params, {0: (9, 5, 2)})
    for ch in (C_RECEP, C_SELF):
        x = np.asarray(obs.local[0, ..., ch])
        assert x.min() == 0.0 and np.isfinite(x).all()
    assert np.asarray(obs.local[0, S // 2, S // 2, C_SELF]) == 0.0


def test_intention_ramp_of_other_robots():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0), 3: (9, 2, 0)})
    orders = {0: ((2, 12), 0), 3: ((9, 3), 0)}  # targets inside the 1 m local map
    state, steps = run(env, params, step, state, orders, until=3)
    obs = steps[-1][0]
    g = np.asarray(obs.state[..., C_INTENT])
    np.testing.assert_allclose(g[2, 3:13], 1.0 - np.arange(10) / 24, rtol=1e-5)  # 1 per metre
    assert g[2, 13] == 0.0 and g[3, 10] == 0.0
    local3 = np.asarray(obs.local[3, ..., C_INTENT])
    assert local3.max() > 0.0  # robot 3 sees robot 0's path
    assert np.asarray(obs.local[0, ..., C_INTENT]).max() == 0.0  # robot 3 is idle: no path


def test_cell_to_action_round_trip():
    env, params, _ = world()
    for h in range(8):
        _, state = place(env, params, {0: (9, 9, h)})
        for cell in [(9, 12), (5, 5), (12, 14), (9, 9)]:
            a = int(gridworld.cell_to_action(env, state, 0, jnp.array(cell), 1))
            assert a // (S * S) == 1
            i, j = divmod(a % (S * S), S)
            off = np.asarray(params.crop[h, i, j])
            assert np.abs(np.array(cell) - (np.array([9, 9]) + off)).max() <= 1


def test_kept_action_follows_the_target_while_the_robot_moves():
    """A busy robot's ``kept_action`` decodes, in its frame of now, to its clicked cell."""
    env, params, step = world()
    target = np.array([2, 14])
    obs, state = place(env, params, {0: (9, 3, 0)})
    orders = {0: (tuple(target), 1)}
    poses = set()
    for n in range(40):
        actions = act(env, state, orders if n == 0 else {})
        obs, state, *_ = step(jax.random.key(n), state, actions, params)
        if bool(obs.decide[0]):
            break
        a = int(obs.kept_action[0])
        assert a // (S * S) == 1  # the end-effector channel is kept
        i, j = divmod(a % (S * S), S)
        off = np.asarray(params.crop[int(state.head[0]), i, j])
        assert np.abs(np.asarray(state.pos[0]) + off - target).max() <= 1
        poses.add((*np.asarray(state.pos[0]).tolist(), int(state.head[0])))
    assert len(poses) >= 5  # checked from several poses along the way, turns included
