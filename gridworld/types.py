"""Typed pytrees of the grid world: ``EnvParams`` (tables), ``State``, ``Observation``.

Shapes: V layout variants, K configuration-space classes (distinct robot radii in cells), n = H*W
room cells (flat index row * W + col), N robots, M cubes, L path slots, S local map size.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np
from flax import struct


@struct.dataclass
class EnvParams:
    """Precomputed tables (jnp leaves, passed to every function) and tunable scalars."""

    static_code: jax.Array  # u8[V, n] map code of the layout (1 floor, 2 obstacle, 3 receptacle)
    obstacle: jax.Array  # bool[V, n]
    deliver: jax.Array  # bool[V, n] cell centre passes the receptacle test
    free: jax.Array  # bool[K, V, n] configuration space
    dist: jax.Array  # u16[K, V, n, n] all-pairs path costs (70 straight, 99 diagonal)
    nearest: jax.Array  # i32[K, V, n] nearest free cell
    recep_field: jax.Array  # f32[K, V, n] shortest-path metres to the receptacle
    los: jax.Array  # u8[V, n, ceil(n/8)] packed line-of-sight bits (source row)
    robot_spawn: jax.Array  # bool[K, V, n]
    cube_spawn: jax.Array  # bool[V, n]
    stencil: jax.Array  # bool[8, 2H-1, 2W-1] camera floor trapezoid by relative offset
    crop: jax.Array  # i32[8, S, S, 2] pixel -> (drow, dcol) per heading
    inv_crop: jax.Array  # i32[8, 2S+1, 2S+1] (drow, dcol) -> nearest pixel index
    gamma_primitive: jax.Array  # f32[] per-primitive-step discount of team_reward_discounted
    robot_penalty: jax.Array  # f32[] reward lost per robot per robot collision (reference 1.0)
    obstacle_penalty: jax.Array  # f32[] reward lost per robot per obstacle collision (0.25)


@struct.dataclass
class State:
    """Full environment state of one episode."""

    variant: jax.Array  # i32[] layout variant
    pos: jax.Array  # i32[N, 2] robot origin cell (row, col)
    head: jax.Array  # i32[N] heading 0..7 (45-degree steps counter-clockwise from east)
    carrying: jax.Array  # i32[N] carried cube index, -1 when none
    cube_pos: jax.Array  # i32[M, 2] cube cell (carried cubes: the cell ahead of the lifter)
    cube_status: jax.Array  # i32[M] 0 free, 1 carried, 2 delivered / rescued
    path: jax.Array  # i32[N, L, 2] planned cells; path[:, 0] = start
    path_cost: jax.Array  # i32[N, L] cumulative path cost (70 per straight cell)
    path_len: jax.Array  # i32[N] index of the last planned cell (towards the target)
    path_idx: jax.Array  # i32[N] index of the robot's current cell on its path
    path_stop: jax.Array  # i32[N] index where the macro-action stops (stand-off)
    target: jax.Array  # i32[N, 2] chosen target cell T
    channel: jax.Array  # i32[N] end-effector channel of the current action
    armed: jax.Array  # bool[N] pick-up condition held when the action was chosen
    active: jax.Array  # bool[N] macro-action running
    budget: jax.Array  # f32[N] sim steps available to the robot's controller
    macro_sim: jax.Array  # f32[N] sim steps of work done in the current macro-action
    macro_elapsed: jax.Array  # f32[N] sim steps since the current macro-action started
    hit_robot: jax.Array  # bool[N] robot-collision flag of the current macro-action
    hit_obstacle: jax.Array  # bool[N] obstacle-collision flag of the current macro-action
    reward_acc: jax.Array  # f32[N] reward accumulated over the current macro-action
    carry_ref: jax.Array  # f32[N] receptacle distance of the carried cube at the last credit
    throw_draw: jax.Array  # f32[N, 2] pre-drawn throw (metres behind, metres to the left)
    memory: jax.Array  # u8[N, n] each robot's remembered map codes (0 = never seen)
    decide: jax.Array  # bool[N] robots choosing a new macro-action now
    clock_primitive_steps: jax.Array  # i32[]
    decisions: jax.Array  # i32[] robot decisions this episode
    inactivity: jax.Array  # i32[] robot decisions since the last delivery
    cubes_delivered: jax.Array  # i32[]
    robot_collisions: jax.Array  # i32[] team sum of per-macro-action robot flags
    obstacle_collisions: jax.Array  # i32[]


@struct.dataclass
class Observation:
    """What the agents (local) and the centralised mixer (state) see."""

    local: jax.Array  # f32[N, S, S, C] egocentric local maps
    state: jax.Array  # f32[H, W, C] global state map (no mist)
    action_mask: jax.Array  # bool[N, A] legal flat actions c*S*S + i*S + j
    decide: jax.Array  # bool[N] robots that must choose a new macro-action now
    kept_action: jax.Array  # i32[N] each robot's current macro-action (target cell, channel)
    #   re-expressed as a flat action of its local map now (nearest pixel if off the map)


@dataclass(frozen=True, eq=False)
class EnvStatic:
    """Static structure of an env (Python/numpy; baked into the compiled functions).

    Per-robot arrays are indexed [N] or [N, 8] (by heading); offsets are in cells.
    """

    rows: int  # H
    cols: int  # W
    map_size: int  # S (local map is S x S cells, 1 m x 1 m)
    cells_per_metre: int
    n_variants: int  # V
    n_cubes: int  # M
    path_slots: int  # L
    robot_types: tuple[str, ...]
    type_id: np.ndarray  # i32[N] index into constants.ROBOT_TYPES
    group: np.ndarray  # i32[N] group (position of the type in the team); map code 5 + group
    cls: np.ndarray  # i32[N] configuration-space class
    front_k: np.ndarray  # i32[N, 8] body cells ahead of the origin (front cell = k * delta)
    carry_k: np.ndarray  # i32[N, 8] cells ahead of a carried cube
    drop_k: np.ndarray  # i32[N, 8] cells ahead of a dropped cube
    pick_k: np.ndarray  # i32[N, 8, 4] cells hit by the pick-up ray (-1 = none)
    standoff2: np.ndarray  # f32[N] squared stand-off distance (cells^2)
    collide2: float  # squared robot-collision distance (cells^2)
    sim_per_primitive: float  # sim steps per primitive step (q)
    rescue: bool  # rescue team: no receptacle, no distance-to-receptacle channel

    @property
    def n_robots(self) -> int:
        return len(self.robot_types)

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols
