"""Macro-action environment over the pymunk world: the grid world's interface, continuous physics.

One ``step`` gives every deciding robot a new macro-action (a target point and an end-effector
channel), then runs 1/240 s sim steps (physics, then every robot's reference controller) until at
least one robot is idle; every idle robot then decides (the grid world's asynchronous rule: all idle
robots decide together). Rewards, episode end and metrics follow docs/simulation.md §8-§9: own
deliveries +1, obstacle -0.25, robot -1.0, 2.0 x shortest-path progress (lifting: carried cube,
throwing: thrown cube, pushing: every free cube credited to the nearest robot if it pushes),
pointless drop -0.25; done when every cube is delivered (rescued) or after 100 x N robot decisions
without a delivery; the clock counts sim steps (seconds = steps / 240).

Usage::

    env = PhysicsEnv("SmallEmpty", ("lifting",) * 4)
    obs = env.reset(np.random.default_rng())
    obs, reward, terminated, truncated, info = env.step_targets({0: (np.array([0.2, 0.1]), 0)})
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gridworld.constants import (  # the reward and episode-end constants both simulators share
    INACTIVITY_PER_ROBOT,
    OBSTACLE_PENALTY,
    PARTIAL_SCALE,
    POINTLESS_DROP_PENALTY,
    ROBOT_PENALTY,
    SUCCESS_REWARD,
)
from gridworld.layouts import CUBE_SIZE, LAYOUTS, layout_geometry, offset_choices
from gridworld.physics import effectors as fx
from gridworld.physics.controller import Controller, begin_motion, controller_step, hold
from gridworld.physics.planner import PlanningGrid, plan, planning_grid
from gridworld.physics.world import (
    CUBE,
    OBSTACLE,
    ROBOT,
    SIM_DT,
    PhysicsWorld,
    check_robot_type,
    robot_radius,
)

SETTLE_MAX_STEPS = 800
SETTLE_MOTION = 0.0005
SPAWN_TRIES = 10_000


@dataclass
class Task:
    """Bookkeeping of one robot's current macro-action (reward terms and end-effector state)."""

    channel: int = 0
    potential_cube: int | None = None
    successes: int = 0  # rewarded deliveries of this robot
    delivered: int = 0  # every delivery this robot made (metric), rewarded or not
    progress: float = 0.0  # metres of shortest-path progress to credit
    pointless_drop: bool = False
    throw_cube: int | None = None
    throw_landing: np.ndarray | None = None
    throw_draw: tuple[float, float] | None = None  # given landing offset (behind, left)
    carry_ref: float = 0.0  # receptacle distance of the carried cube at its last credit
    active: bool = False
    start_position: np.ndarray = field(default_factory=lambda: np.zeros(2))
    start_step: int = 0


@dataclass
class PhysicsObs:
    """Raw state returned by the physics env (``render_obs`` turns it into grid observations)."""

    robot_pose: np.ndarray  # f64[N, 3] x, y, heading
    carrying: np.ndarray  # i64[N] carried cube index, -1 when none
    cube_pos: np.ndarray  # f64[M, 2] cube centres (last position for delivered cubes)
    cube_state: list[str]  # per cube: free, carried, flying, delivered, removed
    decide: np.ndarray  # bool[N]


class PhysicsEnv:
    """Pymunk reference environment of one layout and team."""

    def __init__(
        self,
        layout: str,
        team: tuple[str, ...],
        rescue: bool | None = None,
        min_action_sim_steps: float = 0.0,
    ) -> None:
        """``min_action_sim_steps`` > 0 keeps a robot that finished early waiting (still) until
        its macro-action has lasted that long: 1000 / cells_per_metre reproduces the grid
        world's clock, where every macro-action lasts at least one primitive step; the
        reference (and the default, 0) lets a no-op action end after ~2 sim steps."""
        if min_action_sim_steps < 0:
            raise ValueError(f"min_action_sim_steps must be >= 0, got {min_action_sim_steps}")
        self.min_action_sim_steps = float(min_action_sim_steps)
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; allowed: {', '.join(LAYOUTS)}")
        if not team:
            raise ValueError("team must name at least one robot type")
        for robot_type in team:
            check_robot_type(robot_type)
        all_rescue = all(t == "rescue" for t in team)
        if any(t == "rescue" for t in team) and not all_rescue:
            raise ValueError(f"rescue robots cannot be mixed with other types, got {team}")
        self.layout, self.team = layout, tuple(team)
        self.rescue = all_rescue if rescue is None else rescue
        self.n_robots = len(team)
        self.world: PhysicsWorld | None = None
        self._rng: np.random.Generator | None = None

    # ---------------------------------------------------------------- reset
    def _new_world(self, offsets: tuple[float, float]) -> None:
        self.offsets = offsets
        self.geometry = layout_geometry(self.layout, *offsets, with_receptacle=not self.rescue)
        self.world = PhysicsWorld.build(self.geometry)
        self.controllers = [Controller() for _ in self.team]
        self.tasks = [Task() for _ in self.team]
        self.clock_sim_steps = 0
        self.decisions = self.inactivity = 0
        self.cubes_delivered = self.robot_collisions = self.obstacle_collisions = 0
        self.decide = np.ones(self.n_robots, dtype=bool)

    def grid(self, index: int) -> PlanningGrid:
        """Planning grid of robot ``index`` (its own C-space)."""
        return planning_grid(self.layout, self.offsets, self.team[index], not self.rescue)

    def reset(self, rng: np.random.Generator) -> PhysicsObs:
        """Random episode: snapped offsets, cubes, then robots, as the reference spawns them."""
        choices = offset_choices(self.layout)
        self._new_world(tuple(choices[rng.integers(len(choices))]))
        for _ in range(self.geometry.n_cubes):
            self._spawn_cube(rng)
        for robot_type in self.team:
            self._spawn_robot(robot_type, rng)
        self.settle()
        return self.observe()

    def reset_to(
        self,
        offsets: tuple[float, float],
        robot_poses: np.ndarray,
        cube_positions: np.ndarray,
        settle: bool = True,
        cube_states: list[str] | None = None,
        carrying: np.ndarray | None = None,
    ) -> PhysicsObs:
        """Episode from given poses (f[N, 3] x, y, heading) and cube centres (f[M, 2]).

        ``cube_states`` (per cube 'free' or 'delivered'; default all free) and ``carrying``
        (per robot the index of the cube it lifts, -1 for none) replay another simulator's
        state; a carried cube is snapped onto its lifter.
        """
        if len(robot_poses) != self.n_robots:
            raise ValueError(f"need {self.n_robots} robot poses, got {len(robot_poses)}")
        self._new_world(tuple(float(v) for v in offsets))
        cubes = np.asarray(cube_positions, float).reshape(-1, 2)
        states = ["free"] * len(cubes) if cube_states is None else list(cube_states)
        for (x, y), state in zip(cubes, states, strict=True):
            if state not in ("free", "delivered"):
                raise ValueError(f"cube state {state!r} not allowed; use 'free' or 'delivered'")
            cube = self.world.add_cube(x, y)
            if state == "delivered":
                self.world.take_cube_off_floor(cube, "delivered")
                self.cubes_delivered += 1
        for robot_type, (x, y, h) in zip(self.team, robot_poses, strict=True):
            self.world.add_robot(robot_type, float(x), float(y), float(h))
        lifted = [] if carrying is None else list(carrying)
        for index, cube_index in enumerate(lifted):
            if cube_index >= 0:
                if self.team[index] != "lifting":
                    raise ValueError(
                        f"only lifting robots carry; robot {index} is {self.team[index]}"
                    )
                robot, cube = self.world.robots[index], self.world.cubes[cube_index]
                fx.lift(self.world, robot, cube)
                self.tasks[index].carry_ref = self._recep(index, fx.carried_cube_position(robot))
        if settle:
            self.settle()
        return self.observe()

    def _spawn_cube(self, rng: np.random.Generator) -> None:
        region = self.geometry.cube_region.shrunk(CUBE_SIZE / 2)
        for _ in range(SPAWN_TRIES):
            x, y = rng.uniform(region.x_min, region.x_max), rng.uniform(region.y_min, region.y_max)
            angle = rng.uniform(-math.pi, math.pi)
            if self.geometry.is_delivered(x, y):
                continue
            if fx.body_fits(self.world, np.array([x, y]), angle, (OBSTACLE, CUBE)):
                self.world.add_cube(x, y, angle)
                return
        raise RuntimeError(f"no room for a cube in {self.layout}")

    def _spawn_robot(self, robot_type: str, rng: np.random.Generator) -> None:
        region = self.geometry.robot_region.shrunk(robot_radius(robot_type))
        for _ in range(SPAWN_TRIES):
            x, y = rng.uniform(region.x_min, region.x_max), rng.uniform(region.y_min, region.y_max)
            robot = self.world.add_robot(robot_type, x, y, rng.uniform(-math.pi, math.pi))
            if not any(self._robot_overlaps(robot.index)):
                return
            self._remove_last_robot()
        raise RuntimeError(f"no room for a {robot_type} robot in {self.layout}")

    def _robot_overlaps(self, index: int) -> list[bool]:
        robot = self.world.robots[index]
        return [self.world.overlaps(s, (OBSTACLE, ROBOT, CUBE)) for s in robot.shapes]

    def robot_overlaps(self, index: int, types: tuple[int, ...] = (OBSTACLE,)) -> bool:
        """Whether robot ``index``'s body (hook box, carried cube) penetrates a shape of the
        given collision types (default: walls, dividers, fillets)."""
        robot = self.world.robots[index]
        shapes = robot.shapes + ([robot.carried_shape] if robot.carried_shape else [])
        return any(self.world.overlaps(s, types) for s in shapes)

    def _remove_last_robot(self) -> None:
        robot = self.world.robots.pop()
        for shape in robot.shapes:
            del self.world.shape_robot[shape]
        self.world.space.remove(robot.body, robot.control, *robot.shapes, *robot.body.constraints)

    def settle(self) -> int:
        """Run physics with every robot held until nothing moves > 0.5 mm (at most 800 steps)."""
        for robot in self.world.robots:
            hold(self.world, robot)
        for k in range(SETTLE_MAX_STEPS):
            before = self._movable_positions()
            self.world.step()
            if np.abs(self._movable_positions() - before).max(initial=0.0) <= SETTLE_MOTION:
                return k + 1
        return SETTLE_MAX_STEPS

    def _movable_positions(self) -> np.ndarray:
        bodies = [r.body for r in self.world.robots]
        bodies += [c.body for c in self.world.cubes if c.state == "free"]
        return np.array([tuple(b.position) for b in bodies]).reshape(-1, 2)

    # ---------------------------------------------------------------- observation
    def observe(self) -> PhysicsObs:
        robots = self.world.robots
        return PhysicsObs(
            robot_pose=np.array([[*r.position, r.heading] for r in robots]),
            carrying=np.array([-1 if r.carried_cube is None else r.carried_cube for r in robots]),
            cube_pos=np.array([self._cube_position(c.index) for c in self.world.cubes]).reshape(
                -1, 2
            ),
            cube_state=[c.state for c in self.world.cubes],
            decide=self.decide.copy(),
        )

    def _cube_position(self, index: int) -> np.ndarray:
        cube = self.world.cubes[index]
        if cube.state == "carried":
            holder = next(r for r in self.world.robots if r.carried_cube == index)
            return fx.carried_cube_position(holder)
        return cube.position

    # ---------------------------------------------------------------- actions
    def start_action(
        self,
        index: int,
        target: np.ndarray,
        channel: int,
        throw_draw: tuple[float, float] | None = None,
    ) -> None:
        """Give robot ``index`` a macro-action: end effector to ``target`` (world, metres)."""
        robot_type = self.team[index]
        n_channels = 1 if robot_type == "pushing" else 2
        if channel not in range(n_channels):
            raise ValueError(f"channel {channel} not allowed for a {robot_type} robot")
        robot, ctrl = self.world.robots[index], self.controllers[index]
        motion = plan(self.grid(index), robot_type, robot.position, robot.heading, target)
        task = self.tasks[index]
        keep_ref = task.carry_ref
        self.tasks[index] = task = Task(channel=channel, carry_ref=keep_ref, active=True)
        task.throw_draw = throw_draw
        task.start_position, task.start_step = robot.position, self.clock_sim_steps
        arm = channel == 1 and robot.carried_cube is None
        task.potential_cube = fx.ray_test_cube(self.world, robot, motion) if arm else None
        begin_motion(ctrl, self.world, robot, motion)
        self.decide[index] = False
        self.decisions += 1
        self.inactivity += 1

    def step_targets(
        self,
        targets: dict[int, tuple[np.ndarray, int]],
        rng: np.random.Generator | None = None,
        throw_draws: dict[int, tuple[float, float]] | None = None,
    ) -> tuple:
        """Start the given robots' macro-actions, run until some robot is idle; gym-like tuple.

        ``targets`` maps every deciding robot to (target point, channel). Throws take their
        landing offset from ``throw_draws[robot]`` (metres behind, metres left) when given,
        else draw it from ``rng`` (a numpy Generator); one of them is needed for throws.
        Returns (PhysicsObs, rewards f64[N], terminated, truncated, info).
        """
        missing = [i for i in np.flatnonzero(self.decide) if i not in targets]
        if missing:
            raise ValueError(f"robots {missing} must decide now; got actions for {sorted(targets)}")
        for index, (target, channel) in targets.items():
            if not self.decide[index]:
                raise ValueError(f"robot {index} is busy and cannot take a new action")
            draw = None if throw_draws is None else throw_draws.get(index)
            self.start_action(index, np.asarray(target, float), int(channel), draw)
        if rng is not None:
            self._rng = rng
        before = {c.index: c.position for c in self.world.cubes if c.state == "free"}
        steps = self._run_until_idle()
        delivered = self._process_cubes(before)
        return self._finish_step(steps, delivered)

    # ---------------------------------------------------------------- simulation
    def _run_until_idle(self) -> int:
        steps = 0
        while not any(self._ready(i, steps) for i in range(self.n_robots)):
            self.world.step()
            steps += 1
            for index, ctrl in enumerate(self.controllers):
                reason = controller_step(ctrl, self.world, self.world.robots[index])
                if reason:
                    self._on_motion_end(index, reason)
        self.clock_sim_steps += steps
        return steps

    def _ready(self, index: int, pending_steps: int) -> bool:
        """Idle and past the minimum action duration (``pending_steps`` not yet on the clock)."""
        if self.controllers[index].state != "idle":
            return False
        task = self.tasks[index]
        if not task.active:
            return True
        elapsed = self.clock_sim_steps + pending_steps - task.start_step
        return elapsed >= self.min_action_sim_steps - 1e-9

    def _on_motion_end(self, index: int, reason: str) -> None:
        robot, task, ctrl = self.world.robots[index], self.tasks[index], self.controllers[index]
        if reason == "arrived":
            self._done_moving(index)
        elif reason == "manipulated" and task.throw_cube is not None:
            cube = self.world.cubes[task.throw_cube]
            if fx.finish_throw(self.world, robot, cube, task.throw_landing):
                self._credit_delivery(index, rewarded=True)
            task.progress += self._recep(index, task.carry_ref) - self._recep(index, cube.position)
            task.throw_cube = None
        del ctrl

    def _recep(self, index: int, point_or_value) -> float:
        if np.isscalar(point_or_value):
            return float(point_or_value)
        if self.rescue:
            return 0.0
        return self.grid(index).distance_to_receptacle(np.asarray(point_or_value))

    def _done_moving(self, index: int) -> None:
        robot, task, ctrl = self.world.robots[index], self.tasks[index], self.controllers[index]
        robot_type = self.team[index]
        if robot_type == "lifting" and robot.carried_cube is not None:
            here = self._recep(index, fx.carried_cube_position(robot))
            task.progress += task.carry_ref - here
            task.carry_ref = here
            if task.channel == 1:
                _, delivered = fx.drop(self.world, robot)
                if delivered:
                    self._credit_delivery(index, rewarded=True)
                else:
                    task.pointless_drop = True
                ctrl.start_manipulation(fx.DROP_STEPS)
            return
        if task.potential_cube is None or robot_type == "pushing":
            return
        if np.linalg.norm(robot.position - ctrl.plan.positions[-1]) >= fx.ARRIVAL_TOLERANCE:
            return
        cube_id = fx.ray_test_cube(self.world, robot, ctrl.plan)
        if cube_id is None:
            return
        cube = self.world.cubes[cube_id]
        if robot_type == "lifting":
            task.carry_ref = self._recep(index, cube.position)
            fx.lift(self.world, robot, cube)
        elif robot_type == "throwing":
            task.carry_ref = self._recep(index, cube.position)
            task.throw_cube = cube_id
            draw = self._throw_draw(index)
            task.throw_landing = fx.start_throw(self.world, robot, cube, draw)
            ctrl.start_manipulation(fx.THROW_STEPS)
        else:
            fx.rescue(self.world, cube)
            self._credit_delivery(index, rewarded=True)

    def _throw_draw(self, index: int) -> tuple[float, float]:
        if self.tasks[index].throw_draw is not None:
            return self.tasks[index].throw_draw
        if self._rng is None:
            raise ValueError("a numpy Generator (rng=...) or throw_draws is needed to throw")
        return fx.draw_throw(self._rng)

    def _credit_delivery(self, index: int, rewarded: bool) -> None:
        task = self.tasks[index]
        task.delivered += 1
        task.successes += int(rewarded)
        self.cubes_delivered += 1

    def _nearest_robot(self, point: np.ndarray) -> int:
        d = [np.linalg.norm(r.position - point) for r in self.world.robots]
        return int(np.argmin(d))

    def _process_cubes(self, before: dict[int, np.ndarray]) -> int:
        """Env-step end: receptacle deliveries of free cubes and pushing progress credit."""
        delivered = 0
        for cube in self.world.cubes:
            if cube.state != "free":
                continue
            p = cube.position
            nearest = self._nearest_robot(p)
            pusher = self.team[nearest] == "pushing"
            if pusher and cube.index in before:
                task = self.tasks[nearest]
                task.progress += self._recep(nearest, before[cube.index]) - self._recep(nearest, p)
            if bool(self.geometry.is_delivered(p[0], p[1])):
                self.world.take_cube_off_floor(cube, "delivered")
                self._credit_delivery(nearest, rewarded=pusher)
                delivered += 1
        return delivered

    def _finish_step(self, steps: int, delivered_free: int) -> tuple:
        rewards = np.zeros(self.n_robots)
        ended = np.zeros(self.n_robots, dtype=bool)
        any_delivery = delivered_free > 0
        done_cubes = all(c.state in ("delivered", "removed") for c in self.world.cubes)
        for index, task in enumerate(self.tasks):
            ready = self._ready(index, 0)
            any_delivery |= task.delivered > 0 and ready and task.active
            if ready and task.active:
                rewards[index] = self._close_task(index)
                ended[index] = True
        if any_delivery:
            self.inactivity = 0
        terminated = done_cubes
        truncated = not terminated and self.inactivity >= INACTIVITY_PER_ROBOT * self.n_robots
        self.decide = np.array([self._ready(i, 0) for i in range(self.n_robots)])
        info = self._info(steps, ended)
        return self.observe(), rewards, terminated, truncated, info

    def _close_task(self, index: int) -> float:
        task, ctrl = self.tasks[index], self.controllers[index]
        task.active = False
        self.robot_collisions += int(ctrl.hit_robot)
        self.obstacle_collisions += int(ctrl.hit_obstacle)
        reward = SUCCESS_REWARD * task.successes
        reward -= OBSTACLE_PENALTY * ctrl.hit_obstacle + ROBOT_PENALTY * ctrl.hit_robot
        if not self.rescue:
            reward += PARTIAL_SCALE * task.progress
        reward -= POINTLESS_DROP_PENALTY * task.pointless_drop
        return float(reward)

    def _info(self, steps: int, ended: np.ndarray) -> dict:
        ctrls = self.controllers
        return {
            "sim_steps": steps,
            "ended": ended,
            "end_reason": [c.end_reason if e else "" for c, e in zip(ctrls, ended, strict=True)],
            "hit_robot": np.array([c.hit_robot and e for c, e in zip(ctrls, ended, strict=True)]),
            "hit_obstacle": np.array(
                [c.hit_obstacle and e for c, e in zip(ctrls, ended, strict=True)]
            ),
            "action_sim_steps": np.array([self.clock_sim_steps - t.start_step for t in self.tasks]),
            "clock_sim_steps": self.clock_sim_steps,
            "clock_seconds": self.clock_sim_steps * SIM_DT,
            "decisions": self.decisions,
            "cubes_delivered": self.cubes_delivered,
            "robot_collisions": self.robot_collisions,
            "obstacle_collisions": self.obstacle_collisions,
        }
