"""Rasterise the pymunk state onto the grid world's State, and reuse its observation code.

A policy trained in the grid world acts in the physics env unchanged: ``GridView.observe``
snaps every robot to its cell and nearest of the 8 headings, every cube to its cell, writes the
remaining waypoint polyline as the intention path, updates each robot's persistent memory with
the grid world's camera model, and calls ``gridworld.observations.observe``. ``GridView.targets``
decodes flat actions exactly as the grid world does (pixel → cell offset by the snapped heading's
crop table → that cell's centre in metres), so the physics robot is sent to the same point.

An idle robot keeps its last macro-action in the State as the grid world keeps it: the path
from its start cell to its planned stop cell (``path_stop`` cells), the clicked cell
(``target``) and how far it got (``path_idx``: ``path_stop`` when it ended within 5 mm of its
planned final pose, else the nearest path cell before the stop). The scripted heuristic reads
these to escape an action that was blocked short of its stop or that did not move it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from gridworld import constants, layouts, observations
from gridworld.generator import place_state
from gridworld.physics.effectors import ARRIVAL_TOLERANCE
from gridworld.physics.env import PhysicsEnv
from gridworld.types import Observation, State


def snap_heading(theta: float) -> int:
    """Nearest of the grid's 8 headings (45° steps counter-clockwise from +x)."""
    return int(round(theta / (math.pi / 4))) % 8


def cell_of(point: np.ndarray, geometry: layouts.LayoutGeometry, res: int) -> tuple[int, int]:
    row, col = layouts.world_to_cell(point[0], point[1], geometry, res)
    return int(row), int(col)


def cell_centre(rc: np.ndarray, rows: int, cols: int, res: int) -> np.ndarray:
    """World (x, y) of the centre of cell (row, col) (may lie outside the room)."""
    return np.array([(rc[1] + 0.5 - cols / 2) / res, (rows / 2 - rc[0] - 0.5) / res])


def _line_cells(a: tuple[int, int], b: tuple[int, int]) -> list[tuple[int, int]]:
    n = max(abs(b[0] - a[0]), abs(b[1] - a[1]))
    return [
        (round(a[0] + (b[0] - a[0]) * k / n), round(a[1] + (b[1] - a[1]) * k / n))
        for k in range(1, n + 1)
    ]


def _observe_grid(st, params, state: State) -> tuple[Observation, State]:
    state = observations.update_memory(st, params, state)
    return observations.observe(st, params, state), state


class GridView:
    """Grid-world view of a ``PhysicsEnv``; ``genv`` is the matching grid env (same team)."""

    def __init__(self, genv, penv: PhysicsEnv) -> None:
        if tuple(genv.robot_types) != penv.team:
            raise ValueError(f"grid team {genv.robot_types} != physics team {penv.team}")
        self.genv, self.penv = genv, penv
        self.st, self.params = genv.static, genv.default_params
        self.res = self.st.cells_per_metre
        self.memory = np.zeros((self.st.n_robots, self.st.n_cells), np.uint8)
        self.crop = np.asarray(self.params.crop)
        st = self.st
        self._observe = jax.jit(lambda params, state: _observe_grid(st, params, state))

    def reset_memory(self) -> None:
        """Forget what every robot has seen (call at every physics reset)."""
        self.memory[:] = 0

    def variant(self) -> int:
        """Index of the physics episode's offsets in the grid's variant list."""
        choices = layouts.offset_choices(self.penv.layout)
        d = [abs(x - self.penv.offsets[0]) + abs(y - self.penv.offsets[1]) for x, y in choices]
        return int(np.argmin(d))

    def _poses(self) -> tuple[np.ndarray, np.ndarray]:
        geo = self.penv.geometry
        pose = self.penv.observe().robot_pose
        pos = np.array([cell_of(p[:2], geo, self.res) for p in pose], np.int32)
        head = np.array([snap_heading(p[2]) for p in pose], np.int32)
        return pos.reshape(-1, 2), head

    def _cubes(self, pos: np.ndarray, head: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs, geo = self.penv.observe(), self.penv.geometry
        cells = np.array([cell_of(c, geo, self.res) for c in obs.cube_pos], np.int32)
        status = np.full(len(cells), constants.CUBE_DONE, np.int32)
        for k, s in enumerate(obs.cube_state):
            if s == "free":
                status[k] = constants.CUBE_FREE
        for i, cube in enumerate(obs.carrying):
            if cube >= 0:  # the grid keeps a carried cube on the cell ahead of its lifter
                k = int(self.st.carry_k[i, head[i]])
                cells[cube] = pos[i] + k * constants.HEADING_DELTAS[head[i]]
                status[cube] = constants.CUBE_CARRIED
        return cells.reshape(-1, 2), status

    def _paths(self, pos: np.ndarray) -> dict[str, np.ndarray]:
        """Grid path slots: a moving robot's remaining waypoint polyline (robot → waypoints →
        target); an idle robot's last macro-action (start → waypoints → planned stop) with
        its progress, as the grid world leaves them when a macro-action ends."""
        n, ell, geo = self.st.n_robots, self.st.path_slots, self.penv.geometry
        path = np.repeat(pos[:, None, :], ell, axis=1).astype(np.int32)
        cost = np.zeros((n, ell), np.int32)
        length = np.zeros(n, np.int32)
        idx = np.zeros(n, np.int32)
        target = pos.copy()
        for i, ctrl in enumerate(self.penv.controllers):
            if ctrl.plan is None:
                continue
            target[i] = cell_of(ctrl.plan.target, geo, self.res)
            if ctrl.state == "idle":
                pts = [cell_of(p, geo, self.res) for p in ctrl.plan.positions]
            else:
                pts = [pos[i]] + [
                    cell_of(p, geo, self.res) for p in ctrl.plan.positions[ctrl.waypoint_index : -1]
                ]
                pts.append(target[i])
            cells = [tuple(pts[0])]
            for a, b in zip(pts[:-1], pts[1:], strict=True):
                cells += _line_cells(tuple(a), tuple(b))
            cells = cells[:ell]
            path[i, : len(cells)] = cells
            path[i, len(cells) :] = cells[-1]
            steps = np.abs(np.diff(np.array(cells), axis=0)).sum(axis=1) if len(cells) > 1 else []
            diag, straight = constants.COST_DIAGONAL, constants.COST_STRAIGHT
            c = np.cumsum([0] + [diag if s == 2 else straight for s in steps])
            cost[i, : len(c)], cost[i, len(c) :] = c, c[-1]
            length[i] = len(cells) - 1
            if ctrl.state == "idle":
                idx[i] = self._progress(i, np.array(cells), length[i])
        return {
            "path": path,
            "path_cost": cost,
            "path_len": length,
            "path_idx": idx,
            "target": target,
        }

    def _progress(self, i: int, cells: np.ndarray, stop: int) -> int:
        """Path index an idle robot got to on its last macro-action: the stop when it ended
        within 5 mm of its planned final pose without a collision (the grid's path_idx ==
        path_stop), else the path cell nearest to it before the stop (blocked short of it)."""
        ctrl, robot = self.penv.controllers[i], self.penv.world.robots[i]
        gap = float(np.linalg.norm(robot.position - ctrl.plan.positions[-1]))
        if ctrl.end_reason == "arrived" and gap < ARRIVAL_TOLERANCE:
            return stop
        here = np.array(cell_of(robot.position, self.penv.geometry, self.res))
        nearest = int(np.argmin(np.abs(cells[: stop + 1] - here).max(axis=1)))
        return max(min(nearest, stop - 1), 0)

    def state(self) -> State:
        """The grid world's State of the current physics state (memory included)."""
        pos, head = self._poses()
        cube_pos, cube_status = self._cubes(pos, head)
        s = place_state(self.st, self.variant(), pos, head, cube_pos, cube_status)
        carrying = np.asarray(self.penv.observe().carrying, np.int32)
        paths = self._paths(pos)
        active = np.array([c.state != "idle" for c in self.penv.controllers])
        hit = np.array([c.hit_robot for c in self.penv.controllers])
        return s.replace(
            carrying=jnp.asarray(carrying),
            path=jnp.asarray(paths["path"]),
            path_cost=jnp.asarray(paths["path_cost"]),
            path_len=jnp.asarray(paths["path_len"]),
            path_idx=jnp.asarray(paths["path_idx"]),
            path_stop=jnp.asarray(paths["path_len"]),
            target=jnp.asarray(paths["target"].astype(np.int32)),
            active=jnp.asarray(active),
            hit_robot=jnp.asarray(hit),
            hit_obstacle=jnp.asarray(np.array([c.hit_obstacle for c in self.penv.controllers])),
            memory=jnp.asarray(self.memory),
            decide=jnp.asarray(self.penv.decide),
            decisions=jnp.int32(self.penv.decisions),
            inactivity=jnp.int32(self.penv.inactivity),
            cubes_delivered=jnp.int32(self.penv.cubes_delivered),
            robot_collisions=jnp.int32(self.penv.robot_collisions),
            obstacle_collisions=jnp.int32(self.penv.obstacle_collisions),
        )

    def observe(self) -> tuple[Observation, State]:
        """(Observation, State) of the physics state; updates the robots' memories."""
        obs, state = self._observe(self.params, self.state())
        self.memory = np.array(state.memory)
        return obs, state

    def targets(self, actions: np.ndarray) -> dict[int, tuple[np.ndarray, int]]:
        """Decode the deciding robots' flat actions into (world target, channel)."""
        s, st = self.st.map_size, self.st
        pos, head = self._poses()
        out = {}
        for i in np.flatnonzero(self.penv.decide):
            a = int(np.clip(actions[i], 0, 2 * s * s - 1))
            channel = min(a // (s * s), constants.N_ACTION_CHANNELS[st.robot_types[i]] - 1)
            row, col = divmod(a % (s * s), s)
            cell = pos[i] + self.crop[head[i], row, col]
            cell = np.clip(cell, 0, [st.rows - 1, st.cols - 1])
            out[int(i)] = (cell_centre(cell, st.rows, st.cols, self.res), int(channel))
        return out
