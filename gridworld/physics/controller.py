"""The reference's per-sim-step waypoint controller (docs/simulation.md §4.2-4.4) on pymunk joints.

Each sim step, after physics: detect whether the robot stopped (moved < 0.5 mm and turned < 1°
in the last step, or has been turning for > 100 steps), check collisions once the robot is more
than 5 mm from its start or stopped, then command the next pose: a 15° turn while the heading
error exceeds 15°, else 5 mm of travel towards the waypoint (the waypoint itself within 5 mm).
pybullet's constraint closes 20% of the commanded error per step (ERP 0.2), hence 1 mm and 3°
per step; here the drive joints pull the robot at velocity 0.2·error/dt within 10 N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gridworld.layouts import CUBE_SIZE
from gridworld.physics.planner import Plan
from gridworld.physics.world import SIM_DT, PhysicsWorld, RobotBody, end_effector_x, wrap_angle

DRIVE_STEP = 0.005  # metres commanded ahead per step
TURN_STEP = math.radians(15)  # commanded rotation per step while the heading error exceeds it
ERP = 0.2  # fraction of the commanded error the constraint closes per step
STOP_DISTANCE = 0.0005
STOP_TURN = math.radians(1)
MAX_TURNING_STEPS = 100
MAX_ACTION_STEPS = 3200


@dataclass
class Controller:
    """Motion state of one robot's current macro-action."""

    state: str = "idle"  # idle, moving, manipulating
    plan: Plan | None = None
    waypoint_index: int = 1
    prev_position: np.ndarray | None = None
    prev_heading: float | None = None
    sim_steps: int = 0
    turning_steps: int = 0
    manipulation_target: int = 0
    manipulation_steps: int = 0
    hit_obstacle: bool = False
    hit_robot: bool = False
    end_reason: str = ""  # arrived, collision, step_limit, manipulated
    extra: dict = field(default_factory=dict)

    def start(self, plan: Plan) -> None:
        """Begin following ``plan`` (resets every per-action counter and flag)."""
        self.state, self.plan, self.waypoint_index = "moving", plan, 1
        self.prev_position, self.prev_heading = None, None
        self.sim_steps, self.turning_steps = 0, 0
        self.manipulation_target = self.manipulation_steps = 0
        self.hit_obstacle = self.hit_robot = False
        self.end_reason = ""

    def start_manipulation(self, steps: int) -> None:
        """Hold still for ``steps`` sim steps (drop 30, throw 100)."""
        self.state, self.manipulation_target, self.manipulation_steps = "manipulating", steps, 0


def _check_collisions(ctrl: Controller, world: PhysicsWorld, robot: RobotBody) -> None:
    if robot.index in world.obstacle_contacts:
        ctrl.hit_obstacle = True
    if world.touches_robot(robot.index):
        ctrl.hit_robot = True


def _stopped(ctrl: Controller, position: np.ndarray, heading: float) -> bool:
    driving = float(np.linalg.norm(position - ctrl.prev_position)) > STOP_DISTANCE
    turning = abs(wrap_angle(heading - ctrl.prev_heading)) > STOP_TURN
    ctrl.turning_steps = ctrl.turning_steps + 1 if turning else 0
    return (not driving and not turning) or ctrl.turning_steps > MAX_TURNING_STEPS


def _monitor(ctrl: Controller, world: PhysicsWorld, robot: RobotBody) -> str:
    """After a sim step: '' to keep moving, else the reason the motion ended ('arrived', ...)."""
    position, heading = robot.position, robot.heading
    if ctrl.prev_position is None:
        return ""
    not_moving = _stopped(ctrl, position, heading)
    if np.linalg.norm(ctrl.plan.positions[0] - position) > DRIVE_STEP or not_moving:
        _check_collisions(ctrl, world, robot)
    if ctrl.hit_obstacle or ctrl.hit_robot:
        return "collision"
    if ctrl.sim_steps > MAX_ACTION_STEPS:
        return "step_limit"
    if not_moving:
        if ctrl.waypoint_index == len(ctrl.plan.positions) - 1:
            return "arrived"
        ctrl.waypoint_index += 1
    return ""


def _command(ctrl: Controller, robot: RobotBody) -> tuple[np.ndarray, float]:
    """The pose the reference would set as the constraint target for the next step."""
    position, heading = robot.position, robot.heading
    new_position, new_heading = position, heading
    diff = wrap_angle(ctrl.plan.headings[ctrl.waypoint_index] - heading)
    if abs(diff) > TURN_STEP:
        new_heading = heading + math.copysign(TURN_STEP, diff)
    else:
        waypoint = ctrl.plan.positions[ctrl.waypoint_index]
        d = waypoint - position
        if np.linalg.norm(d) < DRIVE_STEP:
            new_position = waypoint
        else:
            standoff = end_effector_x(robot.robot_type) + CUBE_SIZE / 2
            sign = math.copysign(1.0, np.linalg.norm(position - ctrl.plan.target) - standoff)
            new_heading = math.atan2(sign * d[1], sign * d[0])
            step = np.array([math.cos(new_heading), math.sin(new_heading)])
            new_position = position + sign * DRIVE_STEP * step
    return new_position, new_heading


def drive_towards(
    world: PhysicsWorld, robot: RobotBody, position: np.ndarray, heading: float
) -> None:
    """Set the drive joints so that ERP of the pose error is closed in the next step."""
    velocity = ERP * (position - robot.position) / SIM_DT
    angular = ERP * wrap_angle(heading - robot.heading) / SIM_DT
    world.set_drive(robot, velocity, angular)


def hold(world: PhysicsWorld, robot: RobotBody) -> None:
    """Hold the robot where it is (idle and manipulating robots)."""
    world.set_drive(robot, np.zeros(2), 0.0)


def controller_step(ctrl: Controller, world: PhysicsWorld, robot: RobotBody) -> str:
    """Advance one robot's controller after a sim step; returns the end reason or ''."""
    if ctrl.state == "idle":
        hold(world, robot)
        return ""
    ctrl.sim_steps += 1
    if ctrl.state == "manipulating":
        hold(world, robot)
        ctrl.manipulation_steps += 1
        if ctrl.manipulation_steps >= ctrl.manipulation_target:
            ctrl.state = "idle"
            return "manipulated"
        return ""
    reason = _monitor(ctrl, world, robot)
    if reason:
        ctrl.state, ctrl.end_reason = "idle", reason
        hold(world, robot)
        return reason
    drive_towards(world, robot, *_command(ctrl, robot))
    ctrl.prev_position, ctrl.prev_heading = robot.position, robot.heading
    return ""


def begin_motion(ctrl: Controller, world: PhysicsWorld, robot: RobotBody, plan: Plan) -> None:
    """Start a motion; as in the reference, the first command is issued after the next sim step."""
    ctrl.start(plan)
    hold(world, robot)
