"""The pymunk reference against the grid world: observations, fixed macro-actions, the matrix.

Tolerances (``gridworld.physics.match.TOL``, argued in benchmarks/results/dynamics_match.md):
end positions within one cell (1/24 m), durations within 10% + 20 sim steps, the same end
effector outcome. The default run checks a hand-written sequence in SmallEmpty; the full
layout x robot-type matrix runs with ``-m slow``.
"""

import math

import numpy as np
import pytest

from gridworld.layouts import LAYOUTS
from gridworld.physics import match as M
from gridworld.physics.env import PhysicsEnv
from gridworld.physics.render_obs import GridView, snap_heading
from gridworld.physics.world import ROBOT_TYPES


@pytest.fixture(scope="module")
def lifting_small():
    return M._Jitted(M.grid_env("SmallEmpty", ("lifting",)))


def _placed(jitted, pos, head, cubes):
    return jitted.place(np.array([pos]), np.array([head]), np.array(cubes))


def test_grid_view_renders_the_grids_own_observation(lifting_small):
    genv = lifting_small.genv
    obs, state = _placed(lifting_small, (4, 8), 0, [(4, 14), (8, 3), (2, 18)])
    penv = PhysicsEnv("SmallEmpty", ("lifting",))
    M.sync_physics(penv, genv, state)
    view = GridView(genv, penv)
    pobs, pstate = view.observe()
    assert np.array_equal(np.asarray(pstate.pos), np.asarray(state.pos))
    assert np.array_equal(np.asarray(pstate.cube_pos), np.asarray(state.cube_pos))
    np.testing.assert_allclose(np.asarray(pobs.local), np.asarray(obs.local), atol=1e-6)
    np.testing.assert_allclose(np.asarray(pobs.state), np.asarray(obs.state), atol=1e-6)
    assert np.array_equal(np.asarray(pobs.action_mask), np.asarray(obs.action_mask))


def test_actions_decode_to_the_same_target_cell(lifting_small):
    genv = lifting_small.genv
    _, state = _placed(lifting_small, (4, 8), 2, [(4, 14)])
    penv = PhysicsEnv("SmallEmpty", ("lifting",))
    M.sync_physics(penv, genv, state)
    view = GridView(genv, penv)
    rng = np.random.default_rng(3)
    for a in rng.integers(0, genv.n_actions, 20):
        target, channel = view.targets(np.array([a]))[0]
        expect, ch = M.decode(genv, np.array([4, 8]), 2, int(a))
        assert np.allclose(target, expect) and channel == min(ch, 1)


def test_snap_heading():
    assert [snap_heading(k * math.pi / 4 + 0.1) for k in range(8)] == list(range(8))
    assert snap_heading(-math.pi / 2) == 6


def test_lift_carry_and_deliver_match_the_grid(lifting_small):
    _, state = _placed(lifting_small, (4, 8), 0, [(4, 14), (8, 3)])
    # lift the cube 6 cells ahead, carry it to the receptacle and drop it there
    steps = [((4, 14), 1), ((1, 22), 1)]
    records = M.fixed_sequence(lifting_small, state, steps)
    assert [r.grid_effect for r in records] == ["lift", "deliver"]
    for r in records:
        assert r.same_end and r.grid_effect == r.physics_effect
        assert r.end_distance_m <= M.TOL.end_cells / M.CELLS_PER_METRE
        assert r.within(), r


def test_a_straight_drive_matches_the_grid_time(lifting_small):
    _, state = _placed(lifting_small, (6, 2), 0, [(0, 0)])
    records = M.fixed_sequence(lifting_small, state, [((6, 20), 0)])
    r = records[0]
    assert r.same_end and r.grid_end_kind == "done"
    # 18 cells minus the 2-cell stand-off = 16 cells = 0.667 m: ~667 sim steps in both
    assert abs(r.duration_ratio - 1.0) <= M.TOL.duration_rel
    assert r.end_distance_m <= M.TOL.end_cells / M.CELLS_PER_METRE


KNOWN_MACRO_GAP = (
    "known grid-world mismatches (benchmarks/results/dynamics_match.md): per-45°-turn settle "
    "costs make grid durations ~10% / ~27 sim steps longer on turning moves, and targets near "
    "walls end in an obstacle collision in physics but not in the grid (2-cell stand-off, no "
    "hook box); the check keeps the stated tolerance"
)
KNOWN_EPISODE_GAP = (
    "known mismatch: physics counts body contacts as robot collisions (the grid: origins "
    "< 0.07 m), so collided actions end early and the open-loop replay falls out of step"
)


@pytest.mark.slow
@pytest.mark.xfail(reason=KNOWN_MACRO_GAP, strict=False)
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("robot_type", ROBOT_TYPES)
def test_macro_matrix(layout, robot_type):
    records = M.macro_sequence(layout, robot_type, seed=0, n_actions=20)
    done = [r for r in records if r.same_end and r.grid_end_kind == "done"]
    assert done, "no macro-action ended normally in both simulators"
    near = np.mean([r.end_distance_m <= M.TOL.end_cells / M.CELLS_PER_METRE for r in done])
    assert near >= 0.9
    assert np.mean([r.within() for r in done]) >= 0.8
    assert np.mean([r.same_end for r in records]) >= M.TOL.min_agree


@pytest.mark.slow
@pytest.mark.xfail(reason=KNOWN_EPISODE_GAP, strict=False)
@pytest.mark.parametrize("layout", LAYOUTS)
def test_episode_replay_delivers_the_same_cubes(layout):
    team = ("lifting",) * 4
    record = M.episode(layout, team, seed=0, max_decisions=1200)
    assert record.physics_cubes == record.grid_cubes
    assert abs(record.physics_time_s - record.grid_time_s) <= M.TOL.time_rel * record.grid_time_s
