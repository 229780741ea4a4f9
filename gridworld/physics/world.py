"""The pymunk space of one episode: static layout, robot bodies, cubes and contact bookkeeping.

Units are metres, seconds and kilograms in the reference's world frame (origin at the room
centre, x along the room length, headings counter-clockwise from +x). The static geometry comes
from ``gridworld.layouts`` so the physics and the grid world share one definition of every wall,
divider and fillet. The numbers of the reference (docs/simulation.md §1, §3.1, §12) are
collected here.

Contacts are recorded with ``space.on_collision`` pre-solve callbacks: after every ``step`` the
world knows which robots touched an obstacle and which pairs of robots touched (a robot's hook
box and carried cube belong to the robot). Contacts with free cubes are never recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymunk

from gridworld.layouts import CUBE_SIZE, Box, LayoutGeometry

ROBOT_TYPES = ("lifting", "pushing", "throwing", "rescue")
HOOKED_TYPES = ("lifting", "throwing", "rescue")

SIM_DT = 1.0 / 240.0  # pybullet's default fixed time step, one "sim step"
ROBOT_MASS = 0.18
HALF_WIDTH = 0.03  # the backpack disc radius and half the base width
BACKPACK_OFFSET = -0.0135  # disc centre and base rear edge, robot frame
BASE_LENGTH = {"lifting": 0.065, "pushing": 0.070, "throwing": 0.071, "rescue": 0.065}
HOOK_GAP = 0.001  # hook box starts 1 mm in front of the base ...
HOOK_LENGTH = 0.007  # ... is 7 mm long ...
HOOK_WIDTH = 0.018  # ... and 18 mm wide
CUBE_MASS = 0.024
FRICTION = 0.5
GRAVITY = 9.8
CONSTRAINT_MAX_FORCE = 10.0  # the reference's drive constraint, newtons
DRIVE_MAX_TORQUE = 1.0  # newton-metres; enough for 3 degrees per sim step, not a free parameter
# Top-down floor friction of a cube: mu m g, and the matching torque for a uniformly loaded
# square (mean lever arm 0.3826 a).
CUBE_FLOOR_FORCE = FRICTION * CUBE_MASS * GRAVITY
CUBE_FLOOR_TORQUE = CUBE_FLOOR_FORCE * 0.3826 * CUBE_SIZE
WALL_THICKNESS = 0.2
SOLVER_ITERATIONS = 30
COLLISION_SLOP = 2e-4  # metres of allowed overlap (pymunk's default 0.1 assumes pixels)

OBSTACLE, ROBOT, CUBE = 1, 2, 3  # collision types


def end_effector_x(robot_type: str) -> float:
    """Robot-frame x' of the robot's front (the reference's END_EFFECTOR_LOCATION)."""
    check_robot_type(robot_type)
    return BACKPACK_OFFSET + BASE_LENGTH[robot_type]


def robot_radius(robot_type: str) -> float:
    """The reference's RADIUS = sqrt(0.03² + EE²)."""
    return math.hypot(HALF_WIDTH, end_effector_x(robot_type))


def check_robot_type(robot_type: str) -> None:
    """Raise a ValueError naming the allowed robot types."""
    if robot_type not in ROBOT_TYPES:
        raise ValueError(f"unknown robot type {robot_type!r}; allowed: {', '.join(ROBOT_TYPES)}")


def _box_vertices(x0: float, x1: float, y0: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


@dataclass
class RobotBody:
    """One robot: its dynamic body, the kinematic control body and the drive joints."""

    index: int
    robot_type: str
    body: pymunk.Body
    control: pymunk.Body
    shapes: list[pymunk.Shape]
    carried_cube: int | None = None  # cube id while a lifting robot carries it
    carried_shape: pymunk.Shape | None = None

    @property
    def ray_blocking_shapes(self) -> list[pymunk.Shape]:
        """Shapes a pick-up ray at cube mid-height hits: body disc and base, not the 7 mm hook
        box below it nor a carried cube above it."""
        return self.shapes[:2]

    @property
    def position(self) -> np.ndarray:
        return settled_position(self.body)

    @property
    def heading(self) -> float:
        return wrap_angle(self.body.angle + self.body.angular_velocity * SIM_DT)


@dataclass
class Cube:
    """One cube; ``state`` is 'free', 'carried', 'flying' (thrown), 'delivered' or 'removed'."""

    index: int
    body: pymunk.Body
    shape: pymunk.Shape
    joints: tuple[pymunk.Constraint, pymunk.Constraint]
    state: str = "free"

    @property
    def position(self) -> np.ndarray:
        return settled_position(self.body)


def settled_position(body: pymunk.Body) -> np.ndarray:
    """Where ``body`` is at the end of the current sim step.

    Chipmunk integrates positions at the start of a step with the velocities solved in the
    previous one, so right after ``space.step`` a body's velocity is one step ahead of its
    position. Reading poses as position + velocity·dt gives the pose pybullet would report
    after the same step (the drive command of step k moves the robot in step k + 1).
    """
    x, y = body.position
    vx, vy = body.velocity
    return np.array([x + vx * SIM_DT, y + vy * SIM_DT], dtype=np.float64)


def wrap_angle(angle: float) -> float:
    """Angle in (-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


@dataclass
class PhysicsWorld:
    """A pymunk space holding one layout, its robots and its cubes.

    Build it with ``PhysicsWorld.build(geometry)``, then ``add_robot`` and ``add_cube``.
    """

    geometry: LayoutGeometry
    space: pymunk.Space
    robots: list[RobotBody] = field(default_factory=list)
    cubes: list[Cube] = field(default_factory=list)
    shape_robot: dict[pymunk.Shape, int] = field(default_factory=dict)
    obstacle_contacts: set[int] = field(default_factory=set)
    robot_contacts: set[tuple[int, int]] = field(default_factory=set)
    sim_steps: int = 0

    @classmethod
    def build(cls, geometry: LayoutGeometry) -> PhysicsWorld:
        """An empty space with the walls, dividers and fillets of ``geometry``."""
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.iterations = SOLVER_ITERATIONS
        space.collision_slop = COLLISION_SLOP
        world = cls(geometry=geometry, space=space)
        world._add_static_layout()
        space.on_collision(ROBOT, OBSTACLE, pre_solve=world._on_robot_obstacle)
        space.on_collision(ROBOT, ROBOT, pre_solve=world._on_robot_robot)
        return world

    # ---------------------------------------------------------------- static layout
    def _add_static(self, vertices: list[tuple[float, float]]) -> None:
        shape = pymunk.Poly(self.space.static_body, vertices)
        shape.friction = FRICTION
        shape.elasticity = 0.0
        shape.collision_type = OBSTACLE
        self.space.add(shape)

    def _add_static_layout(self) -> None:
        room, t = self.geometry.room, WALL_THICKNESS
        walls = [
            Box(room.x_min - t, room.x_max + t, room.y_max, room.y_max + t),
            Box(room.x_min - t, room.x_max + t, room.y_min - t, room.y_min),
            Box(room.x_min - t, room.x_min, room.y_min - t, room.y_max + t),
            Box(room.x_max, room.x_max + t, room.y_min - t, room.y_max + t),
        ]
        for box in (*walls, *self.geometry.dividers):
            self._add_static(_box_vertices(box.x_min, box.x_max, box.y_min, box.y_max))
        for fillet in self.geometry.fillets:
            poly = fillet.polygon()  # corner, then the three-chord polyline: a fan of triangles
            for k in range(1, len(poly) - 1):
                self._add_static([tuple(poly[0]), tuple(poly[k]), tuple(poly[k + 1])])

    # ---------------------------------------------------------------- robots
    def add_robot(self, robot_type: str, x: float, y: float, heading: float) -> RobotBody:
        """Add a robot of ``robot_type`` with its origin at (x, y), facing ``heading``."""
        check_robot_type(robot_type)
        ee = end_effector_x(robot_type)
        length = ee - BACKPACK_OFFSET + HALF_WIDTH
        moment = ROBOT_MASS * (length**2 + (2 * HALF_WIDTH) ** 2) / 12
        body = pymunk.Body(ROBOT_MASS, moment)
        body.position, body.angle = (x, y), heading
        shapes: list[pymunk.Shape] = [
            pymunk.Circle(body, HALF_WIDTH, offset=(BACKPACK_OFFSET, 0.0)),
            pymunk.Poly(body, _box_vertices(BACKPACK_OFFSET, ee, -HALF_WIDTH, HALF_WIDTH)),
        ]
        if robot_type in HOOKED_TYPES:
            x0, x1 = ee + HOOK_GAP, ee + HOOK_GAP + HOOK_LENGTH
            shapes.append(pymunk.Poly(body, _box_vertices(x0, x1, -HOOK_WIDTH / 2, HOOK_WIDTH / 2)))
        control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        control.position, control.angle = (x, y), heading
        pivot = pymunk.PivotJoint(control, body, (0.0, 0.0), (0.0, 0.0))
        gear = pymunk.GearJoint(control, body, 0.0, 1.0)
        pivot.max_bias, pivot.max_force = 0.0, CONSTRAINT_MAX_FORCE
        gear.max_bias, gear.max_force = 0.0, DRIVE_MAX_TORQUE
        robot = RobotBody(len(self.robots), robot_type, body, control, shapes)
        for shape in shapes:
            self._register_robot_shape(robot, shape)
        self.space.add(body, control, *shapes, pivot, gear)
        self.robots.append(robot)
        return robot

    def _register_robot_shape(self, robot: RobotBody, shape: pymunk.Shape) -> None:
        shape.friction, shape.elasticity = FRICTION, 0.0
        shape.collision_type = ROBOT
        self.shape_robot[shape] = robot.index

    def set_drive(self, robot: RobotBody, velocity: np.ndarray, angular_velocity: float) -> None:
        """Velocities the drive joints pull the robot towards (within their force limits)."""
        robot.control.position = robot.body.position
        robot.control.angle = robot.body.angle
        robot.control.velocity = (float(velocity[0]), float(velocity[1]))
        robot.control.angular_velocity = float(angular_velocity)

    def teleport_robot(self, robot: RobotBody, x: float, y: float, heading: float) -> None:
        """Put a robot at a pose with zero velocity (used to replay another simulator's state)."""
        robot.body.position, robot.body.angle = (x, y), heading
        robot.body.velocity, robot.body.angular_velocity = (0.0, 0.0), 0.0
        self.set_drive(robot, np.zeros(2), 0.0)
        self.space.reindex_shapes_for_body(robot.body)

    # ---------------------------------------------------------------- cubes
    def add_cube(self, x: float, y: float, angle: float = 0.0) -> Cube:
        """Add a free cube at (x, y) with floor friction joints to the static body."""
        half = CUBE_SIZE / 2
        moment = pymunk.moment_for_box(CUBE_MASS, (CUBE_SIZE, CUBE_SIZE))
        body = pymunk.Body(CUBE_MASS, moment)
        body.position, body.angle = (x, y), angle
        shape = pymunk.Poly(body, _box_vertices(-half, half, -half, half))
        shape.friction, shape.elasticity = FRICTION, 0.0
        shape.collision_type = CUBE
        pivot = pymunk.PivotJoint(self.space.static_body, body, (0.0, 0.0), (0.0, 0.0))
        gear = pymunk.GearJoint(self.space.static_body, body, 0.0, 1.0)
        pivot.max_bias, pivot.max_force = 0.0, CUBE_FLOOR_FORCE
        gear.max_bias, gear.max_force = 0.0, CUBE_FLOOR_TORQUE
        cube = Cube(len(self.cubes), body, shape, (pivot, gear))
        self.space.add(body, shape, pivot, gear)
        self.cubes.append(cube)
        return cube

    def take_cube_off_floor(self, cube: Cube, state: str) -> None:
        """Remove a free cube's body from the space (carried, flying, delivered or removed)."""
        if cube.body.space is not None:
            self.space.remove(cube.body, cube.shape, *cube.joints)
        cube.state = state

    def put_cube_on_floor(self, cube: Cube, x: float, y: float, angle: float) -> None:
        """Place a cube that is off the floor back as a free cube at rest."""
        cube.body.position, cube.body.angle = (x, y), angle
        cube.body.velocity, cube.body.angular_velocity = (0.0, 0.0), 0.0
        if cube.body.space is None:
            self.space.add(cube.body, cube.shape, *cube.joints)
        self.space.reindex_shapes_for_body(cube.body)
        cube.state = "free"

    def free_cube_positions(self) -> np.ndarray:
        """f64[n, 2] centres of the free cubes (in cube-index order of ``free_cube_ids``)."""
        return np.array([c.position for c in self.cubes if c.state == "free"]).reshape(-1, 2)

    def free_cube_ids(self) -> list[int]:
        return [c.index for c in self.cubes if c.state == "free"]

    # ---------------------------------------------------------------- stepping and contacts
    def _on_robot_obstacle(
        self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object
    ) -> None:
        for shape in arbiter.shapes:
            if shape in self.shape_robot:
                self.obstacle_contacts.add(self.shape_robot[shape])

    def _on_robot_robot(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        a, b = (self.shape_robot.get(s) for s in arbiter.shapes)
        if a is not None and b is not None and a != b:
            self.robot_contacts.add((min(a, b), max(a, b)))

    def step(self) -> None:
        """One sim step of 1/240 s; refreshes the contact sets."""
        self.obstacle_contacts.clear()
        self.robot_contacts.clear()
        self.space.step(SIM_DT)
        self.sim_steps += 1

    def touches_robot(self, index: int) -> bool:
        """Robot ``index`` touched another robot in the last step."""
        return any(index in pair for pair in self.robot_contacts)

    def overlaps(self, shape: pymunk.Shape, types: tuple[int, ...]) -> bool:
        """Whether ``shape`` (not in the space) overlaps any shape of the given collision types."""
        for hit in self.space.shape_query(shape):
            if hit.shape is None or hit.shape.body is shape.body:
                continue
            if hit.shape.collision_type in types:
                if hit.contact_point_set.points and hit.contact_point_set.points[0].distance < 0:
                    return True
        return False
