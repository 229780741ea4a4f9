"""The pymunk reference against the grid world: observations, fixed macro-actions, the matrix.

Tolerances (``gridworld.physics.match.TOL``, argued in benchmarks/results/dynamics_match.md):
end positions within one cell (1/24 m), durations within 10% + 20 sim steps, the same end
effector outcome; per episode, the same cubes delivered. The default run checks a hand-written
sequence in SmallEmpty and one closed-loop rescue episode; the full layout x robot-type matrix
and the closed-loop episodes of the other teams run with ``-m slow``.
"""

import json
import math

import numpy as np
import pytest

from experiments import check_dynamics
from gridworld.layouts import LAYOUTS
from gridworld.physics import match as M
from gridworld.physics.env import PhysicsEnv
from gridworld.physics.render_obs import GridView, cell_centre, snap_heading
from gridworld.physics.world import ROBOT_TYPES


@pytest.fixture(scope="module")
def lifting_small():
    return M.JittedGridEnv(M.grid_env("SmallEmpty", ("lifting",)))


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


def test_grid_view_keeps_the_last_macro_action_for_the_heuristic(lifting_small):
    """An idle robot's State keeps its last macro-action as the grid world does: clicked cell
    (``target``), planned stop (``path_stop``) and progress (``path_idx``). Regression: the
    view reset them for idle robots, so the heuristic's escapes (blocked short of the stop,
    repeating an action that did not move the robot) never fired in the physics env and the
    closed-loop scripted team repeated failing actions until the decision cap."""
    genv, st = lifting_small.genv, lifting_small.genv.static

    def centre(rc):
        return cell_centre(np.array(rc), st.rows, st.cols, st.cells_per_metre)

    penv = PhysicsEnv("SmallEmpty", ("lifting",))
    _, state = _placed(lifting_small, (6, 8), 0, [(2, 2)])
    M.sync_physics(penv, genv, state)
    view = GridView(genv, penv)
    s = view.state()  # nothing done yet: as the grid's placed state
    assert int(s.path_stop[0]) == 0 and np.array_equal(np.asarray(s.target[0]), [6, 8])
    penv.step_targets({0: (centre((6, 10)), 0)})  # 2 cells ahead: inside the stand-off cell
    s = view.state()
    assert int(s.path_stop[0]) == 0 and np.array_equal(np.asarray(s.target[0]), [6, 10])
    penv.step_targets({0: (centre((6, 16)), 0)})  # arrives: progress == stop
    s = view.state()
    assert penv.controllers[0].end_reason == "arrived"
    assert int(s.path_stop[0]) > 0 and int(s.path_idx[0]) == int(s.path_stop[0])
    assert np.array_equal(np.asarray(s.target[0]), [6, 16])

    # Carrying a cube with its nose at the right wall, a turn towards the receptacle swings
    # the cube into the wall: an obstacle collision at once, blocked short of the stop.
    penv = PhysicsEnv("SmallEmpty", ("lifting",))
    cubes = np.array([[0.0, 0.0]] + [[0.45, 0.22]] * (st.n_cubes - 1))
    states = ["free"] + ["delivered"] * (st.n_cubes - 1)
    pose = np.array([[0.432, 0.006, math.radians(-56)]])
    penv.reset_to((0.0, 0.0), pose, cubes, cube_states=states, carrying=np.array([0]))
    view = GridView(genv, penv)
    penv.step_targets({0: (np.array([0.438, 0.188]), 1)})
    assert penv.controllers[0].hit_obstacle and not penv.controllers[0].hit_robot
    s = view.state()
    assert int(s.path_idx[0]) < int(s.path_stop[0])  # the heuristic's "blocked" escape


def test_snap_heading():
    assert [snap_heading(k * math.pi / 4 + 0.1) for k in range(8)] == list(range(8))
    assert snap_heading(-math.pi / 2) == 6


def _centre(jitted, rc):
    st = jitted.genv.static
    return cell_centre(np.array(rc), st.rows, st.cols, st.cells_per_metre)


# The grid's time model, by hand: a straight cell costs 1000/24 sim steps (1 mm per sim step),
# a turn of D degrees max(0, D - 15)/3 + 3 (3 when already facing the target).
STRAIGHT_CELL = 1000 / 24
NO_TURN = 3.0


def test_lift_carry_and_deliver_match_the_grid(lifting_small):
    _, state = _placed(lifting_small, (4, 8), 0, [(4, 14), (8, 3)])
    # lift the cube 6 cells ahead, carry it to the receptacle and drop it there
    steps = [((4, 14), 1), ((1, 22), 1)]
    lift, deliver = M.fixed_sequence(lifting_small, state, steps)
    assert (lift.grid_effect, lift.physics_effect) == ("lift", "lift")
    assert (deliver.grid_effect, deliver.physics_effect) == ("deliver", "deliver")
    # by hand: facing east, the lift stops 2 cells (the 7.35 cm stand-off) short of the cube,
    # on cell (4, 12), 4 straight cells on; physics within one cell and 10% + 20 steps of that
    expect_end, expect_steps = _centre(lifting_small, (4, 12)), 4 * STRAIGHT_CELL + NO_TURN
    assert np.allclose(lift.grid_end, expect_end)
    assert lift.grid_sim_steps == pytest.approx(expect_steps, abs=0.01)
    assert np.hypot(*(np.array(lift.physics_end) - expect_end)) <= 1 / M.CELLS_PER_METRE
    assert abs(lift.physics_sim_steps - expect_steps) <= 0.1 * expect_steps + 20
    for r in (lift, deliver):
        assert r.same_end and r.within(), r


def test_a_straight_drive_matches_the_grid_time(lifting_small):
    _, state = _placed(lifting_small, (6, 2), 0, [(0, 0)])
    # the target 12 cells ahead: the move ends 2 cells short of it, 10 straight cells = 0.417 m
    r = M.fixed_sequence(lifting_small, state, [((6, 14), 0)])[0]
    assert r.target_distance_m == pytest.approx(12 / 24)
    assert r.grid_end_kind == r.physics_end_kind == "done"
    expect_end, expect_steps = _centre(lifting_small, (6, 12)), 10 * STRAIGHT_CELL + NO_TURN
    assert np.allclose(r.grid_end, expect_end)
    assert r.grid_sim_steps == pytest.approx(expect_steps, abs=0.01)
    assert np.hypot(*(np.array(r.physics_end) - expect_end)) <= 1 / M.CELLS_PER_METRE
    assert abs(r.physics_sim_steps - expect_steps) <= 0.1 * expect_steps + 20


def _record(**changes) -> M.MacroRecord:
    """A lifting move that matches: both done 0.5 m on, 400 sim steps each, 1 mm apart."""
    base = dict(
        layout="SmallEmpty", robot_type="lifting", seed=0, step=0, channel=0,
        grid_end=(0.0, 0.0), physics_end=(0.001, 0.0), end_distance_m=0.001,
        grid_sim_steps=400.0, grid_clock_sim_steps=416.7, physics_sim_steps=400,
        duration_ratio=1.0, grid_end_kind="done", physics_end_kind="done", grid_effect="none",
        physics_effect="none", target_distance_m=0.5,
    )  # fmt: skip
    return M.MacroRecord(**{**base, **changes})


@pytest.mark.parametrize(
    ("changes", "cause"),
    [
        ({}, ""),
        # 400 vs 355: 45 over, inside the 10% + 20 slack -> still a match
        ({"physics_sim_steps": 355}, ""),
        # the grid 78 sim steps slower, beyond the 68-step slack: its turn charges
        ({"grid_sim_steps": 478.0}, "grid_turns"),
        # 200 slower is more than turn charges ever measured: not explained by them
        ({"grid_sim_steps": 600.0}, "unexplained"),
        # physics slower: the turn charges cannot explain it
        ({"physics_sim_steps": 520}, "unexplained"),
        ({"end_distance_m": 1.5 / 24, "physics_end": (1.5 / 24, 0.0)}, "grid_stop"),
        ({"target_distance_m": 0.05, "physics_sim_steps": 200}, "backup"),
        # a target inside the stand-off does not explain ends 3 cells apart
        ({"target_distance_m": 0.05, "end_distance_m": 3 / 24}, "grid_stop"),
        ({"physics_end_kind": "obstacle"}, "wall_contact"),
        ({"grid_end_kind": "obstacle"}, "grid_obstacle"),
        ({"physics_effect": "lift"}, "grid_pickup"),
        ({"grid_effect": "lift"}, "unexplained"),
    ],
)
def test_mismatch_causes_of_hand_built_records(changes, cause):
    assert _record(**changes).cause() == cause


def test_the_report_records_keep_their_causes(tmp_path, capsys):
    """The stored --full report's 480 macro-actions classify as they did when it was written
    (the bucket bounds were set from them), none is unexplained, and re-deriving the report from
    its records (``--from-json``) gives the committed files: they are not stale."""
    from pathlib import Path

    from experiments import check_dynamics

    results = Path(__file__).resolve().parents[1] / "benchmarks/results"
    macros, *_ = check_dynamics.records_from_json(results / "dynamics_match.json")
    stored = json.loads((results / "dynamics_match.json").read_text())
    assert len(macros) == len(stored["macro_actions"]) == 480
    for record, row in zip(macros, stored["macro_actions"], strict=True):
        assert record.cause() == row["cause"] != "unexplained", row
    check_dynamics.main(
        ["--from-json", str(results / "dynamics_match.json"), "--out", str(tmp_path)]
    )
    capsys.readouterr()
    assert json.loads((tmp_path / "dynamics_match.json").read_text()) == stored
    md = (results / "dynamics_match.md").read_text()
    assert (tmp_path / "dynamics_match.md").read_text() == md


def test_a_target_inside_the_standoff_is_a_documented_backup(lifting_small):
    # the target one cell ahead: the reference backs up ~3 cm, the grid only stays (README §4)
    _, state = _placed(lifting_small, (6, 8), 0, [(0, 0)])
    r = M.fixed_sequence(lifting_small, state, [((6, 9), 0)])[0]
    assert r.grid_end == pytest.approx(r.physics_end, abs=0.05)
    assert r.physics_end[0] < r.grid_end[0] - 0.02  # physics backed up
    assert r.target_distance_m < M.standoff("lifting") and r.cause() == "backup"


def test_a_grid_pose_in_a_wall_is_flagged(lifting_small):
    # origin on the second cell from the bottom-left corner, facing into it (225°): the grid's
    # one-cell C-space admits it, the 0.0515 m front and 0.03 m sides reach the walls
    _, state = _placed(lifting_small, (10, 1), 5, [(0, 0)])
    penv = PhysicsEnv("SmallEmpty", ("lifting",))
    assert M.sync_physics(penv, lifting_small.genv, state) == [True]
    _, state = _placed(lifting_small, (6, 8), 5, [(0, 0)])
    assert M.sync_physics(penv, lifting_small.genv, state) == [False]


def test_a_short_sequence_matches_or_has_a_documented_cause(lifting_small):
    """Default-run match test: every macro-action of a fixed SmallEmpty sequence is either
    within every tolerance or falls under one of the documented grid-world causes."""
    records = M.macro_sequence("SmallEmpty", "lifting", seed=0, n_actions=8, jitted=lifting_small)
    assert len(records) == 8
    causes = [r.cause() for r in records]
    assert "unexplained" not in causes, [r for r in records if r.cause() == "unexplained"]
    for r in records:
        if not r.cause():
            assert r.same_end and r.same_effect and r.within()


@pytest.mark.slow
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("robot_type", ROBOT_TYPES)
def test_macro_matrix(layout, robot_type):
    """Full matrix: every mismatch has a documented cause, and the actions without one hold
    the tolerances (benchmarks/results/dynamics_match.md gives the counts per cause)."""
    records = M.macro_sequence(layout, robot_type, seed=0, n_actions=20)
    assert records
    unexplained = [r for r in records if r.cause() == "unexplained"]
    assert not unexplained, unexplained
    for r in records:
        if not r.cause():
            assert r.same_end and r.same_effect
            assert r.grid_end_kind != "done" or r.within()


# Open-loop replay of the grid's actions in physics falls out of step as soon as one action ends
# differently, so per-episode agreement is tested closed-loop (each simulator's heuristic on its
# own state) below; the open-loop figures are a measured report
# (`python -m experiments.check_dynamics`, benchmarks/results/dynamics_match.md).


def test_closed_loop_rescue_delivers_the_same_cubes():
    # The per-episode tolerance, in the default run (about 9 s). Was a slow xfail ("repeats
    # actions that are no-ops in physics until the inactivity cutoff"): GridView dropped idle
    # robots' last macro-action, so the heuristic's escapes never fired
    # (test_grid_view_keeps_the_last_macro_action_for_the_heuristic).
    record = M.episode("SmallEmpty", ("rescue",) * 4, seed=0, max_decisions=400, replay=False)
    assert record.grid_end == record.physics_end == "terminated"
    assert record.physics_cubes == record.grid_cubes


L4, P4, T4, R4 = (("lifting",) * 4, ("pushing",) * 4, ("throwing",) * 4, ("rescue",) * 4)
L2P2, L2T2 = ("lifting",) * 2 + ("pushing",) * 2, ("lifting",) * 2 + ("throwing",) * 2
# the report's cap: episodes run to the reference's end (every cube, or the inactivity rule)
EPISODE_CAP = check_dynamics.EPISODE_DECISION_CAP

# every pair that matches in `python -m experiments.check_dynamics --full` (4R-SmallEmpty is in
# the default run above); the pushing and throwing teams are the strict xfails below
CLOSED_LOOP_MATCHES = [
    *[(layout, L4) for layout in LAYOUTS],
    *[(layout, R4) for layout in LAYOUTS if layout != "SmallEmpty"],
    ("LargeDoors", T4),
    ("LargeEmpty", L2P2),
    ("LargeEmpty", L2T2),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    "layout,team", CLOSED_LOOP_MATCHES, ids=lambda v: M.team_name(v) if isinstance(v, tuple) else v
)
def test_closed_loop_episode_delivers_every_cube_in_both(layout, team):
    """Per episode, the scripted heuristic acting on each simulator's own state (physics seen
    through GridView) delivers every cube in both; time and collisions are reported, not held
    (benchmarks/results/dynamics_match.md)."""
    record = M.episode(layout, team, seed=0, max_decisions=EPISODE_CAP, replay=False)
    assert record.grid_end == record.physics_end == "terminated"
    assert record.physics_cubes == record.grid_cubes


PUSH_GAP = (
    "known mismatch: the grid pushes a cube only with two free cells behind it and whole "
    "cells along 8 headings, so cubes near walls move differently (README, Known gaps)"
)
THROW_GAP = (
    "known mismatch: a physics thrower driving straight at a cube on a wall cell meets it "
    "with its hook box ~9 mm before its stop and never throws it (the grid takes it), and "
    "the heuristic throws some wall cubes away from the receptacle (README, Known gaps)"
)


@pytest.mark.slow
@pytest.mark.parametrize(
    "team",
    [
        pytest.param(
            P4,
            marks=pytest.mark.xfail(strict=True, raises=AssertionError, reason=PUSH_GAP),
            id="4P",
        ),
        pytest.param(
            T4,
            marks=pytest.mark.xfail(strict=True, raises=AssertionError, reason=THROW_GAP),
            id="4T",
        ),
    ],
)
def test_closed_loop_push_and_throw_teams_deliver_the_same_cubes(team):
    """Strict xfails: they fail today (SmallEmpty seed 0: 4P grid 4 / physics 8, 4T grid 10 /
    physics 8; every layout's 4P and all but LargeDoors' 4T differ too), and a fix of either
    cause turns them into errors until they are moved above."""
    record = M.episode("SmallEmpty", team, seed=0, max_decisions=EPISODE_CAP, replay=False)
    assert record.physics_cubes == record.grid_cubes


def test_report_rejects_a_bad_decision_cap(capsys):
    with pytest.raises(SystemExit) as err:
        check_dynamics.main(["--quick", "--max-decisions", "0"])
    assert err.value.code == 2
    assert "--max-decisions=0: must be a positive integer" in capsys.readouterr().err
