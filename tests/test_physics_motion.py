"""The pymunk reference alone: speeds, turning, walls, pushing (docs/simulation.md §4, §6, §12).

Reference numbers (measured in pybullet, docs/simulation.md §4.5): straight drives of
0.0237/0.128/0.222/0.326 m take 26/130/224/328 sim steps; turning adds about (|Δθ| − 15°)/3°
steps (45°: ~10, 90°: ~25, 135°: ~36, 180°: ~54). Tolerances: ±3 sim steps on straight drives
(the settling tail of the exponential approach), ±5 on turning extras.
"""

import math

import numpy as np
import pytest

from gridworld.layouts import CUBE_SIZE
from gridworld.physics.env import PhysicsEnv
from gridworld.physics.world import end_effector_x

STANDOFF = end_effector_x("lifting") + CUBE_SIZE / 2  # 0.0735


def _drive(env: PhysicsEnv, index: int, target, channel: int = 0):
    return env.step_targets({index: (np.asarray(target, float), channel)})


@pytest.mark.parametrize(
    ("distance", "reference_steps"), [(0.0237, 26), (0.128, 130), (0.222, 224), (0.326, 328)]
)
def test_straight_drive_takes_the_reference_time(distance, reference_steps):
    env = PhysicsEnv("LargeEmpty", ("lifting",))
    env.reset_to((0.0, 0.0), np.array([[-0.3, 0.0, 0.0]]), np.zeros((0, 2)))
    _, _, _, _, info = _drive(env, 0, (-0.3 + distance + STANDOFF, 0.0))
    assert abs(info["sim_steps"] - reference_steps) <= 3
    assert info["end_reason"][0] == "arrived"
    x, y, heading = env.observe().robot_pose[0]
    assert abs(x - (-0.3 + distance)) < 0.003 and abs(y) < 1e-6 and abs(heading) < 1e-6


@pytest.mark.parametrize(("degrees", "reference_extra"), [(45, 10), (90, 25), (135, 36), (180, 54)])
def test_turning_adds_the_reference_time(degrees, reference_extra):
    env = PhysicsEnv("LargeEmpty", ("lifting",))
    env.reset_to((0.0, 0.0), np.array([[0.0, 0.0, 0.0]]), np.zeros((0, 2)))
    base = env.step_targets({0: (np.array([0.1 + STANDOFF, 0.0]), 0)})[4]["sim_steps"]
    env.reset_to((0.0, 0.0), np.array([[0.0, 0.0, 0.0]]), np.zeros((0, 2)))
    a = math.radians(degrees) - 1e-6
    target = (0.1 + STANDOFF) * np.array([math.cos(a), math.sin(a)])
    _, _, _, _, info = env.step_targets({0: (target, 0)})
    formula = (degrees - 15) / 3
    extra = info["sim_steps"] - base
    assert abs(extra - reference_extra) <= 5 and abs(extra - formula) <= 5
    assert abs(math.degrees(env.observe().robot_pose[0, 2]) - degrees) < 0.5


def test_backing_up_when_the_target_is_closer_than_the_standoff():
    env = PhysicsEnv("LargeEmpty", ("lifting",))
    env.reset_to((0.0, 0.0), np.array([[0.0, 0.0, 0.0]]), np.zeros((0, 2)))
    _drive(env, 0, (0.05, 0.0))  # front half a cube short of 0.05: origin at -0.0235
    x, _, heading = env.observe().robot_pose[0]
    assert abs(x - (0.05 - STANDOFF)) < 0.003 and abs(heading) < 1e-3


def test_a_wall_stops_a_robot_and_counts_an_obstacle_collision():
    env = PhysicsEnv("SmallEmpty", ("pushing",))
    env.reset_to((0.0, 0.0), np.array([[0.0, 0.0, 0.0]]), np.zeros((0, 2)))
    _, reward, _, _, info = _drive(env, 0, (1.0, 0.0))  # target beyond the right wall
    x = env.observe().robot_pose[0, 0]
    front = x + end_effector_x("pushing")
    assert 0.49 < front < 0.5005  # stopped at the wall, no tunnelling
    assert info["hit_obstacle"][0] and not info["hit_robot"][0]
    assert info["end_reason"][0] == "collision"
    assert reward[0] == pytest.approx(-0.25)
    assert info["obstacle_collisions"] == 1 and info["robot_collisions"] == 0


def test_pushing_keeps_the_cube_in_front():
    env = PhysicsEnv("LargeEmpty", ("pushing",))
    ee = end_effector_x("pushing")
    cube_x = -0.3 + ee + CUBE_SIZE / 2 + 0.002
    env.reset_to((0.0, 0.0), np.array([[-0.3, 0.0, 0.0]]), np.array([[cube_x, 0.0]]))
    _, reward, _, _, info = _drive(env, 0, (0.1 + ee + CUBE_SIZE / 2, 0.0))
    obs = env.observe()
    robot_dx = obs.robot_pose[0, 0] + 0.3
    cube_dx = obs.cube_pos[0, 0] - cube_x
    assert robot_dx > 0.39
    assert abs(cube_dx - robot_dx) < 0.01  # reference: lag ~4 mm over 0.3-0.4 m
    assert abs(obs.cube_pos[0, 1]) < 0.01  # reference: drift ~4 mm
    assert not info["hit_obstacle"][0]  # contact with free cubes never counts
    assert reward[0] > 0  # shaped progress: the cube moved towards the receptacle


def test_a_cube_pinned_on_a_wall_stops_the_pusher_without_a_collision():
    env = PhysicsEnv("SmallEmpty", ("pushing",))
    ee = end_effector_x("pushing")
    env.reset_to((0.0, 0.0), np.array([[0.2, 0.0, 0.0]]), np.array([[0.2 + ee + 0.024, 0.0]]))
    _, _, _, _, info = _drive(env, 0, (1.0, 0.0))
    obs = env.observe()
    assert obs.cube_pos[0, 0] < 0.5 - CUBE_SIZE / 2 + 0.001  # the wall stops the cube
    assert obs.robot_pose[0, 0] + ee < obs.cube_pos[0, 0] - CUBE_SIZE / 2 + 0.002
    assert info["end_reason"][0] == "arrived" and not info["hit_obstacle"][0]


def test_shortest_path_goes_around_the_divider():
    env = PhysicsEnv("SmallDivider", ("lifting",))
    env.reset_to((0.0, 0.0), np.array([[0.2, 0.0, math.pi]]), np.zeros((0, 2)))
    target = np.array([-0.2 - STANDOFF, 0.0])
    _, _, _, _, info = _drive(env, 0, target)
    x, y, heading = env.observe().robot_pose[0]
    assert info["end_reason"][0] == "arrived" and not info["hit_obstacle"][0]
    to_target = target - np.array([x, y])
    assert abs(np.linalg.norm(to_target) - STANDOFF) < 0.003  # front half a cube short of T
    # the reference leaves up to 15° of heading error when the last waypoint is already reached
    assert abs(math.atan2(to_target[1], to_target[0]) - heading) <= math.radians(15.5)
    assert info["sim_steps"] > 450  # longer than the 0.4 m straight line
