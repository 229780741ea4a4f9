"""End-effector actions as the reference does them (docs/simulation.md §5), as discrete teleports.

* pick-up ray: 4.4 cm from the planned final front point along the final heading; hits a free cube.
* lift: the cube becomes a shape of the robot, centre 0.0665 m ahead of the origin (lifting).
* drop: the cube reappears 0.0815 m ahead of the origin (delivered at once if that passes the
  receptacle test), 30 sim steps.
* throw: 100 sim steps; the landing point relative to the thrower is drawn from the measured
  distribution (0.227 ± 0.040 m behind, lateral N(0, 0.06)) and clipped by walls, dividers
  and robots along the flight line; the cube lands at the end of the 100 steps.
* rescue: the cube is removed at once.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk

from gridworld.layouts import CUBE_SIZE
from gridworld.physics.planner import Plan
from gridworld.physics.world import (
    BACKPACK_OFFSET,
    CUBE,
    OBSTACLE,
    ROBOT,
    Cube,
    PhysicsWorld,
    RobotBody,
    end_effector_x,
)

PICKUP_RAY = CUBE_SIZE  # END_EFFECTOR_DIST_THRESHOLD
HOOK_THICKNESS = 0.008
LIFTED_OFFSET = -0.007  # the lifted cube moves 7 mm back towards the robot
ARRIVAL_TOLERANCE = 0.005  # the pick-up fires only within 5 mm of the planned final position
DROP_STEPS = 30
THROW_STEPS = 100
THROW_BACK_MEAN, THROW_BACK_STD = 0.227, 0.040  # measured landing distance behind the thrower
THROW_LATERAL_STD = 0.06
SEARCH_STEP = 0.005  # metres, when backing a landing/drop point off an obstacle


def _unit(heading: float) -> np.ndarray:
    return np.array([math.cos(heading), math.sin(heading)])


def ray_test_cube(world: PhysicsWorld, robot: RobotBody, plan: Plan) -> int | None:
    """Index of the free cube hit by the pick-up ray from the planned final pose, or None."""
    end, heading = plan.positions[-1], float(plan.headings[-1])
    start = end + end_effector_x(robot.robot_type) * _unit(heading)
    stop = start + PICKUP_RAY * _unit(heading)
    filt = pymunk.ShapeFilter()
    blocking = {s for r in world.robots if r is not robot for s in r.ray_blocking_shapes}
    hits = world.space.segment_query(tuple(start), tuple(stop), 0.0, filt)
    hits = [h for h in hits if h.shape is not None]
    hits = [h for h in hits if h.shape.collision_type != ROBOT or h.shape in blocking]
    hits.sort(key=lambda h: h.alpha)
    if not hits or hits[0].shape.collision_type != CUBE:
        return None  # the first body on the ray must be a free cube
    for cube in world.cubes:
        if cube.shape is hits[0].shape and cube.state == "free":
            return cube.index
    return None


def lift(world: PhysicsWorld, robot: RobotBody, cube: Cube) -> None:
    """Attach ``cube`` to ``robot``: it leaves the floor and becomes part of the robot."""
    world.take_cube_off_floor(cube, "carried")
    centre = end_effector_x(robot.robot_type) + LIFTED_OFFSET + CUBE_SIZE / 2
    half = CUBE_SIZE / 2
    verts = [
        (centre - half, -half),
        (centre + half, -half),
        (centre + half, half),
        (centre - half, half),
    ]
    shape = pymunk.Poly(robot.body, verts)
    world._register_robot_shape(robot, shape)
    world.space.add(shape)
    robot.carried_cube, robot.carried_shape = cube.index, shape


def carried_cube_position(robot: RobotBody) -> np.ndarray:
    """World centre of the cube a lifting robot carries."""
    centre = end_effector_x(robot.robot_type) + LIFTED_OFFSET + CUBE_SIZE / 2
    return robot.position + centre * _unit(robot.heading)


def _detach(world: PhysicsWorld, robot: RobotBody) -> Cube:
    cube = world.cubes[robot.carried_cube]
    world.space.remove(robot.carried_shape)
    del world.shape_robot[robot.carried_shape]
    robot.carried_cube, robot.carried_shape = None, None
    return cube


def body_fits(world: PhysicsWorld, point: np.ndarray, angle: float, avoid: tuple[int, ...]) -> bool:
    """Whether a cube-sized probe at ``point`` (m) and ``angle`` (rad) touches no shape whose
    collision type is in ``avoid``."""
    probe = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    probe.position, probe.angle = tuple(point), angle
    half = CUBE_SIZE / 2
    shape = pymunk.Poly(probe, [(-half, -half), (half, -half), (half, half), (-half, half)])
    return not world.overlaps(shape, avoid)


def free_spot_along(
    world: PhysicsWorld, start: np.ndarray, end: np.ndarray, angle: float, avoid: tuple[int, ...]
) -> np.ndarray:
    """The point nearest ``end`` on the segment end → start where a cube fits without overlap."""
    length = float(np.linalg.norm(end - start))
    n = max(1, int(math.ceil(length / SEARCH_STEP)))
    for k in range(n + 1):
        point = end + (start - end) * (k / n)
        if body_fits(world, point, angle, avoid):
            return point
    return start.copy()


def drop(world: PhysicsWorld, robot: RobotBody) -> tuple[Cube, bool]:
    """Release the carried cube ahead of the robot; returns it and whether it was delivered."""
    cube = _detach(world, robot)
    offset = end_effector_x(robot.robot_type) + HOOK_THICKNESS + CUBE_SIZE / 2
    point = robot.position + offset * _unit(robot.heading)
    if bool(world.geometry.is_delivered(point[0], point[1])):
        cube.state = "delivered"
        cube.body.position = tuple(point)
        return cube, True
    near = robot.position + (end_effector_x(robot.robot_type) + CUBE_SIZE / 2) * _unit(
        robot.heading
    )
    spot = free_spot_along(world, near, point, robot.heading, (OBSTACLE,))
    world.put_cube_on_floor(cube, spot[0], spot[1], robot.heading)
    return cube, False


def draw_throw(rng: np.random.Generator) -> tuple[float, float]:
    """(metres behind, metres to the left) of a throw's landing point, from the measured law."""
    return float(rng.normal(THROW_BACK_MEAN, THROW_BACK_STD)), float(
        rng.normal(0.0, THROW_LATERAL_STD)
    )


def start_throw(
    world: PhysicsWorld, robot: RobotBody, cube: Cube, draw: tuple[float, float]
) -> np.ndarray:
    """Take ``cube`` into the air; its nominal landing point (world, before clipping).

    ``draw`` = (metres behind, metres to the left), e.g. from ``draw_throw``.
    """
    world.take_cube_off_floor(cube, "flying")
    back, lateral = draw
    h = robot.heading
    forward, left = _unit(h), _unit(h + math.pi / 2)
    return robot.position - back * forward + lateral * left


def finish_throw(world: PhysicsWorld, robot: RobotBody, cube: Cube, landing: np.ndarray) -> bool:
    """Land the thrown cube (clipped by obstacles and robots); returns whether it was delivered."""
    origin = robot.position + BACKPACK_OFFSET * _unit(robot.heading)
    hits = world.space.segment_query(
        tuple(origin), tuple(landing), CUBE_SIZE / 2, pymunk.ShapeFilter()
    )
    alphas = [h.alpha for h in hits if h.shape is not None and h.shape.collision_type == OBSTACLE]
    end = origin + (landing - origin) * min([1.0, *alphas])
    spot = free_spot_along(world, origin, end, robot.heading, (OBSTACLE, ROBOT))
    if bool(world.geometry.is_delivered(spot[0], spot[1])):
        cube.state = "delivered"
        cube.body.position = tuple(spot)
        return True
    world.put_cube_on_floor(cube, spot[0], spot[1], robot.heading)
    return False


def rescue(world: PhysicsWorld, cube: Cube) -> None:
    """Remove a cube (counted as rescued by the caller)."""
    world.take_cube_off_floor(cube, "removed")
