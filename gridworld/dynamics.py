"""Macro-action planning and the primitive step (pure jnp functions of one env).

A macro-action is planned once, when its robot decides: the path to the target is traced on the
precomputed all-pairs table and stored in the state. Each primitive step then advances every
active robot by at most one cell, with an exact sim-step budget (see gridworld/README.md).
Shapes: N robots, M cubes, L path slots, n = H*W cells.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gridworld import constants
from gridworld.types import EnvParams, EnvStatic, State

DELTAS = jnp.asarray(constants.HEADING_DELTAS)  # i32[8, 2]
STEP_COST = jnp.asarray(constants.HEADING_STEP_COST)  # i32[8]
ANGLE_STEPS = jnp.asarray(constants.ANGLE_STEPS)  # i32[8, 8]
TURN_COST = jnp.asarray(constants.TURN_COST)  # f32[8, 8]
_LUT = np.zeros(9, dtype=np.int32)
for _h, (_dr, _dc) in enumerate(constants.HEADING_DELTAS):
    _LUT[(_dr + 1) * 3 + (_dc + 1)] = _h
DIR_LUT = jnp.asarray(_LUT)  # i32[9] heading of a unit move, by (dr + 1) * 3 + (dc + 1)


def flat(st: EnvStatic, rc: jax.Array) -> jax.Array:
    """i32[...] flat index of (clipped) cells i32[..., 2]."""
    r = jnp.clip(rc[..., 0], 0, st.rows - 1)
    c = jnp.clip(rc[..., 1], 0, st.cols - 1)
    return r * st.cols + c


def in_room(st: EnvStatic, rc: jax.Array) -> jax.Array:
    """bool[...] cell inside the room grid."""
    return (rc[..., 0] >= 0) & (rc[..., 0] < st.rows) & (rc[..., 1] >= 0) & (rc[..., 1] < st.cols)


def blocked_cell(st: EnvStatic, params: EnvParams, variant: jax.Array, rc: jax.Array) -> jax.Array:
    """bool[...] obstacle or outside the room."""
    return ~in_room(st, rc) | params.obstacle[variant, flat(st, rc)]


def free_cube_at(state: State, rc: jax.Array) -> jax.Array:
    """bool[..., M] which free cubes sit on cells rc i32[..., 2]."""
    same = jnp.all(state.cube_pos == rc[..., None, :], axis=-1)
    return same & (state.cube_status == constants.CUBE_FREE)


def heading_towards(src: jax.Array, dst: jax.Array, fallback: jax.Array) -> jax.Array:
    """i32[...] heading (0..7) closest to the direction src -> dst; fallback when equal."""
    d = (dst - src).astype(jnp.float32)
    ang = jnp.arctan2(-d[..., 0], d[..., 1])
    h = jnp.round(ang / (jnp.pi / 4)).astype(jnp.int32) % 8
    return jnp.where(jnp.all(dst == src, axis=-1), fallback, h)


def step_delta(st: EnvStatic, k: jax.Array, head: jax.Array) -> jax.Array:
    """i32[..., 2] offset of k cells along heading."""
    return k[..., None] * DELTAS[head]


def _trace_impl(st: EnvStatic, rows, rows_end, start, head, go):
    """``_trace`` of R robots at once (rows, rows_end i32[R, n], start i32[R, 2], head i32[R],
    go bool[R]).

    One loop for all R robots, until every one has stopped: a robot that has stopped (or does
    not ``go``) keeps writing its last cell and cost into the next slot, which is what the
    fill after the loop writes there anyway, so each robot's result is its own walk's. A robot
    walks down ``rows`` until it reaches that field's 0 (its stop cell), then down
    ``rows_end``; the slot where it switched is returned too (the last index if it never did)."""
    n_r, n_slots = rows.shape[0], st.path_slots
    path0 = jnp.zeros((n_r, n_slots, 2), jnp.int32).at[:, 0].set(start)
    cost0 = jnp.zeros((n_r, n_slots), jnp.int32)

    def body(carry):
        k, cur, h, done, second, switch, length, acc, path, cost = carry
        nb = cur[:, None, :] + DELTAS[None]  # [R, 8, 2]
        idx = jnp.concatenate([flat(st, nb), flat(st, cur)[:, None]], axis=1)  # [R, 9]
        d_stop = jnp.take_along_axis(rows, idx, axis=1)
        at_stop = d_stop[:, 8] == 0
        switch = jnp.where(~second & at_stop & ~done, k, switch)
        second = second | at_stop
        d = jnp.where(second[:, None], jnp.take_along_axis(rows_end, idx, axis=1), d_stop)
        d_nb = jnp.where(in_room(st, nb), d[:, :8], constants.UNREACHABLE)
        d_cur = d[:, 8:]  # [R, 1]
        opt = (d_nb + STEP_COST == d_cur) & (d_cur < constants.UNREACHABLE)
        best = jnp.argmin(jnp.where(opt, ANGLE_STEPS[h], 99), axis=1)
        ok = jnp.take_along_axis(opt, best[:, None], axis=1)[:, 0] & ~done
        nxt = jnp.take_along_axis(nb, best[:, None, None], axis=1)[:, 0]
        cur = jnp.where(ok[:, None], nxt, cur)
        acc = acc + jnp.where(ok, STEP_COST[best], 0)
        path = jax.lax.dynamic_update_slice(path, cur[:, None, :], (0, k + 1, 0))
        cost = jax.lax.dynamic_update_slice(cost, acc[:, None], (0, k + 1))
        done, h = done | ~ok, jnp.where(ok, best, h)
        return k + 1, cur, h, done, second, switch, length + ok, acc, path, cost

    def cond(carry):
        return (carry[0] < n_slots - 1) & ~jnp.all(carry[3])

    zero = jnp.zeros((n_r,), jnp.int32)
    no_switch = jnp.full((n_r,), -1, jnp.int32)
    init = (jnp.int32(0), start, head, ~go, ~go, no_switch, zero, zero, path0, cost0)
    _, _, _, _, _, switch, length, _, path, cost = jax.lax.while_loop(cond, body, init)
    # stops after the last cell: slots beyond repeat it (as a full-length walk would)
    beyond = jnp.arange(n_slots)[None, :] > length[:, None]
    last = jnp.take_along_axis(path, length[:, None, None], axis=1)  # [R, 1, 2]
    path = jnp.where(beyond[..., None], last, path)
    cost = jnp.where(beyond, jnp.take_along_axis(cost, length[:, None], axis=1), cost)
    switch = jnp.where(switch < 0, length, switch)
    return path, cost, length, switch


def _trace(st: EnvStatic, rows, rows_end, start, head, go):
    """Walk down the distance fields ``rows`` (i32[R, n], each robot's stop cell at 0) and
    then ``rows_end`` (its target's nearest free cell at 0) from ``start`` i32[R, 2] with
    headings ``head`` i32[R], for the robots that ``go`` bool[R] (the others' results are
    meaningless).

    Among the neighbours that stay on a shortest path the one closest in angle to the current
    heading is taken, so open-space paths are straight-then-diagonal with a single turn.
    Returns path i32[R, L, 2], cumulative cost i32[R, L], the index of the last cell i32[R]
    and the index of the stop cell i32[R] (the last cell if the walk never reached it).

    Batching rule (``jax.custom_batching.custom_vmap``): under ``vmap`` the batch axis is
    folded into R, so the robots of all envs share one loop (no per-env masking of the path
    buffers at every slot, and the slot index stays a scalar)."""

    def many(rows, rows_end, start, head, go):
        return _trace_impl(st, rows, rows_end, start, head, go)

    f = jax.custom_batching.custom_vmap(many)

    @f.def_vmap
    def rule(axis_size, in_batched, *args):
        args = [
            x if b else jnp.broadcast_to(x, (axis_size, *x.shape))
            for x, b in zip(args, in_batched, strict=True)
        ]
        r = args[0].shape[1]
        out = _trace(st, *[x.reshape((axis_size * r, *x.shape[2:])) for x in args])
        return tuple(x.reshape((axis_size, r, *x.shape[1:])) for x in out), (True,) * 4

    return f(rows, rows_end, start, head, go)


STOP_MAX_ERROR = 1.0  # cells: a stop cell farther from the reference's stand-off point is not used


def _stop_offsets(st: EnvStatic) -> tuple[np.ndarray, np.ndarray]:
    """(i32[N, K, 2], bool[N, K]) stop cells relative to the target: the cells from which the
    target lies on the pick-up cells along the heading that faces it (K = 8 headings x slots)."""
    k = np.asarray(st.pick_k)  # [N, 8, S]
    off = -k[..., None] * np.asarray(constants.HEADING_DELTAS)[None, :, None, :]  # [N, 8, S, 2]
    n = k.shape[0]
    return off.reshape(n, -1, 2).astype(np.int32), (k >= 0).reshape(n, -1)


def _stop_goal(st: EnvStatic, params: EnvParams, state: State, target: jax.Array, goal):
    """(i32[N] flat stop cell, bool[N] found): where the macro-action ends.

    docs/simulation.md §4.1.

    The reference stops on the straight line from the robot to the target T at the metric
    stand-off s = EE + half a cube: P = T - s (T - start) / |T - start|. The grid stops on the
    cell closest to P among the cells from which T is on the pick-up cells of the heading that
    faces it (so an end-effector action at T still reaches it; at 24/m: 1 or 2 cells straight,
    1 diagonal), free in the C-space and reachable. A target within s of the start keeps the
    robot where it is (no backing up). ``found`` is False when no such cell lies within
    ``STOP_MAX_ERROR`` cells of P (next to walls, a target off the C-space): the caller then
    stops at the first path cell within round(s) of T, as before."""
    res = st.cells_per_metre
    s_m = jnp.asarray(
        [(constants.END_EFFECTOR[t] + constants.STANDOFF_EXTRA) * res for t in st.robot_types],
        jnp.float32,
    )
    off, valid = _stop_offsets(st)
    cls = jnp.asarray(st.cls)
    v = state.variant
    here = flat(st, state.pos)
    d = (target - state.pos).astype(jnp.float32)
    norm = jnp.sqrt(jnp.sum(d**2, axis=-1))
    ideal = target - s_m[:, None] * d / jnp.maximum(norm, 1e-6)[:, None]  # P, [N, 2]
    cand = target[:, None, :] + jnp.asarray(off)  # [N, K, 2]
    cf = flat(st, cand)
    ok = jnp.asarray(valid) & in_room(st, cand) & params.free[cls[:, None], v, cf]
    ok = ok & (params.dist[cls[:, None], v, cf, here[:, None]] < constants.UNREACHABLE)
    err = jnp.sum((cand - ideal[:, None, :]) ** 2, axis=-1)
    err = jnp.where(ok, err, jnp.inf)
    best = jnp.argmin(err, axis=1)
    found = jnp.min(err, axis=1) <= STOP_MAX_ERROR**2
    stay = norm <= s_m
    cell = jnp.take_along_axis(cf, best[:, None], axis=1)[:, 0]
    return jnp.where(stay, here, jnp.where(found, cell, goal)), stay | found


def _stop_index(st: EnvStatic, path: jax.Array, length: jax.Array, target: jax.Array):
    """i32[N]: first path index within round(stand-off) of the target (else the end)."""
    d2 = jnp.sum((path - target[:, None, :]) ** 2, axis=-1).astype(jnp.float32)
    idx = jnp.arange(st.path_slots)[None, :]
    near = (d2 <= jnp.asarray(st.standoff2)[:, None]) & (idx <= length[:, None])
    return jnp.where(near.any(axis=1), jnp.argmax(near, axis=1), length).astype(jnp.int32)


def pick_cells(st: EnvStatic, pos: jax.Array, head: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Cells hit by the pick-up ray, i32[N, K, 2], and which slots exist, bool[N, K]."""
    k = jnp.asarray(st.pick_k)[jnp.arange(st.n_robots), head]  # [N, K]
    cells = pos[:, None, :] + k[..., None] * DELTAS[head][:, None, :]
    return cells, k >= 0


def pickable(st: EnvStatic, state: State, pos: jax.Array, head: jax.Array):
    """(has bool[N], cube i32[N]): first free cube hit by the pick-up ray from pose (pos, head)."""
    cells, ok = pick_cells(st, pos, head)
    match = free_cube_at(state, cells) & ok[..., None]  # [N, K, M]
    first = jnp.argmax(match.any(axis=-1), axis=-1)  # nearer slot first
    hit = jnp.take_along_axis(match, first[:, None, None], axis=1)[:, 0]  # [N, M]
    return hit.any(axis=-1), jnp.argmax(hit, axis=-1).astype(jnp.int32)


def plan(
    st: EnvStatic, params: EnvParams, state: State, actions: jax.Array, key: jax.Array
) -> State:
    """Start the macro-actions of the deciding robots (``state.decide``) from flat actions."""
    s, n = st.map_size, st.n_robots
    dec = state.decide
    chan = jnp.asarray([constants.N_ACTION_CHANNELS[t] for t in st.robot_types], jnp.int32)
    a = jnp.clip(actions.astype(jnp.int32), 0, 2 * s * s - 1)
    ch = jnp.minimum(a // (s * s), chan - 1)
    i, j = (a % (s * s)) // s, a % s
    offset = params.crop[state.head, i, j]
    target = jnp.clip(state.pos + offset, 0, jnp.array([st.rows - 1, st.cols - 1]))
    cls = jnp.asarray(st.cls)
    goal = params.nearest[cls, state.variant, flat(st, target)]
    stop_goal, found = _stop_goal(st, params, state, target, goal)
    rows = params.dist[cls, state.variant, stop_goal].astype(jnp.int32)  # [N, n]
    rows_end = params.dist[cls, state.variant, goal].astype(jnp.int32)
    path, cost, length, switch = _trace(st, rows, rows_end, state.pos, state.head, dec)
    stop = jnp.where(found, switch, _stop_index(st, path, length, target))
    stop_cell = jnp.take_along_axis(path, stop[:, None, None], axis=1)[:, 0]
    last_head = heading_towards(state.pos, stop_cell, state.head)
    face = heading_towards(stop_cell, target, last_head)
    has, _ = pickable(st, state, stop_cell, face)
    draw = jax.random.normal(key, (n, 2)) * jnp.array(
        [constants.THROW_BACK_STD, constants.THROW_LATERAL_STD]
    )
    draw = draw + jnp.array([constants.THROW_BACK_MEAN, 0.0])

    def pick(new, old):
        m = dec.reshape(dec.shape + (1,) * (new.ndim - 1))
        return jnp.where(m, new, old)

    zeros = jnp.zeros((n,), jnp.float32)
    return state.replace(
        path=pick(path, state.path),
        path_cost=pick(cost, state.path_cost),
        path_len=pick(length, state.path_len),
        path_idx=pick(jnp.zeros((n,), jnp.int32), state.path_idx),
        path_stop=pick(stop, state.path_stop),
        target=pick(target, state.target),
        channel=pick(ch, state.channel),
        armed=pick(has, state.armed),
        active=state.active | dec,
        budget=pick(jnp.clip(state.budget, 0.0, st.sim_per_primitive), state.budget),
        macro_sim=pick(zeros, state.macro_sim),
        macro_elapsed=pick(zeros, state.macro_elapsed),
        hit_robot=state.hit_robot & ~dec,
        hit_obstacle=state.hit_obstacle & ~dec,
        reward_acc=pick(zeros, state.reward_acc),
        throw_draw=pick(draw.astype(jnp.float32), state.throw_draw),
        decide=jnp.zeros_like(dec),
        decisions=state.decisions + dec.sum(dtype=jnp.int32),
        inactivity=state.inactivity + dec.sum(dtype=jnp.int32),
    )


def _body_hits_obstacle(st, params, state, pos, head):
    """bool[N]: a body cell ahead of the origin (or the carried cube) is an obstacle."""
    r = jnp.arange(st.n_robots)
    front = jnp.asarray(st.front_k)[r, head]
    kmax = int(np.max(st.front_k))
    ks = jnp.arange(1, kmax + 1)
    cells = pos[:, None, :] + ks[None, :, None] * DELTAS[head][:, None, :]  # [N, K, 2]
    hit = blocked_cell(st, params, state.variant, cells) & (ks[None, :] <= front[:, None])
    carry = pos + step_delta(st, jnp.asarray(st.carry_k)[r, head], head)
    carry_hit = blocked_cell(st, params, state.variant, carry) & (state.carrying >= 0)
    return hit.any(axis=1) | carry_hit


def leading_cell(st: EnvStatic, state: State, pos: jax.Array, head: jax.Array) -> jax.Array:
    """i32[N, 2] frontmost body cell: the carried cube's cell, else the front cell."""
    r = jnp.arange(st.n_robots)
    front = pos + step_delta(st, jnp.asarray(st.front_k)[r, head], head)
    carry = pos + step_delta(st, jnp.asarray(st.carry_k)[r, head], head)
    return jnp.where((state.carrying >= 0)[:, None], carry, front)


def _open(st, params, variant, cube_pos, free, rc):
    """bool[...]: cells rc i32[..., 2] are in the room, no obstacle and hold no free cube."""
    cube = (jnp.all(cube_pos == rc[..., None, :], axis=-1) & free).any(axis=-1)
    return ~blocked_cell(st, params, variant, rc) & ~cube


def push_one(st, params, variant, cube_pos, free, lead, head):
    """What a robot whose leading cell is ``lead`` i32[2] (after a move along ``head``) does to
    the free cubes (``free`` bool[M]; cube cells ``cube_pos`` i32[M, 2]).

    Rules (gridworld/README.md, "Pushing"): the run of 1-3 cubes from ``lead`` moves one cell
    along the heading when the cell beyond is open; a single cube whose way is blocked slides
    to the one open cell 45 degrees to either side (so a cube pushed diagonally into a wall
    slides along it, one pushed straight into a flat wall stops); on straight headings a cube
    beside the leading cell that lies against an obstacle on its far side is dragged along
    (the robot's edge slides it along the wall). Returns (disp i32[M, 2] each cube's move,
    ok bool[] nothing blocks the robot)."""
    d = DELTAS[head]
    ks = jnp.arange(4)
    cells = lead[None, :] + ks[:, None] * d[None, :]  # [4, 2]
    match = jnp.all(cube_pos[None] == cells[:, None], axis=-1) & free[None]  # [4, M]
    run = jnp.cumprod(match.any(axis=1).astype(jnp.int32)).sum()  # 0..4
    beyond = lead + jnp.minimum(run, 3) * d
    beyond_open = ~blocked_cell(st, params, variant, beyond)
    straight = (run > 0) & (run < 4) & beyond_open
    d_l, d_r = DELTAS[(head + 1) % 8], DELTAS[(head + 7) % 8]
    open_l = _open(st, params, variant, cube_pos, free, lead + d_l)
    open_r = _open(st, params, variant, cube_pos, free, lead + d_r)
    slide = (run == 1) & ~beyond_open & (open_l != open_r)
    in_run = (match & (ks < run)[:, None]).any(axis=0)  # [M]
    step = jnp.where(straight, d, jnp.where(open_l, d_l, d_r))
    disp = jnp.where((in_run & (straight | slide))[:, None], step[None, :], 0)
    ok = (run == 0) | straight | slide
    # the robot's edge drags wall-side cubes beside its leading cell (straight headings only)
    nrm = jnp.stack([DELTAS[(head + 2) % 8], DELTAS[(head + 6) % 8]])  # [2, 2]
    side = lead[None, :] + nrm  # [2, 2]
    side_cube = jnp.all(cube_pos[None] == side[:, None], axis=-1) & free[None]  # [2, M]
    pinned = blocked_cell(st, params, variant, side + nrm) & (head % 2 == 0)
    has = side_cube.any(axis=1) & pinned  # [2]
    ahead_open = _open(st, params, variant, cube_pos, free, side + d[None, :])
    # ahead blocked (a corner fillet): the 45-degree slide, towards the robot's path only
    # when the leading cell pushes nothing (the far-side cell is the wall)
    into_path = (run == 0) & _open(st, params, variant, cube_pos, free, lead + d)
    via_path = has & ~ahead_open & into_path
    via_path = via_path & ~jnp.array([False, True]) | (via_path & ~via_path[::-1])  # one cube
    go = has & (ahead_open | via_path)
    side_step = jnp.where(ahead_open[:, None], d[None, :], d[None, :] - nrm)  # [2, 2]
    side_go = side_cube & go[:, None]  # [2, M]
    side_disp = (side_go[..., None] * side_step[:, None, :]).sum(axis=0)  # [M, 2]
    disp = disp + side_disp.astype(jnp.int32)
    ok = ok & ~(has & ~go).any()
    return disp, ok


def kept_cube(st: EnvStatic, state: State) -> jax.Array:
    """i32[N]: the cube an armed end-effector action (channel 1 of a hooked robot that can use
    it) is going for, found from the planned final pose, else M. The robot does not push it,
    so it can take it from any of the 8 headings (a diagonal arrival puts it at the front)."""
    tid = jnp.asarray(st.type_id)
    r = jnp.arange(st.n_robots)
    can = (tid != constants.PUSHING) & ~((tid == constants.LIFTING) & (state.carrying >= 0))
    can = can & state.active & state.armed & (state.channel == 1)
    stop_cell = state.path[r, state.path_stop]
    face = heading_towards(
        stop_cell, state.target, heading_towards(state.pos, stop_cell, state.head)
    )
    has, cube = pickable(st, state, stop_cell, face)
    return jnp.where(can & has, cube, st.n_cubes).astype(jnp.int32)


def _free_for(st: EnvStatic, state: State, keep: jax.Array) -> jax.Array:
    """bool[N, M]: the free cubes each robot pushes (all but its kept cube)."""
    free = state.cube_status == constants.CUBE_FREE
    return free[None, :] & (jnp.arange(st.n_cubes)[None, :] != keep[:, None])


def _robot_conflicts(st: EnvStatic, pos: jax.Array, new: jax.Array, mv: jax.Array):
    """(mv bool[N], hit bool[N]): movers whose move brings them within the collision distance
    of another robot's (resolved) position stay put; repeated until stable."""
    n = st.n_robots
    eye = jnp.eye(n, dtype=bool)

    def body(c):
        k, mv, hit, _ = c
        cand = jnp.where(mv[:, None], new, pos)
        d2 = jnp.sum((cand[:, None] - cand[None]) ** 2, axis=-1)
        d2_old = jnp.sum((pos[:, None] - cand[None]) ** 2, axis=-1)
        close = (d2 < st.collide2) & (d2 < d2_old) & ~eye
        h = mv & close.any(axis=1)
        return k + 1, mv & ~h, hit | h, h.any()

    # n passes at most; a pass that stops nobody leaves the next ones unchanged (early exit)
    init = (jnp.int32(0), mv, jnp.zeros((n,), bool), jnp.array(True))
    _, mv, hit, _ = jax.lax.while_loop(lambda c: (c[0] < n) & c[3], body, init)
    return mv, hit


def move_robots(st: EnvStatic, params: EnvParams, state: State):
    """Turn and move every active robot by at most one cell along its stored path.

    Returns (state, moved bool[N], hit_robot bool[N], hit_obstacle bool[N], blocked bool[N]).
    """
    n, q = st.n_robots, st.sim_per_primitive
    r = jnp.arange(n)
    act = state.active
    budget = state.budget + jnp.where(act, q, 0.0)
    moving = act & (state.path_idx < state.path_stop)
    nxt = state.path[r, jnp.minimum(state.path_idx + 1, st.path_slots - 1)]
    d = jnp.clip(nxt - state.pos, -1, 1)
    want = DIR_LUT[(d[:, 0] + 1) * 3 + d[:, 1] + 1]
    tc = TURN_COST[state.head, want]
    turn = moving & (want != state.head) & (budget >= tc)
    head = jnp.where(turn, want, state.head)
    budget = budget - jnp.where(turn, tc, 0.0)
    move_len = jnp.asarray(constants.HEADING_LENGTH, jnp.float32)[want]
    mc = (constants.SIM_STEPS_PER_METRE / st.cells_per_metre) * move_len
    try_move = moving & (head == want) & (budget >= mc)
    new = jnp.where(try_move[:, None], nxt, state.pos)
    hit_obs = try_move & _body_hits_obstacle(st, params, state, new, head)
    lead = leading_cell(st, state, new, head)
    keep = kept_cube(st, state)
    _, push_ok = jax.vmap(
        lambda f, ld, h: push_one(st, params, state.variant, state.cube_pos, f, ld, h)
    )(_free_for(st, state, keep), lead, head)
    blocked = try_move & ~hit_obs & ~push_ok
    mv, hit_rob = _robot_conflicts(st, state.pos, new, try_move & ~hit_obs & ~blocked)
    pos = jnp.where(mv[:, None], new, state.pos)
    work = jnp.where(turn, tc, 0.0) + jnp.where(mv, mc, 0.0)
    state = state.replace(
        pos=pos,
        head=head,
        path_idx=state.path_idx + mv.astype(jnp.int32),
        budget=jnp.minimum(budget - jnp.where(mv, mc, 0.0), 2 * q + 200.0),
        macro_sim=state.macro_sim + work,
        macro_elapsed=state.macro_elapsed + jnp.where(act, q, 0.0),
    )
    return state, mv, hit_rob, hit_obs, blocked


def push_cubes(st: EnvStatic, params: EnvParams, state: State, moved: jax.Array) -> State:
    """Robots that moved push cubes (``push_one``) in index order, each seeing the pushes of
    the previous ones."""
    lead = leading_cell(st, state, state.pos, state.head)
    free = _free_for(st, state, kept_cube(st, state))

    v = state.variant

    def pushes(cube_pos):
        for i in range(st.n_robots):  # unrolled: N is small, a fori_loop costs more under vmap
            disp, ok = push_one(st, params, v, cube_pos, free[i], lead[i], state.head[i])
            cube_pos = cube_pos + jnp.where(moved[i] & ok, disp, 0)
        return cube_pos

    # skipped when nobody moved
    cube_pos = jax.lax.cond(moved.any(), pushes, lambda c: c, state.cube_pos)
    return state.replace(cube_pos=cube_pos)


def sync_carried(st: EnvStatic, state: State) -> State:
    """Carried cubes follow their lifter (one cell-run ahead of its origin)."""
    r = jnp.arange(st.n_robots)
    cell = state.pos + step_delta(st, jnp.asarray(st.carry_k)[r, state.head], state.head)
    idx = jnp.where(state.carrying >= 0, state.carrying, st.n_cubes)
    return state.replace(cube_pos=state.cube_pos.at[idx].set(cell, mode="drop"))
