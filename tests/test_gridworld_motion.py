"""Motion rules on the hand-drawn world of ``gridworld_helpers``: shortest paths around walls,
stand-off, sim-step durations (straight / diagonal / turn), collisions, asynchrony, inactivity.

Resolution 24 cells/m: a straight cell costs 1000/24 sim steps, a diagonal one sqrt(2) times
that, a 45-degree turn (45 - 15)/3 + 3 = 13; the stand-off is 2 cells.
"""

import math

import numpy as np
from gridworld_helpers import place, run, total, world

CELL = 1000 / 24
DIAG = CELL * math.sqrt(2)
SETTLE = 3.0


def _stored_path(state, i):
    n = int(state.path_len[i]) + 1
    return [tuple(x) for x in np.asarray(state.path[i, :n]).tolist()]


def test_straight_macro_duration_and_standoff():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0)})
    state, steps = run(env, params, step, state, {0: ((2, 12), 0)}, until=0)
    assert tuple(state.pos[0].tolist()) == (2, 10)  # stops 2 cells short of the target
    info = steps[-1][4]
    np.testing.assert_allclose(float(info["macro_sim_steps"][0]), 8 * CELL + SETTLE, rtol=1e-5)
    assert total(steps, "duration") == 9  # 8 moves + the settle in the next primitive step
    np.testing.assert_allclose(total(steps, "sim_steps"), 9 * CELL, rtol=1e-5)


def test_diagonal_with_turn_duration():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0)})
    state, steps = run(env, params, step, state, {0: ((6, 6), 0)}, until=0)
    assert tuple(state.pos[0].tolist()) == (5, 5)
    assert int(state.head[0]) == 7  # south-east
    expected = 13.0 + 3 * DIAG + SETTLE
    np.testing.assert_allclose(float(steps[-1][4]["macro_sim_steps"][0]), expected, rtol=1e-5)


def test_open_space_path_is_straight_then_diagonal():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0)})
    first, _ = run(env, params, step, state, {0: ((4, 9), 0)}, until=0, max_steps=1, finish=False)
    # to the stop cell (4, 7) straight then diagonal, then on to the target (intention path)
    assert _stored_path(first, 0) == [(2, c) for c in range(2, 6)] + [
        (3, 6),
        (4, 7),
        (4, 8),
        (4, 9),
    ]
    assert int(first.path_stop[0]) == 5
    state, steps = run(env, params, step, state, {0: ((4, 9), 0)}, until=0)
    # stand-off: the reference stops on the straight line 1.76 cells short of the target, at
    # (3.52, 7.30); of the cells that face the target along a heading with it on the pick-up
    # cells, (4, 7) is the closest (0.57 cells; the first path cell within 2, (3, 8), is 0.87)
    assert tuple(state.pos[0].tolist()) == (4, 7)
    assert int(state.head[0]) == 0  # final turn from south-east to face the target (east)
    np.testing.assert_allclose(
        float(steps[-1][4]["macro_sim_steps"][0]),
        3 * CELL + 13 + 2 * DIAG + 13 + SETTLE,
        rtol=1e-5,
    )


def test_walls_block_and_path_goes_around():
    env, params, step = world()
    free = np.asarray(params.free[0, 0]).reshape(19, 24)
    _, state = place(env, params, {0: (6, 8, 0)})
    seen, orders = [], {0: ((6, 14), 0)}
    for _ in range(40):
        state, steps = run(env, params, step, state, orders, until=0, max_steps=1, finish=False)
        orders = {}
        seen.append(tuple(state.pos[0].tolist()))
        if bool(steps[-1][0].decide[0]):
            break
    assert all(free[r, c] for r, c in seen)  # never inside the wall's configuration space
    r, c = seen[-1]
    assert c > 11 and (r - 6) ** 2 + (c - 14) ** 2 <= 4
    # an unreachable target (inside a pocket) leaves the robot where it is
    state, _ = run(env, params, step, state, {0: ((16, 10), 0)}, until=0)
    assert tuple(state.pos[0].tolist()) == (r, c)


def test_head_on_collision_counts_twice():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0), 3: (2, 12, 4)})
    state, steps = run(env, params, step, state, {0: ((2, 20), 0), 3: ((2, 0), 0)}, until=0)
    obs, reward, _, _, info = steps[-1]
    assert bool(obs.decide[0]) and bool(obs.decide[3])
    assert int(info["robot_collisions"]) == 2
    assert float(reward[0]) == -1.0 and float(reward[3]) == -1.0
    assert tuple(state.pos[0].tolist()) == (2, 6) and tuple(state.pos[3].tolist()) == (2, 8)


def test_collision_penalties_are_parameters():
    """The head-on collision above with another penalty in EnvParams: same count, new reward."""
    env, params, step = world()
    params = params.replace(robot_penalty=np.float32(0.25))
    _, state = place(env, params, {0: (2, 2, 0), 3: (2, 12, 4)})
    state, steps = run(env, params, step, state, {0: ((2, 20), 0), 3: ((2, 0), 0)}, until=0)
    _, reward, _, _, info = steps[-1]
    assert int(info["robot_collisions"]) == 2
    assert float(reward[0]) == -0.25 and float(reward[3]) == -0.25


def test_driving_into_a_standing_robot_counts_once():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0), 3: (2, 9, 4)})
    state, steps = run(env, params, step, state, {0: ((2, 20), 0)}, until=0)
    assert int(steps[-1][4]["robot_collisions"]) == 1
    assert tuple(state.pos[0].tolist()) == (2, 7)


def test_asynchronous_decisions():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0), 1: (9, 2, 0), 2: (4, 2, 0), 3: (12, 2, 0)})
    orders = {0: ((2, 6), 0), 1: ((9, 20), 0), 2: ((4, 20), 0), 3: ((12, 14), 0)}
    state, steps = run(env, params, step, state, orders, until=0)
    obs, _, _, _, info = steps[-1]
    assert len(steps) == 1
    assert obs.decide.tolist() == [True, False, False, False]
    assert int(info["duration"]) == 3  # two cells + settle
    # robot 0 keeps deciding on short moves while robot 3 (10 cells) keeps running
    state, steps = run(env, params, step, state, {0: ((2, 2), 0)}, until=0)
    assert not bool(steps[-1][0].decide[3])
    state, steps = run(env, params, step, state, {}, until=3)
    assert tuple(state.pos[3].tolist()) == (12, 12)


def test_inactivity_truncates():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0)})
    for n in range(100):
        state, steps = run(env, params, step, state, {}, until=0, max_steps=1)
        obs, _, term, trunc, info = steps[-1]
        assert obs.decide.all() and not bool(term)
        assert bool(trunc) == (n == 99)
    assert int(info["decisions"]) == 400
