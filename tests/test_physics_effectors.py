"""End effectors and collision counting of the pymunk reference (docs/simulation.md §4.4, §5,
§8, §9)."""

import math

import numpy as np
import pytest

from gridworld.layouts import CUBE_SIZE
from gridworld.physics import effectors as fx
from gridworld.physics.env import PhysicsEnv
from gridworld.physics.world import end_effector_x

STANDOFF = end_effector_x("lifting") + CUBE_SIZE / 2


def _one(layout, robot_type, pose, cubes):
    env = PhysicsEnv(layout, (robot_type,))
    env.reset_to((0.0, 0.0), np.array([pose]), np.array(cubes).reshape(-1, 2))
    return env


def test_lift_carry_and_drop_into_the_receptacle():
    env = _one("SmallEmpty", "lifting", [-0.2, 0.0, 0.0], [[0.0, 0.0]])
    obs, reward, _, _, info = env.step_targets({0: (np.array([0.0, 0.0]), 1)})
    assert obs.carrying[0] == 0 and obs.cube_state[0] == "carried"
    ahead = obs.cube_pos[0] - obs.robot_pose[0, :2]
    assert np.linalg.norm(ahead) == pytest.approx(0.0665, abs=1e-6)  # snapped onto the robot
    obs, reward, terminated, _, info = env.step_targets({0: (np.array([0.45, 0.2]), 1)})
    assert obs.cube_state[0] == "delivered" and obs.carrying[0] == -1
    assert info["cubes_delivered"] == 1 and terminated
    assert info["sim_steps"] > 30  # the drop's 30 sim steps come on top of the drive
    assert reward[0] > 1.0  # +1 delivery plus the shaped progress of the carried cube


def test_drop_outside_the_receptacle_is_pointless():
    env = _one("SmallEmpty", "lifting", [-0.2, 0.0, 0.0], [[0.0, 0.0]])
    env.step_targets({0: (np.array([0.0, 0.0]), 1)})
    obs, reward, _, _, info = env.step_targets({0: (np.array([0.0, 0.0]), 1)})  # drop in place
    pose = obs.robot_pose[0]
    expect = pose[:2] + 0.0815 * np.array([math.cos(pose[2]), math.sin(pose[2])])
    assert obs.cube_state[0] == "free"
    assert np.linalg.norm(obs.cube_pos[0] - expect) < 0.003
    # -0.25 for the pointless drop plus 2.0 x the (small, here negative) carried-cube progress
    assert -0.3 < reward[0] < -0.2
    assert info["sim_steps"] >= 30


def test_no_lift_without_a_cube_on_the_ray():
    env = _one("SmallEmpty", "lifting", [-0.2, 0.0, 0.0], [[0.0, 0.12]])
    obs, *_ = env.step_targets({0: (np.array([0.0, 0.0]), 1)})
    assert obs.carrying[0] == -1 and obs.cube_state[0] == "free"


def test_rescue_removes_the_cube_and_rewards_it():
    env = PhysicsEnv("SmallEmpty", ("rescue",))
    env.reset_to((0.0, 0.0), np.array([[-0.2, 0.0, 0.0]]), np.array([[0.0, 0.0], [0.3, 0.1]]))
    obs, reward, terminated, _, info = env.step_targets({0: (np.array([0.0, 0.0]), 1)})
    assert obs.cube_state == ["removed", "free"]
    assert reward[0] == pytest.approx(1.0) and not terminated
    assert info["cubes_delivered"] == 1


def test_throw_takes_100_steps_and_lands_behind():
    env = _one("LargeEmpty", "throwing", [0.3, 0.0, 0.0], [[0.3 + 0.08, 0.0]])
    rng = np.random.default_rng(7)
    obs, reward, _, _, info = env.step_targets({0: (np.array([0.3 + 0.08, 0.0]), 1)}, rng=rng)
    assert obs.cube_state[0] == "free"
    assert info["sim_steps"] >= 100
    back = obs.robot_pose[0, 0] - obs.cube_pos[0, 0]
    assert 0.1 < back < 0.4
    assert reward[0] < 0  # thrown backwards, away from the receptacle: negative progress


def test_throw_landing_distribution_matches_the_measured_one():
    env = _one("LargeEmpty", "throwing", [0.35, 0.0, 0.0], [[0.0, -0.4]])
    world, robot = env.world, env.world.robots[0]
    rng = np.random.default_rng(11)
    back, lateral = [], []
    for _ in range(400):
        cube = world.cubes[0]
        world.take_cube_off_floor(cube, "flying")
        landing = fx.start_throw(world, robot, cube, fx.draw_throw(rng))
        fx.finish_throw(world, robot, cube, landing)
        offset = cube.position - robot.position
        back.append(-offset[0])
        lateral.append(offset[1])
    back, lateral = np.array(back), np.array(lateral)
    # measured in pybullet: 0.227 ± 0.040 m behind, lateral std 0.061 (60 throws)
    assert back.mean() == pytest.approx(0.227, abs=0.01)
    assert back.std() == pytest.approx(0.040, abs=0.008)
    assert abs(lateral.mean()) < 0.01 and lateral.std() == pytest.approx(0.06, abs=0.01)


def test_throw_is_clipped_by_walls():
    env = _one("SmallEmpty", "throwing", [-0.35, 0.0, 0.0], [[0.0, -0.2]])
    world, robot = env.world, env.world.robots[0]
    cube = world.cubes[0]
    landing = fx.start_throw(world, robot, cube, (0.35, 0.0))  # would land at x = -0.70
    fx.finish_throw(world, robot, cube, landing)
    assert -0.5 + CUBE_SIZE / 2 - 0.001 <= cube.position[0] < -0.4
    assert cube.state == "free"


def test_throw_into_the_receptacle_is_delivered():
    env = _one("SmallEmpty", "throwing", [0.2, 0.15, math.pi], [[0.2 - 0.08, 0.15]])
    _, reward, terminated, _, info = env.step_targets(
        {0: (np.array([0.2 - 0.08, 0.15]), 1)}, throw_draws={0: (0.227, 0.0)}
    )
    assert info["cubes_delivered"] == 1 and terminated
    assert reward[0] > 1.0


def test_head_on_robots_both_count_a_robot_collision():
    env = PhysicsEnv("LargeEmpty", ("pushing", "pushing"))
    poses = np.array([[-0.2, 0.0, 0.0], [0.2, 0.0, math.pi]])
    env.reset_to((0.0, 0.0), poses, np.zeros((0, 2)))
    targets = {0: (np.array([0.3, 0.0]), 0), 1: (np.array([-0.3, 0.0]), 0)}
    _, reward, _, _, info = env.step_targets(targets)
    assert info["hit_robot"].all() and info["robot_collisions"] == 2
    assert reward == pytest.approx([-1.0, -1.0])  # no cubes, so no shaped progress
    assert not info["hit_obstacle"].any()


def test_an_idle_robot_does_not_count_when_hit():
    env = PhysicsEnv("LargeEmpty", ("pushing", "pushing"))
    poses = np.array([[-0.2, 0.0, 0.0], [0.2, 0.0, math.pi]])
    env.reset_to((0.0, 0.0), poses, np.zeros((0, 2)))
    # robot 1 only turns on the spot (short action), then stays idle while robot 0 drives into it
    env.step_targets({0: (np.array([0.4, 0.0]), 0), 1: (np.array([0.2 - 0.05, 0.0]), 0)})
    obs, _, _, _, info = env.step_targets({1: (np.array([0.2 - 0.05, 0.0]), 0)})
    for _ in range(400):  # robot 0's drive ends at the collision, 144 of robot 1's short steps in
        if obs.decide[0]:
            break
        obs, _, _, _, info = env.step_targets({1: (np.array([0.2 - 0.05, 0.0]), 0)})
    assert obs.decide[0], "robot 0's macro-action never ended"
    assert info["hit_robot"][0]
    assert info["robot_collisions"] == 1


def test_carried_cube_counts_for_collisions():
    env = _one("SmallEmpty", "lifting", [0.2, 0.0, 0.0], [[0.3, 0.0]])
    obs, *_ = env.step_targets({0: (np.array([0.3, 0.0]), 1)})
    assert obs.carrying[0] == 0
    _, reward, _, _, info = env.step_targets({0: (np.array([0.9, 0.0]), 0)})
    assert info["hit_obstacle"][0]
    x = env.observe().cube_pos[0, 0]
    assert x + CUBE_SIZE / 2 < 0.5 + 0.001  # the carried cube itself met the wall


def test_minimum_action_duration_reproduces_the_grid_clock():
    poses = np.array([[0.0, 0.0, 0.0]])
    reference = PhysicsEnv("LargeEmpty", ("lifting",))
    reference.reset_to((0.0, 0.0), poses, np.zeros((0, 2)))
    noop = {0: (np.array([STANDOFF, 0.0]), 0)}  # already half a cube short of the target
    assert reference.step_targets(noop)[4]["sim_steps"] <= 3  # the reference: ~2 sim steps
    gridlike = PhysicsEnv("LargeEmpty", ("lifting",), min_action_sim_steps=1000 / 24)
    gridlike.reset_to((0.0, 0.0), poses, np.zeros((0, 2)))
    assert gridlike.step_targets(noop)[4]["sim_steps"] == 42  # one 41.7-step primitive step
    with pytest.raises(ValueError, match="min_action_sim_steps"):
        PhysicsEnv("LargeEmpty", ("lifting",), min_action_sim_steps=-1)


def test_bad_arguments_name_the_allowed_values():
    with pytest.raises(ValueError, match="allowed: SmallEmpty"):
        PhysicsEnv("Tiny", ("lifting",))
    with pytest.raises(ValueError, match="allowed: lifting"):
        PhysicsEnv("SmallEmpty", ("flying",))
    env = _one("SmallEmpty", "pushing", [0.0, 0.0, 0.0], [])
    with pytest.raises(ValueError, match="channel 1 not allowed"):
        env.step_targets({0: (np.array([0.1, 0.0]), 1)})
