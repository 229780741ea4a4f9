"""Cube rules on the hand-drawn world of ``gridworld_helpers``: pushing (runs of up to three
cubes, stopping at walls), lift / carry / drop, throw, rescue, deliveries and their rewards.

Robots: 0 lifting, 1 pushing, 2 throwing, 3 lifting. Receptacle: rows 11-13, cols 19-22.
"""

import jax
import jax.numpy as jnp
import numpy as np
from gridworld_helpers import GRID, place, run, total, world

import gridworld

FREE, CARRIED, DONE = 0, 1, 2


def _cubes(state, k):
    return [tuple(x) for x in np.asarray(state.cube_pos[:k]).tolist()]


def _field(params, cell):
    return float(params.recep_field[0, 0, cell[0] * 24 + cell[1]])


def test_pushing_moves_cube_ahead():
    env, params, step = world()
    _, state = place(env, params, {1: (2, 2, 0)}, cubes=[(2, 5)])
    state, steps = run(env, params, step, state, {1: ((2, 9), 0)}, until=1)
    assert tuple(state.pos[1].tolist()) == (2, 7)
    assert _cubes(state, 1) == [(2, 9)]  # one cell beyond the robot's front cell
    gain = 2.0 * (_field(params, (2, 5)) - _field(params, (2, 9)))
    np.testing.assert_allclose(float(steps[-1][1][1]), gain, rtol=1e-5)


def test_push_stops_at_wall_and_blocks_robot():
    env, params, step = world()
    _, state = place(env, params, {1: (2, 15, 0)}, cubes=[(2, 19)])
    state, _ = run(env, params, step, state, {1: ((2, 23), 0)}, until=1)
    assert _cubes(state, 1) == [(2, 22)]  # against the wall
    assert tuple(state.pos[1].tolist()) == (2, 20)  # blocked: counts as arrived


def test_runs_of_three_move_and_four_block():
    env, params, step = world()
    three = [(2, 5), (2, 6), (2, 7)]
    _, state = place(env, params, {1: (2, 2, 0)}, cubes=three)
    state, _ = run(env, params, step, state, {1: ((2, 12), 0)}, until=1)
    assert tuple(state.pos[1].tolist()) == (2, 10)
    assert _cubes(state, 3) == [(2, 12), (2, 13), (2, 14)]
    _, state = place(env, params, {1: (2, 2, 0)}, cubes=three + [(2, 8)])
    state, _ = run(env, params, step, state, {1: ((2, 12), 0)}, until=1)
    assert tuple(state.pos[1].tolist()) == (2, 3)  # front at (2, 4), four cubes ahead
    assert _cubes(state, 4) == three + [(2, 8)]


def test_pushing_into_receptacle_delivers_and_rewards_the_pusher():
    env, params, step = world()
    _, state = place(env, params, {1: (12, 13, 0)}, cubes=[(12, 16)])
    state, steps = run(env, params, step, state, {1: ((12, 22), 0)}, until=1)
    assert int(state.cube_status[0]) == DONE
    assert int(steps[-1][4]["cubes_delivered"]) == 1
    assert float(steps[-1][1][1]) > 1.0  # +1 success plus shaped progress


def test_lift_carry_drop_outside_is_penalised():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0)}, cubes=[(2, 8)])
    state, steps = run(env, params, step, state, {0: ((2, 8), 1)}, until=0)
    assert int(state.carrying[0]) == 0 and int(state.cube_status[0]) == CARRIED
    assert float(steps[-1][1][0]) == 0.0
    assert _cubes(state, 1) == [(2, 8)]  # carried two cells ahead of the origin
    state, steps = run(env, params, step, state, {0: ((2, 14), 1)}, until=0)
    assert int(state.carrying[0]) == -1 and int(state.cube_status[0]) == FREE
    assert _cubes(state, 1) == [(2, 14)]
    gain = 2.0 * (_field(params, (2, 8)) - _field(params, (2, 14)))
    np.testing.assert_allclose(float(steps[-1][1][0]), gain - 0.25, rtol=1e-5)
    assert float(steps[-1][4]["macro_sim_steps"][0]) > 30.0  # the drop takes 30 sim steps


def test_lift_needs_a_cube_and_channel_one():
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0)}, cubes=[(2, 8)])
    state, _ = run(env, params, step, state, {0: ((2, 8), 0)}, until=0)
    assert int(state.carrying[0]) == -1  # channel 0 only drives (and pushes)
    _, state = place(env, params, {0: (2, 2, 0)}, cubes=[(5, 8)])
    state, _ = run(env, params, step, state, {0: ((2, 8), 1)}, until=0)
    assert int(state.carrying[0]) == -1  # nothing in the pick-up cell


def test_drop_in_receptacle_delivers():
    env, params, step = world()
    _, state = place(env, params, {0: (12, 10, 0)}, cubes=[(12, 14)])
    state, _ = run(env, params, step, state, {0: ((12, 14), 1)}, until=0)
    assert int(state.carrying[0]) == 0
    state, steps = run(env, params, step, state, {0: ((12, 20), 1)}, until=0)
    assert int(state.cube_status[0]) == DONE
    assert int(steps[-1][4]["cubes_delivered"]) == 1
    assert float(steps[-1][1][0]) > 1.0


def test_throw_lands_behind():
    env, params, step = world()
    for key in range(3):
        _, state = place(env, params, {2: (3, 14, 0)}, cubes=[(3, 18)])
        state, steps = run(env, params, step, state, {2: ((3, 18), 1)}, until=2, key=key)
        r, c = _cubes(state, 1)[0]
        assert int(state.cube_status[0]) == FREE
        assert 16 - c >= 3 and abs(r - 3) <= 3  # ~0.227 m = 5.4 cells behind the robot
        assert float(steps[-1][4]["macro_sim_steps"][2]) >= 100.0


def test_throw_into_receptacle_delivers():
    env, params, step = world()
    _, state = place(env, params, {2: (12, 18, 4)}, cubes=[(12, 13)])

    def fixed_draw(s):
        return s.replace(throw_draw=s.throw_draw.at[2].set(jnp.array([0.227, 0.0])))

    state, steps = run(env, params, step, state, {2: ((12, 13), 1)}, until=2, patch=fixed_draw)
    assert int(state.cube_status[0]) == DONE
    assert float(steps[-1][1][2]) > 1.0


def test_rescue_removes_cube():
    grid = [row.replace("R", ".") for row in GRID]
    env = gridworld.make_from_grid(grid, ("rescue",), n_cubes=2)
    params = env.default_params
    _, state = env.place(params, np.array([(2, 2)]), np.array([0]), np.array([(2, 8), (9, 9)]))
    state, steps = run(env, params, jax.jit(env.step), state, {0: ((2, 8), 1)}, until=0)
    assert int(state.cube_status[0]) == DONE and int(state.cube_status[1]) == FREE
    assert float(steps[-1][1][0]) == 1.0
    assert int(steps[-1][4]["cubes_delivered"]) == 1
    assert env.n_obs_channels == 4


def test_cube_pushed_diagonally_into_wall_slides_along_it():
    env, params, step = world()
    # pusher at (3, 2) facing north-east; one diagonal move puts its front on the cube at
    # (1, 4), whose way on is the wall (row 0): it slides east along the wall instead
    _, state = place(env, params, {1: (3, 2, 1)}, cubes=[(1, 4)])
    state, _ = run(env, params, step, state, {1: ((1, 4), 0)}, until=1)
    assert tuple(state.pos[1].tolist()) == (2, 3)
    assert _cubes(state, 1) == [(1, 5)]
    # pushed straight into the wall, a cube stops and blocks the robot
    _, state = place(env, params, {1: (4, 6, 2)}, cubes=[(2, 6)])
    state, _ = run(env, params, step, state, {1: ((0, 6), 0)}, until=1)
    assert _cubes(state, 1) == [(1, 6)]
    assert tuple(state.pos[1].tolist()) == (3, 6)


def test_robot_edge_drags_wall_cube_along_the_wall():
    env, params, step = world()
    # the cube lies against the top wall, beside the row the pusher drives along
    _, state = place(env, params, {1: (2, 3, 0)}, cubes=[(1, 6)])
    state, steps = run(env, params, step, state, {1: ((2, 12), 0)}, until=1)
    assert tuple(state.pos[1].tolist()) == (2, 10)
    assert _cubes(state, 1) == [(1, 12)]  # kept diagonally ahead of the front cell (2, 11)
    gain = 2.0 * (_field(params, (1, 6)) - _field(params, (1, 12)))
    np.testing.assert_allclose(total(steps, "team_reward"), gain, rtol=1e-5)
    # a cube in open space beside the path is not touched
    _, state = place(env, params, {1: (4, 3, 0)}, cubes=[(3, 6)])
    state, _ = run(env, params, step, state, {1: ((4, 12), 0)}, until=1)
    assert _cubes(state, 1) == [(3, 6)]


def test_lift_from_a_diagonal_approach():
    env, params, step = world()
    # one diagonal move ends with the cube at the front cell: lifted, not pushed away
    _, state = place(env, params, {0: (5, 3, 1)}, cubes=[(3, 5)])
    state, _ = run(env, params, step, state, {0: ((3, 5), 1)}, until=0)
    assert tuple(state.pos[0].tolist()) == (4, 4)
    assert int(state.carrying[0]) == 0 and int(state.cube_status[0]) == CARRIED
    # a cube straight beside the robot: the final turn brings it to the front, then lift
    _, state = place(env, params, {0: (4, 5, 0)}, cubes=[(3, 5)])
    state, _ = run(env, params, step, state, {0: ((3, 5), 1)}, until=0)
    assert int(state.head[0]) == 2
    assert int(state.carrying[0]) == 0 and int(state.cube_status[0]) == CARRIED


def test_lift_from_the_off_axis_stop_cell():
    # target 2 rows down, 7 columns right: the stop cell nearest the reference's stand-off
    # point is (4, 7), two cells straight west of the cube, and the lift reaches it from there
    env, params, step = world()
    _, state = place(env, params, {0: (2, 2, 0)}, cubes=[(4, 9)])
    state, _ = run(env, params, step, state, {0: ((4, 9), 1)}, until=0)
    assert tuple(state.pos[0].tolist()) == (4, 7) and int(state.head[0]) == 0
    assert int(state.carrying[0]) == 0 and int(state.cube_status[0]) == CARRIED


def test_lift_from_every_heading():
    env, params, step = world()
    for h in range(8):
        dr, dc = gridworld.constants.HEADING_DELTAS[h]
        robot = (6 - 2 * dr, 6 - 2 * dc)  # two cells back along heading h from the stop cell
        stop = (6 - dr, 6 - dc)
        _, state = place(env, params, {0: (*robot, h)}, cubes=[(6, 6)])
        state, _ = run(env, params, step, state, {0: ((6, 6), 1)}, until=0)
        assert int(state.carrying[0]) == 0, (h, state.pos[0].tolist())
        assert tuple(state.pos[0].tolist()) in (stop, robot), h
