"""Dynamics match: the same macro-actions and episodes in the grid world and the pymunk reference.

Two comparisons (docs/simulation.md §12):

* **Macro-actions** (fixed sequences, one robot of each type in each layout, with the layout's
  cubes): a grid episode is driven by a fixed mix of scripted-heuristic and uniform random
  actions from a seed. Before every macro-action the physics env is set to the grid's state
  (robot on its cell centre and heading, cubes on their cells, carried cube snapped on) and
  given the same target point and channel (and the grid's throw draw). Compared: distance
  between the end positions, ratio of durations (physics sim steps / the grid's modelled
  sim steps ``macro_sim_steps``), how the action ended, and what the end effector did.
* **Episodes** (four-robot teams): from the same initial state each simulator runs the scripted
  heuristic (the physics env sees it through ``GridView``, i.e. the grid world's own State and
  Observation of the physics state) until the episode ends or a decision cap. Compared: time
  cost (simulated seconds), robot collisions, cubes delivered.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np

from gridworld import constants, layouts, policies, tables
from gridworld.env import GridWorld, cell_to_action
from gridworld.generator import place_state
from gridworld.physics.effectors import ARRIVAL_TOLERANCE
from gridworld.physics.env import PhysicsEnv
from gridworld.physics.render_obs import GridView, cell_centre
from gridworld.physics.world import OBSTACLE, end_effector_x

CELLS_PER_METRE = 24
SCRIPTED_FRACTION = 0.7  # the rest of a fixed sequence is uniform random legal actions


@dataclass(frozen=True)
class Tolerances:
    """What a 24 cells/m grid can promise against continuous physics (see the report)."""

    end_cells: float = 1.0  # end positions within one cell (1/24 m = 4.17 cm)
    duration_rel: float = 0.10  # durations within 10% ...
    duration_abs: float = 20.0  # ... plus 20 sim steps of quantisation (stand-off, 45° turns)
    min_agree: float = 0.85  # macro-actions that must end the same way in both simulators
    time_rel: float = 0.35  # episode time cost within 35% (closed loop: the runs diverge)


TOL = Tolerances()

# The sizes the buckets below admit, from the 480 macro-actions of the --full report: the
# grid's turn charges make it 32-78 sim steps slower than physics where that is the only
# difference; a target inside the stand-off leaves the two ends at most 0.86 cells apart.
GRID_TURNS_MAX_EXCESS = 80.0  # sim steps
BACKUP_MAX_END_CELLS = 1.0

# Why a macro-action can fall outside the tolerances (MacroRecord.cause); every one but
# "unexplained" is a documented grid-world simplification (gridworld/README.md, the report).
CAUSES = {
    "start_overlap": "the grid's start pose puts the robot body into a wall or divider (C-space "
    "dilated by floor(RADIUS x 24) = 1 cell < RADIUS): physics registers the contact at once",
    "backup": "target closer than the stand-off: the reference backs up, the grid only turns "
    "(the two ends stay within one cell)",
    "wall_contact": "physics touches a wall or divider on the way or at the stand-off point "
    "(straight line to a target near a wall, 0.06 m wide body, hook box); the grid checks only "
    "the one-cell body line ahead of the origin",
    "blocked": "physics stopped short of its planned end (a pushed cube pinned or sliding on "
    "a wall, a cube in the way): the grid pushes exact cells",
    "grid_stop": "end > 1 cell apart with physics at its planned stand-off point: the grid stops "
    "on the cell nearest the stand-off point P on the straight line from its start among the "
    "cells that face the target along one of 8 headings with it on the pick-up cells (up to "
    "~0.8 cells from P in open space); larger gaps where the reference's last segment starts "
    "at a waypoint around an obstacle (P differs), or where no such cell is free within 1 cell "
    "of P and the grid falls back to the first path cell within round(stand-off) = 2 cells",
    "grid_obstacle": "the grid reports an obstacle collision that physics does not have: its "
    "one-cell body line enters a rasterised obstacle cell (walls, fillets and dividers drawn as "
    "whole cells)",
    "grid_pickup": "same end within the tolerances, but only physics lifts/throws/rescues: "
    "the reference's 4.4 cm ray from the stand-off point hits the cube at the target, the "
    "grid's pick-up cells lie along one of 8 headings from its stop cell and miss it (a "
    "diagonal approach pushes the cube instead)",
    "grid_push": "same end within the tolerances, but a cube pushed with channel 0 is delivered "
    "in one simulator only: the grid pushes a cube to the cell beyond its front cell, on a "
    "diagonal 2 x 1.41 cells = 0.118 m ahead of the origin against 0.0735 m in physics, so a "
    "cube pushed towards the receptacle's edge ends up to ~2 cm further on",
    "grid_turns": "duration outside the tolerance, grid slower by at most "
    f"{GRID_TURNS_MAX_EXCESS:.0f} sim steps: the grid charges every 45° "
    "heading change on its path (+3 settle each) and a final face-the-target turn; the "
    "reference turns once and corrects the last 15° while driving",
    "unexplained": "none of the above",
}


def standoff(robot_type: str) -> float:
    """Metres between the origin and the target at the end of a move (EE + half a cube)."""
    return end_effector_x(robot_type) + constants.CUBE_SIZE / 2


@dataclass
class MacroRecord:
    """One macro-action replayed in both simulators."""

    layout: str
    robot_type: str
    seed: int
    step: int
    channel: int
    grid_end: tuple[float, float]
    physics_end: tuple[float, float]
    end_distance_m: float
    grid_sim_steps: float  # the grid's modelled duration (controller work, sim steps)
    grid_clock_sim_steps: float  # the same on the grid's clock (whole primitive steps)
    physics_sim_steps: int
    duration_ratio: float
    grid_end_kind: str  # done, obstacle, robot, cap
    physics_end_kind: str
    grid_effect: str  # none, lift, drop, deliver, throw, rescue
    physics_effect: str
    target_distance_m: float = 0.0  # start origin -> target point
    start_overlap: bool = False  # the synced start pose overlaps an obstacle in physics
    physics_plan_gap_m: float = 0.0  # physics end -> its planned final waypoint

    @property
    def same_end(self) -> bool:
        return self.grid_end_kind == self.physics_end_kind

    @property
    def same_effect(self) -> bool:
        return self.grid_effect == self.physics_effect

    def matches(self, tol: Tolerances = TOL) -> bool:
        """Same end and end-effector outcome, and (normal ends) position and duration in tol."""
        if not (self.same_end and self.same_effect):
            return False
        return self.grid_end_kind != "done" or self.within(tol)

    def cause(self, tol: Tolerances = TOL) -> str:
        """'' when the action matches, else the first documented reason that applies
        (``CAUSES``); 'unexplained' when none does."""
        if self.matches(tol):
            return ""
        if self.start_overlap:
            return "start_overlap"
        near = self.end_distance_m <= BACKUP_MAX_END_CELLS / CELLS_PER_METRE + 1e-9
        if self.target_distance_m < standoff(self.robot_type) and near:
            return "backup"
        if self.grid_end_kind == "done" and self.physics_end_kind == "obstacle":
            return "wall_contact"
        if self.grid_end_kind == "obstacle" and self.physics_end_kind == "done":
            return "grid_obstacle"
        if self.same_end and self.grid_end_kind == "done":
            if self.physics_plan_gap_m >= ARRIVAL_TOLERANCE:
                return "blocked"
            if self.end_distance_m > tol.end_cells / CELLS_PER_METRE + 1e-9:
                return "grid_stop"
            fired = ("lift", "throw", "rescue")
            if self.grid_effect == "none" and self.physics_effect in fired:
                return "grid_pickup"
            pushed = {self.grid_effect, self.physics_effect} == {"deliver", "none"}
            if self.channel == 0 and pushed:
                return "grid_push"
            excess = self.grid_sim_steps - self.physics_sim_steps
            if not self.within(tol) and 0 < excess <= GRID_TURNS_MAX_EXCESS:
                return "grid_turns"
        return "unexplained"

    def within(self, tol: Tolerances = TOL) -> bool:
        """End position and duration inside the tolerances (for actions that ended the same)."""
        near = self.end_distance_m <= tol.end_cells / CELLS_PER_METRE + 1e-9
        slack = (
            tol.duration_rel * max(self.grid_sim_steps, self.physics_sim_steps) + tol.duration_abs
        )
        return near and abs(self.physics_sim_steps - self.grid_sim_steps) <= slack


@dataclass
class EpisodeRecord:
    """One scripted episode in both simulators."""

    layout: str
    team: str
    seed: int
    grid_time_s: float
    physics_time_s: float
    grid_robot_collisions: int
    physics_robot_collisions: int
    grid_cubes: int
    physics_cubes: int
    grid_decisions: int
    physics_decisions: int
    grid_end: str  # terminated, truncated, capped
    physics_end: str  # the same, or replayed (the recorded actions ran out)
    mode: str = "replay"  # replay (open loop) or closed_loop


# ------------------------------------------------------------------------------- set-up
def grid_env(layout: str, team: tuple[str, ...], res: int = CELLS_PER_METRE) -> GridWorld:
    """The grid world of ``layout`` and ``team`` at ``res`` cells per metre."""
    rescue = all(t == "rescue" for t in team)
    variants = tables.layout_variants(layout, res, max(constants.RADIUS[t] for t in team), rescue)
    n_cubes = layouts.layout_geometry(layout).n_cubes
    return GridWorld(variants, tuple(team), res, n_cubes, rescue, name=layout)


def sync_physics(penv: PhysicsEnv, genv: GridWorld, state) -> list[bool]:
    """Set the physics env to a grid State (cell centres, 45° headings, carried cubes).

    Returns, per robot, whether its body overlapped a wall or divider as placed (before the
    settling steps push it out): a grid pose the reference could not be in."""
    st = genv.static
    offsets = layouts.offset_choices(penv.layout)[int(state.variant)]
    pos, head = np.asarray(state.pos), np.asarray(state.head)
    poses = [
        (*cell_centre(pos[i], st.rows, st.cols, st.cells_per_metre), head[i] * math.pi / 4)
        for i in range(st.n_robots)
    ]
    status = np.asarray(state.cube_status)
    cubes = np.array(
        [cell_centre(c, st.rows, st.cols, st.cells_per_metre) for c in np.asarray(state.cube_pos)]
    )
    states = ["delivered" if s == constants.CUBE_DONE else "free" for s in status]
    penv.reset_to(
        offsets,
        np.array(poses),
        cubes,
        settle=False,
        cube_states=states,
        carrying=np.asarray(state.carrying),
    )
    overlap = [penv.robot_overlaps(i, (OBSTACLE,)) for i in range(st.n_robots)]
    penv.settle()
    return overlap


def decode(genv: GridWorld, pos: np.ndarray, head: int, action: int) -> tuple[np.ndarray, int]:
    """(world target, channel) of a flat action for a robot on cell ``pos`` facing ``head``."""
    st, s = genv.static, genv.map_size
    crop = np.asarray(genv.default_params.crop)
    a = int(np.clip(action, 0, 2 * s * s - 1))
    row, col = divmod(a % (s * s), s)
    cell = np.clip(pos + crop[head, row, col], 0, [st.rows - 1, st.cols - 1])
    return cell_centre(cell, st.rows, st.cols, st.cells_per_metre), a // (s * s)


def _grid_kind(state, i: int, capped: bool) -> str:
    if bool(state.hit_robot[i]):
        return "robot"
    if bool(state.hit_obstacle[i]):
        return "obstacle"
    return "cap" if capped else "done"


def _physics_kind(penv: PhysicsEnv, i: int) -> str:
    ctrl = penv.controllers[i]
    if ctrl.hit_robot:
        return "robot"
    if ctrl.hit_obstacle:
        return "obstacle"
    return "cap" if ctrl.end_reason == "step_limit" else "done"


def _effect(carry_before: int, carry_after: int, delivered: int, robot_type: str) -> str:
    if robot_type == "lifting":
        if carry_before < 0 <= carry_after:
            return "lift"
        if carry_before >= 0 > carry_after:
            return "deliver" if delivered else "drop"
        return "none"
    if delivered:
        return "deliver" if robot_type != "rescue" else "rescue"
    return "none"


# ------------------------------------------------------------------------------- macro-actions
class JittedGridEnv:
    """Jitted step, reset, observe and scripted/random policies of one grid env.

    Build it once per (layout, team) and pass it to :func:`macro_sequence` or :func:`episode`
    so that repeated calls reuse the compiled functions.
    """

    def __init__(self, genv: GridWorld) -> None:
        self.genv = genv
        self.step = jax.jit(genv.step)
        self.reset = jax.jit(genv.reset)
        self.observe_new = jax.jit(genv.observe_new)
        self.scripted = jax.jit(lambda k, o, s: policies.scripted_policy(k, o, s, genv))
        self.random = jax.jit(lambda k, o, s: policies.random_policy(k, o, s, genv))

    def place(self, pos, head, cubes, variant: int = 0):
        """Jitted ``GridWorld.place``: robots on cells pos [N, 2] / head [N], cubes [k, 2]."""
        genv, m = self.genv, self.genv.static.n_cubes
        cubes = np.asarray(cubes, np.int32).reshape(-1, 2)
        cube_pos = np.zeros((m, 2), np.int32)
        cube_pos[: len(cubes)] = cubes
        status = np.where(np.arange(m) < len(cubes), constants.CUBE_FREE, constants.CUBE_DONE)
        state = place_state(genv.static, variant, pos, head, cube_pos, status)
        return self.observe_new(genv.default_params, state)


def _physics_effect(penv: PhysicsEnv, carry_before: int, delivered_before: int) -> str:
    robot_type = penv.team[0]
    delivered = penv.cubes_delivered - delivered_before
    effect = _effect(carry_before, int(penv.observe().carrying[0]), delivered, robot_type)
    if robot_type == "throwing" and effect == "none" and penv.tasks[0].throw_landing is not None:
        effect = "throw"
    return effect


def _grid_effect(genv: GridWorld, before, after) -> str:
    robot_type = genv.robot_types[0]
    delivered = int(after.cubes_delivered) - int(before.cubes_delivered)
    effect = _effect(int(before.carrying[0]), int(after.carrying[0]), delivered, robot_type)
    moved = np.any(np.asarray(after.cube_pos) != np.asarray(before.cube_pos), axis=1)
    if robot_type == "throwing" and effect == "none" and int(after.channel[0]) == 1:
        effect = "throw" if bool(moved.any()) and bool(after.armed[0]) else "none"
    return effect


def macro_sequence(
    layout: str, robot_type: str, seed: int, n_actions: int, jitted: JittedGridEnv | None = None
) -> list[MacroRecord]:
    """Replay up to ``n_actions`` macro-actions of one robot (fixed scripted/random mix).

    The sequence stops before an action that ends the grid episode (the grid auto-resets and
    its end state is gone).
    """
    jitted = jitted or JittedGridEnv(grid_env(layout, (robot_type,)))
    params = jitted.genv.default_params
    penv = PhysicsEnv(layout, (robot_type,))
    rng = np.random.default_rng(seed)
    key, k0 = jax.random.split(jax.random.key(seed))
    obs, state = jitted.reset(k0, params)
    out = []
    for k in range(n_actions):
        key, k_pol, k_step = jax.random.split(key, 3)
        policy = jitted.scripted if rng.random() < SCRIPTED_FRACTION else jitted.random
        action = np.asarray(policy(k_pol, obs, state))
        obs, new, _, term, trunc, info = jitted.step(k_step, state, jnp.asarray(action), params)
        if bool(term) or bool(trunc):
            break
        record = _replay(jitted, penv, state, new, info, int(action[0]))
        out.append(MacroRecord(layout, robot_type, seed, k, *record))
        state = new
    return out


def fixed_sequence(
    jitted: JittedGridEnv, state, steps: list[tuple[tuple[int, int], int]], seed: int = 0
) -> list[MacroRecord]:
    """Replay hand-written macro-actions of robot 0: each (target cell (row, col), channel)
    is turned into the flat action for the robot's pose at that time."""
    genv = jitted.genv
    penv = PhysicsEnv(penv_layout(genv), genv.robot_types)
    key = jax.random.key(seed)
    out = []
    for k, (cell, channel) in enumerate(steps):
        key, k_step = jax.random.split(key)
        action = cell_to_action(
            genv, state, jnp.array([0]), jnp.array([cell]), jnp.array([channel])
        )
        action = jnp.concatenate([action, jnp.zeros(genv.n_robots - 1, jnp.int32)])
        _, new, _, _, _, info = jitted.step(k_step, state, action, genv.default_params)
        record = _replay(jitted, penv, state, new, info, int(action[0]))
        out.append(MacroRecord(penv.layout, genv.robot_types[0], seed, k, *record))
        state = new
    return out


def penv_layout(genv: GridWorld) -> str:
    """The layout name a grid env was built for (``grid_env`` stores it as the env name)."""
    if genv.name not in layouts.LAYOUTS:
        raise ValueError(f"grid env {genv.name!r} was not built by grid_env(); name a layout")
    return genv.name


def _replay(jitted: JittedGridEnv, penv: PhysicsEnv, before, after, info, action: int) -> tuple:
    """Run one grid macro-action (before -> after) in physics from the same start."""
    genv = jitted.genv
    st = genv.static
    pos, head = np.asarray(before.pos[0]), int(before.head[0])
    overlap = sync_physics(penv, genv, before)[0]
    start = penv.observe().robot_pose[0, :2]
    target, channel = decode(genv, pos, head, action)
    channel = min(channel, constants.N_ACTION_CHANNELS[penv.team[0]] - 1)
    draw = tuple(float(v) for v in np.asarray(after.throw_draw[0]))
    carry0, deliv0 = int(penv.observe().carrying[0]), penv.cubes_delivered
    _, _, _, _, pinfo = penv.step_targets({0: (target, channel)}, throw_draws={0: draw})
    p_end = penv.observe().robot_pose[0, :2]
    g_end = cell_centre(np.asarray(after.pos[0]), st.rows, st.cols, st.cells_per_metre)
    g_sim = float(info["macro_sim_steps"][0])
    p_sim = int(pinfo["action_sim_steps"][0])
    capped = g_sim >= constants.MACRO_STEP_CAP
    return (
        int(channel),
        tuple(float(v) for v in g_end),
        tuple(float(v) for v in p_end),
        float(np.linalg.norm(g_end - p_end)),
        g_sim,
        float(info["sim_steps"]),
        p_sim,
        p_sim / max(g_sim, 1.0),
        _grid_kind(after, 0, capped),
        _physics_kind(penv, 0),
        _grid_effect(genv, before, after),
        _physics_effect(penv, carry0, deliv0),
        float(np.linalg.norm(target - start)),
        bool(overlap),
        float(np.linalg.norm(p_end - penv.controllers[0].plan.positions[-1])),
    )


# ------------------------------------------------------------------------------- episodes
def _end(terminated: bool, truncated: bool) -> str:
    return "terminated" if terminated else ("truncated" if truncated else "capped")


def _grid_episode(jitted: JittedGridEnv, key, obs, state, max_decisions: int, queues=None) -> dict:
    """Run the scripted heuristic in the grid; ``queues[i]`` collects robot i's macro-actions
    as (world target, channel, throw draw) for an open-loop replay."""
    genv, params = jitted.genv, jitted.genv.default_params
    while True:
        key, k_pol, k_step = jax.random.split(key, 3)
        action = jitted.scripted(k_pol, obs, state)
        before = state
        obs, state, _, term, trunc, info = jitted.step(k_step, state, action, params)
        if queues is not None:
            _record_actions(genv, before, state, np.asarray(action), queues)
        if bool(term) or bool(trunc) or int(info["decisions"]) >= max_decisions:
            return {
                "time_s": float(info["clock_seconds"]),
                "robot_collisions": int(info["robot_collisions"]),
                "cubes": int(info["cubes_delivered"]),
                "decisions": int(info["decisions"]),
                "end": _end(bool(term), bool(trunc)),
            }


def _record_actions(genv: GridWorld, before, after, action: np.ndarray, queues) -> None:
    pos, head = np.asarray(before.pos), np.asarray(before.head)
    draws = np.asarray(after.throw_draw)
    for i in np.flatnonzero(np.asarray(before.decide)):
        target, channel = decode(genv, pos[i], int(head[i]), int(action[i]))
        channel = min(channel, constants.N_ACTION_CHANNELS[genv.robot_types[i]] - 1)
        queues[i].append((target, channel, tuple(float(v) for v in draws[i])))


def _replay_episode(penv: PhysicsEnv, queues) -> dict:
    """Feed every robot its recorded macro-actions in order until one runs out."""
    queues = [list(q) for q in queues]
    info = {"clock_seconds": 0.0, "robot_collisions": 0, "cubes_delivered": 0, "decisions": 0}
    term = trunc = False
    while True:
        deciding = [int(i) for i in np.flatnonzero(penv.decide)]
        if any(not queues[i] for i in deciding):
            break
        targets, draws = {}, {}
        for i in deciding:
            target, channel, draw = queues[i].pop(0)
            targets[i], draws[i] = (target, channel), draw
        _, _, term, trunc, info = penv.step_targets(targets, throw_draws=draws)
        if term or trunc:
            break
    return {
        "time_s": float(info["clock_seconds"]),
        "robot_collisions": int(info["robot_collisions"]),
        "cubes": int(info["cubes_delivered"]),
        "decisions": int(info["decisions"]),
        "end": _end(term, trunc) if (term or trunc) else "replayed",
    }


def _physics_episode(jitted: JittedGridEnv, penv: PhysicsEnv, key, rng, max_decisions: int) -> dict:
    view = GridView(jitted.genv, penv)
    while True:
        key, k_pol, _ = jax.random.split(key, 3)
        obs, state = view.observe()
        action = np.asarray(jitted.scripted(k_pol, obs, state))
        _, _, term, trunc, info = penv.step_targets(view.targets(action), rng=rng)
        if term or trunc or info["decisions"] >= max_decisions:
            return {
                "time_s": float(info["clock_seconds"]),
                "robot_collisions": int(info["robot_collisions"]),
                "cubes": int(info["cubes_delivered"]),
                "decisions": int(info["decisions"]),
                "end": _end(term, trunc),
            }


def episode(
    layout: str,
    team: tuple[str, ...],
    seed: int,
    max_decisions: int,
    jitted: JittedGridEnv | None = None,
    grid_clock: bool = True,
    replay: bool = True,
) -> EpisodeRecord:
    """One scripted episode from the same initial state in both simulators.

    ``replay`` (default): the physics robots are given the grid episode's macro-actions, each
    robot its own sequence in order (open loop, reference clock), until one runs out. Otherwise
    the heuristic runs closed-loop on the physics state seen through ``GridView``.

    With ``grid_clock`` every physics macro-action lasts at least one grid primitive step
    (1000 / cells_per_metre sim steps), as on the grid world's clock; without it no-op actions
    end after ~2 sim steps, as in the reference (see the report: the scripted heuristic issues
    such no-ops, which then inflate decisions and trigger the inactivity cutoff early).
    """
    jitted = jitted or JittedGridEnv(grid_env(layout, team))
    key, k0 = jax.random.split(jax.random.key(seed))
    obs, state = jitted.reset(k0, jitted.genv.default_params)
    queues = [[] for _ in team]
    grid = _grid_episode(jitted, key, obs, state, max_decisions, queues)
    if replay:
        penv = PhysicsEnv(layout, tuple(team))
        sync_physics(penv, jitted.genv, state)
        phys = _replay_episode(penv, queues)
    else:
        min_steps = (
            constants.SIM_STEPS_PER_METRE / jitted.genv.static.cells_per_metre
            if grid_clock
            else 0.0
        )
        penv = PhysicsEnv(layout, tuple(team), min_action_sim_steps=min_steps)
        sync_physics(penv, jitted.genv, state)
        phys = _physics_episode(jitted, penv, key, np.random.default_rng(seed), max_decisions)
    return EpisodeRecord(
        layout,
        team_name(team),
        seed,
        grid["time_s"],
        phys["time_s"],
        grid["robot_collisions"],
        phys["robot_collisions"],
        grid["cubes"],
        phys["cubes"],
        grid["decisions"],
        phys["decisions"],
        grid["end"],
        phys["end"],
        "replay" if replay else "closed_loop",
    )


def team_name(team: tuple[str, ...]) -> str:
    """'4L', '2L+2T', ... (L lifting, P pushing, T throwing, R rescue)."""
    letters = {"lifting": "L", "pushing": "P", "throwing": "T", "rescue": "R"}
    counts: dict[str, int] = {}
    for t in team:
        counts[letters[t]] = counts.get(letters[t], 0) + 1
    return "+".join(f"{n}{k}" for k, n in counts.items())


def as_dict(record) -> dict:
    """JSON-ready dict of a record."""
    return asdict(record)
