"""Baseline policies: uniform random and a scripted heuristic (docs/simulation.md §11 "oracle").

Both are pure JAX functions ``policy(key, obs, state, env) -> actions`` (i32[N]) usable under
``jit`` and ``vmap`` (``env`` is static: only its small tables, ``env.default_params.obstacle``,
``deliver``, ``recep_field`` and ``inv_crop``, are baked in as constants). Only the entries of
robots with ``obs.decide`` matter; the others are returned as 0 and ignored by ``env.step``.

Scripted heuristic (it reads ground truth from ``state``, allowed for a scripted baseline):

* Every deciding robot takes the nearest free cube (Euclidean, in cells) that no other robot is
  already after: not within ``CLAIM_RADIUS`` of a busy robot's target and not taken by another
  robot deciding at the same time (robots decide in index order).
* lifting: not carrying → channel 1 on the cube's cell (lift); carrying → channel 1 on the
  centre of the delivering cells (drop inside the receptacle).
* pushing: when lined up behind the cube (the cube ahead of it on the cube's way home) it drives
  to a point ``PUSH_BEYOND`` (10 cm) beyond the cube on that way; otherwise it first drives to a
  point ``PUSH_BEHIND`` behind the cube, going round the cube's side when it stands between the
  cube and the receptacle. A cube's way home is the steepest descent of the env's
  shortest-path distance to the receptacle (``recep_field``), so dividers are pushed round, not
  into. Cubes whose "behind" cell is a wall (pinned against it) are skipped.
* throwing (lift-free throw): it drives to a point ``THROW_STAGE`` on the cube's way home, then
  takes channel 1 on the cube: driving back to the cube leaves the receptacle behind it and the
  throw lands the cube ≈0.23 m further home (repeated until it is delivered).
* rescue: channel 1 on the nearest free cube.
* after a robot collision (its last macro-action hit a robot) a robot backs off 10–20 cm
  (channel 0 on the cell that far behind it, distance uniform in [10, 20] cm).
* a target beyond the egocentric map is replaced by a point on the way at the map's inscribed
  radius (channel 0, no end-effector action on the way): for a carried cube the in-reach cell
  nearest the receptacle by shortest path, otherwise the point on the straight line. A robot
  with nothing to do takes a random legal action.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gridworld import constants

PUSH_BEYOND = 0.10  # metres beyond the cube, towards the receptacle (docs/simulation.md §11)
PUSH_BEHIND = 0.09  # metres behind the cube where a pusher lines up
PUSH_SIDE = 0.12  # metres to the side when going round a cube
THROW_STAGE = 0.12  # metres on the receptacle side of the cube where a thrower lines up
CLAIM_RADIUS = 0.10  # a cube this close to a busy robot's target is taken
BACKOFF_MIN, BACKOFF_MAX = 0.10, 0.20  # metres (docs/simulation.md §11)
HOME_LOOKAHEAD = 0.09  # metres: a cube's way home is read this far ahead on the field
ESCAPE_CELLS = 5  # an escaping robot drives to a random cell at most this far away


def random_policy(key: jax.Array, obs: Any, state: Any, env: Any) -> jax.Array:
    """Uniform over each robot's legal actions (``obs.action_mask`` bool[N, A]) → i32[N].

    One uniform draw per robot picks the k-th legal index (a running count over the mask),
    instead of a categorical over N·A logits (an order of magnitude cheaper on CPU)."""
    del state, env
    mask = obs.action_mask
    count = jnp.cumsum(mask.astype(jnp.int32), axis=-1)  # [N, A]
    u = jax.random.uniform(key, mask.shape[:-1])
    k = jnp.minimum(jnp.floor(u * count[..., -1]).astype(jnp.int32), count[..., -1] - 1)
    return jnp.argmax(count > k[..., None], axis=-1).astype(jnp.int32)


@struct.dataclass
class Truth:
    """Ground truth the heuristic reads, in room-grid cells (row, col), rows downwards.

    Attributes:
      robot_rc: f32[N, 2] robot cells.
      heading: i32[N] heading index 0..7 (``constants.HEADING_DELTAS``).
      carrying: bool[N] a lifting robot holds a cube.
      hit_robot: bool[N] the robot's last macro-action ended in a robot collision.
      busy: bool[N] the robot is still executing a macro-action (not deciding).
      target_rc: f32[N, 2] the cell each robot is heading for (meaningful where ``busy``).
      cube_rc: f32[M, 2] cube cells.
      cube_free: bool[M] the cube is on the floor and not delivered.
      receptacle_rc: f32[2] centre of the delivering cells.
      free_cell: bool[N, H, W] each robot's configuration space (``[H, W]`` once a robot's
        view is taken in ``_plan_robot``).
      field: f32[N, H, W] shortest-path metres to the receptacle in each robot's C-space.
      deliver: bool[H, W] cells that pass the receptacle test.
      push_field: f32[N, H, W] cells a cube pushed by robot i still has to travel (inf: stuck).
      push_move: i32[N, H, W, 3] robot i's best push of a cube there: heading d, heading n of
        the wall it is dragged along (-1: a plain push), cells the same push repeats.
    """

    robot_rc: jax.Array
    heading: jax.Array
    carrying: jax.Array
    hit_robot: jax.Array
    busy: jax.Array
    target_rc: jax.Array
    cube_rc: jax.Array
    cube_free: jax.Array
    receptacle_rc: jax.Array
    free_cell: jax.Array
    field: jax.Array
    deliver: jax.Array
    push_field: jax.Array
    push_move: jax.Array


def _grid_shape(env: Any, n: int) -> tuple[int, int]:
    """(H, W) of the room grid (from ``env.static`` when present; the room is 1 m long)."""
    static = getattr(env, "static", None)
    if static is not None and hasattr(static, "rows"):
        return int(static.rows), int(static.cols)
    w = _cells_per_metre(env)
    return n // w, w


def _cells_per_metre(env: Any) -> int:
    static = getattr(env, "static", None)
    return int(getattr(static, "cells_per_metre", None) or env.cells_per_metre)


def _robot_classes(env: Any) -> np.ndarray:
    static = getattr(env, "static", None)
    if static is not None and hasattr(static, "cls"):
        return np.asarray(static.cls, dtype=np.int32)
    return np.zeros(len(env.robot_types), dtype=np.int32)


def _push_tables(free: np.ndarray, obstacle: np.ndarray, deliver: np.ndarray):
    """Host Dijkstra of a cube's way home under the env's push rules, for one robot C-space.

    ``free``, ``obstacle``, ``deliver``: bool[H, W]. Moves of a cube at c along heading d:
    a push (robot origin at c - 2d, then c - d, both free; the cube goes to c + d when that is
    no obstacle, else slides to the one open cell 45 degrees to a side) or, on
    straight headings, a drag along a wall (the cube lies against an obstacle at c + n; the
    robot drives past at c - n - 2d, c - n - d; the cube goes to c + d, or at a corner fillet
    to c - n + d). Cost = cells moved. Returns (field f32[H, W] cost to a delivering cell,
    inf when stuck; move i32[H, W, 3] best (heading of d, heading of n or -1, cells the same
    move repeats along the way home))."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    h, w = free.shape
    d8 = constants.HEADING_DELTAS
    room = lambda r, c: 0 <= r < h and 0 <= c < w  # noqa: E731
    open_ = lambda r, c: room(r, c) and not obstacle[r, c]  # noqa: E731
    ok = lambda r, c: room(r, c) and bool(free[r, c])  # noqa: E731
    edges = []  # (src, dst, cost, d, n)
    for r in range(h):
        for c in range(w):
            if obstacle[r, c] or deliver[r, c]:
                continue
            for k, (dr, dc) in enumerate(d8):
                step = float(np.hypot(dr, dc))
                if ok(r - 2 * dr, c - 2 * dc) and ok(r - dr, c - dc):
                    if open_(r + dr, c + dc):
                        edges.append((r * w + c, (r + dr) * w + c + dc, step, k, -1))
                    else:  # the one open cell 45 degrees to a side (slides along a wall)
                        sides = [d8[(k + 1) % 8], d8[(k + 7) % 8]]
                        to = [(r + a, c + b) for a, b in sides if open_(r + a, c + b)]
                        if len(to) == 1:
                            edges.append((r * w + c, to[0][0] * w + to[0][1], 2.0, k, -1))
                if k % 2:
                    continue
                for kn in ((k + 2) % 8, (k + 6) % 8):
                    nr, nc = d8[kn]
                    if open_(r + nr, c + nc):
                        continue  # not against an obstacle on that side
                    lr, lc = r - nr, c - nc  # the robot's leading cell beside the cube
                    if not (ok(lr - 2 * dr, lc - 2 * dc) and ok(lr - dr, lc - dc)):
                        continue
                    if open_(r + dr, c + dc):
                        edges.append((r * w + c, (r + dr) * w + c + dc, 1.0, k, kn))
                    elif open_(lr + dr, lc + dc):
                        edges.append((r * w + c, (lr + dr) * w + lc + dc, 1.5, k, kn))
    n = h * w
    e = np.array(edges, np.float64).reshape(-1, 5)
    src, dst = e[:, 0].astype(int), e[:, 1].astype(int)
    graph = coo_matrix((e[:, 2], (dst, src)), shape=(n, n)).tocsr()  # reversed edges
    homes = np.flatnonzero(deliver.ravel())
    field = np.full(n, np.inf)
    if len(homes) and len(e):
        field = dijkstra(graph, indices=homes, min_only=True)
    move = np.full((n, 3), -1, np.int32)
    best = np.full(n, np.inf)
    for a, b, cost, k, kn in zip(src, dst, e[:, 2], e[:, 3], e[:, 4], strict=True):
        if cost + field[b] < best[a] - 1e-9 and np.isfinite(field[b]):
            best[a] = cost + field[b]
            move[a] = (int(k), int(kn), int(b))
    run = np.zeros(n, np.int32)
    for a in np.argsort(field):  # nearer home first, so run[b] is final when a reads it
        k, kn, b = move[a]
        if k < 0:
            continue
        straight_on = b - a == d8[k][0] * w + d8[k][1]  # not a corner slide
        same = straight_on and move[b, 0] == k and move[b, 1] == kn
        run[a] = 1 + (run[b] if same else 0)
    move[:, 2] = run
    return field.reshape(h, w).astype(np.float32), move.reshape(h, w, 3)


_TABLES: dict[int, tuple[Any, dict[str, np.ndarray]]] = {}


def _static_tables(env: Any) -> dict[str, np.ndarray]:
    """Host-side constants from ``env.default_params`` (small tables only; cached per env)."""
    hit = _TABLES.get(id(env))
    if hit is not None and hit[0] is env:
        return hit[1]
    tab = _build_tables(env)
    _TABLES[id(env)] = (env, tab)
    return tab


def _build_tables(env: Any) -> dict[str, np.ndarray]:
    params = env.default_params
    obstacle = np.asarray(params.obstacle)
    h, w = _grid_shape(env, obstacle.shape[-1])
    deliver = np.asarray(params.deliver).reshape(-1, h, w)
    rr, cc = np.mgrid[0:h, 0:w]
    centre = np.zeros((deliver.shape[0], 2), dtype=np.float32)
    for v in range(deliver.shape[0]):
        if deliver[v].any():
            centre[v] = (rr[deliver[v]].mean(), cc[deliver[v]].mean())
    field = np.asarray(params.recep_field, dtype=np.float32).reshape(-1, deliver.shape[0], h, w)
    free = np.asarray(params.free).reshape(-1, deliver.shape[0], h, w)
    obstacle = obstacle.reshape(-1, h, w)
    classes = _robot_classes(env)
    pf = np.full((len(classes), deliver.shape[0], h, w), np.inf, np.float32)
    pm = np.full((len(classes), deliver.shape[0], h, w, 3), -1, np.int32)
    for i, kind in enumerate(env.robot_types):
        if kind == "pushing":
            for v in range(deliver.shape[0]):
                pf[i, v], pm[i, v] = _push_tables(free[classes[i], v], obstacle[v], deliver[v])
    return {
        "push_field": pf,  # [N, V, H, W] cells a pushed cube still has to go (inf: stuck)
        "push_move": pm,  # [N, V, H, W, 3] best push: heading, wall side heading, repeats
        "free": free[classes],  # [N, V, H, W] each robot's configuration space
        "centre": centre,
        "deliver": deliver,
        "field": field[_robot_classes(env)],  # [N, V, H, W]
    }


def ground_truth(obs: Any, state: Any, env: Any) -> Truth:
    """Read the heuristic's ground truth from the env state (see :class:`Truth`)."""
    tab = _static_tables(env)
    v = state.variant
    return Truth(
        robot_rc=state.pos.astype(jnp.float32),
        heading=state.head.astype(jnp.int32),
        carrying=state.carrying >= 0,
        hit_robot=state.hit_robot & obs.decide,
        busy=~obs.decide,
        target_rc=state.target.astype(jnp.float32),
        cube_rc=state.cube_pos.astype(jnp.float32),
        cube_free=state.cube_status == constants.CUBE_FREE,
        receptacle_rc=jnp.asarray(tab["centre"])[v],
        free_cell=jnp.asarray(tab["free"])[:, v],
        field=jnp.asarray(tab["field"])[:, v],
        deliver=jnp.asarray(tab["deliver"])[v],
        push_field=jnp.asarray(tab["push_field"])[:, v],
        push_move=jnp.asarray(tab["push_move"])[:, v],
    )


def _heading_vec(heading: jax.Array) -> jax.Array:
    """f32[..., 2] unit (drow, dcol) of a heading index."""
    d = jnp.asarray(constants.HEADING_DELTAS, jnp.float32)[heading]
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def _unit(v: jax.Array) -> jax.Array:
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-6)


def _inside(free_cell: jax.Array, rc: jax.Array) -> jax.Array:
    """bool[...]: the cell nearest to ``rc`` (f32[..., 2]) is a free room cell."""
    h, w = free_cell.shape
    r = jnp.round(rc[..., 0]).astype(jnp.int32)
    c = jnp.round(rc[..., 1]).astype(jnp.int32)
    ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    return ok & free_cell[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]


def _descent(field: jax.Array, free_cell: jax.Array, origin: jax.Array, radius: float):
    """f32[2]: the free cell within ``radius`` cells of ``origin`` with the lowest ``field``
    (f32[H, W]); ties go to the nearer cell."""
    h, w = field.shape
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    cells = jnp.stack([rr, cc], -1).astype(jnp.float32)
    d = jnp.linalg.norm(cells - origin, axis=-1)
    score = jnp.where((d <= radius) & free_cell, field + 1e-3 * d, jnp.inf)
    k = jnp.argmin(score)
    return cells.reshape(-1, 2)[k]


def _home_dirs(t: Truth, i: int, cpm: float) -> jax.Array:
    """f32[M, 2]: unit direction of each cube's way home (robot ``i``'s distance field)."""
    radius = max(HOME_LOOKAHEAD * cpm, 1.5)
    ahead = jax.vmap(lambda o: _descent(t.field[i], t.free_cell, o, radius))(t.cube_rc)
    straight = _unit(t.receptacle_rc[None] - t.cube_rc)
    moved = jnp.linalg.norm(ahead - t.cube_rc, axis=-1, keepdims=True) > 0.5
    return jnp.where(moved, _unit(ahead - t.cube_rc), straight)


DIRS4 = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)], np.float32)  # final driving directions


def _dir8(u: jax.Array) -> jax.Array:
    """f32[..., 2]: the 8-connected unit move (drow, dcol) closest in angle to ``u``."""
    d = jnp.asarray(constants.HEADING_DELTAS, jnp.float32)
    score = (u[..., None, :] * _unit(d)).sum(-1)
    # A one-hot select, not ``d[argmax]``: XLA:CPU (jax 0.11.2) fails to compile the gather of
    # this constant fused into the egocentric-action arithmetic for a lone pusher.
    pick = jnp.argmax(score, axis=-1)[..., None] == jnp.arange(d.shape[0])
    return jnp.where(pick[..., None], d, 0.0).sum(-2)


def _stop_at(x: jax.Array, arrive: jax.Array) -> jax.Array:
    """f32[2]: the cell to click so that a robot arriving along the 8-move ``arrive`` stops at
    ``x`` (a macro-action stops within the two-cell stand-off of the clicked cell)."""
    straight = (arrive[0] == 0) | (arrive[1] == 0)
    return x + arrive * jnp.where(straight, 2.0, 1.0)


def _hooked_target(t: Truth, i: int, cube: jax.Array, allowed_dirs: jax.Array, diag_ok: bool):
    """(target f32[2], use the end effector bool[]) of a hooked robot going for ``cube``.

    The pick-up ray finds a cube two cells straight ahead or one cell diagonally ahead of where
    the robot stops, and a diagonal approach pushes the cube away first, so the robot lines up
    on a row or column through the cube (``allowed_dirs`` bool[4] selects the final driving
    directions ``DIRS4``), then clicks the cube.
    """
    pos = t.robot_rc[i]
    dirs4 = jnp.asarray(DIRS4)
    off = cube - pos  # [2]
    along = dirs4 @ off  # [4] distance still to drive along each direction
    perp = off[None] - along[:, None] * dirs4  # [4, 2] sideways offset from each line
    on_line = (jnp.abs(perp).sum(-1) == 0) & (along >= 2) & allowed_dirs
    ready = on_line.any()
    if diag_ok:
        ready = ready | jnp.all(jnp.abs(off) == 1)
    # Move sideways onto a line, stopping exactly on it: line cell = cube - along * e.
    line_cell = cube[None] - along[:, None] * dirs4
    click = line_cell + 2.0 * _unit(perp)  # 2 cells beyond it, on the far side (_stop_at)
    valid = allowed_dirs & (along >= 2) & _inside(t.free_cell, line_cell)
    valid = valid & _inside(t.free_cell, click) & _inside(t.free_cell, cube[None] - 2 * dirs4)
    cost = jnp.where(valid, jnp.abs(perp).sum(-1) + along, jnp.inf)
    best = jnp.argmin(cost)
    # Otherwise go round to a point four cells out on an allowed line.
    stage = cube[None] - 4.0 * dirs4
    stage_ok = allowed_dirs & _inside(t.free_cell, stage)
    stage_cost = jnp.where(stage_ok, jnp.linalg.norm(stage - pos, axis=-1), jnp.inf)
    sb = jnp.argmin(stage_cost)
    stage_click = _stop_at(stage[sb], _dir8(stage[sb] - pos))
    target = jnp.where(jnp.isfinite(cost[best]), click[best], stage_click)
    return jnp.where(ready, cube, target), ready


def _push_moves(t: Truth, i: int) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Best push of every cube for pushing robot ``i``, read from its push tables.

    Returns (v f32[M, 2] the cell the robot's front drives into first: the cube, or for a drag
    along a wall the cell beside it; d f32[M, 2] the driving move; m f32[M] cells to push on;
    pushable bool[M] the cube has a way home)."""
    h, w = t.free_cell.shape
    r = jnp.clip(jnp.round(t.cube_rc[:, 0]).astype(jnp.int32), 0, h - 1)
    c = jnp.clip(jnp.round(t.cube_rc[:, 1]).astype(jnp.int32), 0, w - 1)
    move = t.push_move[i, r, c]  # [M, 3]
    d8 = jnp.asarray(constants.HEADING_DELTAS, jnp.float32)
    d = d8[jnp.maximum(move[:, 0], 0)]
    side = jnp.where((move[:, 1] >= 0)[:, None], d8[jnp.maximum(move[:, 1], 0)], 0.0)
    pushable = jnp.isfinite(t.push_field[i, r, c]) & (move[:, 0] >= 0)
    return t.cube_rc - side, d, jnp.maximum(move[:, 2], 1).astype(jnp.float32), pushable


def _push_target(t: Truth, i: int, cube: jax.Array, d: jax.Array, m: jax.Array) -> jax.Array:
    """f32[2] where pushing robot ``i`` should drive to push ``cube`` m cells along move d."""
    pos = t.robot_rc[i]
    dd = d @ d
    n = jnp.array([-d[1], d[0]])
    rel = pos - cube
    k = -(rel @ d) / dd
    lined = jnp.all(rel == -jnp.round(k) * d) & (k >= 2) & (k <= 4)
    behind = cube - 2.0 * d
    near = jnp.linalg.norm(pos - behind) <= 1.0
    straight = (d[0] == 0) | (d[1] == 0)
    push = cube + (m + jnp.where(straight, 1.0, 0.0)) * d
    lateral = (rel @ n) / dd
    in_the_way = (k < 1) & (jnp.abs(lateral) <= 2)
    side = cube + jnp.where(lateral >= 0, 1.0, -1.0) * 3.0 * _unit(n) - 1.0 * d
    stage = jnp.where(in_the_way, side, _stop_at(behind, _dir8(behind - pos)))
    return jnp.where(lined | near, push, stage)


def _plan_robot(key: jax.Array, t: Truth, i: int, kind: str, taken: jax.Array, cpm: float, s: int):
    """(target f32[2], channel i32[], cube taken i32[] or -1, has a plan bool[]) of robot i."""
    t = t.replace(free_cell=t.free_cell[i])
    pos = t.robot_rc[i]
    allowed = t.cube_free & ~taken
    home = _home_dirs(t, i, cpm) if kind == "throwing" else None
    goal = t.cube_rc
    if kind == "pushing":
        push_v, push_d, push_m, pushable = _push_moves(t, i)
        allowed = allowed & pushable
        goal = push_v - 2.0 * push_d  # where the robot lines up
    dist = jnp.where(allowed, jnp.linalg.norm(goal - pos, axis=-1), jnp.inf)
    idx = jnp.argmin(dist).astype(jnp.int32)
    found = jnp.isfinite(dist[idx])
    cube = t.cube_rc[idx]
    carrying = t.carrying[i] if kind == "lifting" else jnp.bool_(False)
    if kind in ("lifting", "rescue"):
        target, ready = _hooked_target(t, i, cube, jnp.ones((4,), bool), diag_ok=True)
        channel = ready.astype(jnp.int32)
    if kind == "lifting":
        far = jnp.linalg.norm(t.receptacle_rc - pos) > s / 2 - 1.0
        via = _descent(t.field[i], t.free_cell, pos, s / 2 - 1.0)
        home_target = jnp.where(far, via, t.receptacle_rc)
        target = jnp.where(carrying, home_target, target)
        channel = jnp.where(carrying, jnp.where(far, 0, 1), channel).astype(jnp.int32)
    elif kind == "pushing":
        v, d, m = push_v[idx], push_d[idx], push_m[idx] - 1.0
        target, channel = _push_target(t, i, v, d, m), jnp.int32(0)
    elif kind == "throwing":
        # Drive away from home onto the cube: the throw lands it behind, towards home.
        dirs = (jnp.asarray(DIRS4) @ home[idx]) <= -0.3
        dirs = jnp.where(dirs.any(), dirs, jnp.ones((4,), bool))
        target, ready = _hooked_target(t, i, cube, dirs, diag_ok=False)
        channel = ready.astype(jnp.int32)
    plan = found | carrying
    # Back off away from the nearest other robot (straight back when none is close).
    k_len, k_ang = jax.random.split(key)
    back = (BACKOFF_MIN + (BACKOFF_MAX - BACKOFF_MIN) * jax.random.uniform(k_len)) * cpm + 2.0
    others = jnp.linalg.norm(t.robot_rc - pos, axis=-1).at[i].set(jnp.inf)
    away = _unit(pos - t.robot_rc[jnp.argmin(others)])
    away = jnp.where(others.min() <= 3.0, away, -_heading_vec(t.heading[i]))
    ang = jax.random.uniform(k_ang, minval=-0.6, maxval=0.6)
    rot = jnp.array([[jnp.cos(ang), -jnp.sin(ang)], [jnp.sin(ang), jnp.cos(ang)]])
    backoff = pos + back * (rot @ away)
    hit = t.hit_robot[i]
    target = jnp.where(hit, backoff, target)
    channel = jnp.where(hit, 0, channel).astype(jnp.int32)
    chosen = jnp.where(found & ~hit & ~carrying, idx, -1).astype(jnp.int32)
    return target, channel, chosen, plan | hit


def egocentric_action(
    env: Any, robot_rc: jax.Array, heading: jax.Array, target_rc: jax.Array, channel: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Flat action index (c·S·S + i·S + j) of world cell ``target_rc`` (f32[2]) for a robot at
    ``robot_rc`` facing ``heading``. A target beyond the map's inscribed circle is pulled in
    along the line and its end-effector channel dropped.

    Returns (action i32[], clipped bool[]).
    """
    s = int(env.map_size)
    delta = target_rc - robot_rc
    dist = jnp.linalg.norm(delta)
    limit = s / 2 - 1.0
    clipped = dist > limit + 0.5
    delta = jnp.where(clipped, delta * (limit / jnp.maximum(dist, 1e-6)), delta)
    off = jnp.clip(jnp.round(delta).astype(jnp.int32), -s, s)
    inv_crop = getattr(env.default_params, "inv_crop", None)
    if inv_crop is not None:  # the env's own (drow, dcol) -> pixel table, i32[8, 2S+1, 2S+1]
        pixel = jnp.asarray(np.asarray(inv_crop))[heading, off[0] + s, off[1] + s]
    else:  # robot at pixel (S/2, S/2) facing up: right = j - S/2, forward = S/2 - i
        f = _heading_vec(heading)
        fwd, rgt = delta @ f, delta @ jnp.array([f[1], -f[0]])
        i = jnp.clip(jnp.round(s // 2 - fwd), 0, s - 1).astype(jnp.int32)
        j = jnp.clip(jnp.round(s // 2 + rgt), 0, s - 1).astype(jnp.int32)
        pixel = i * s + j
    channel = jnp.where(clipped, 0, channel).astype(jnp.int32)
    return channel * s * s + pixel.astype(jnp.int32), clipped


def scripted_policy(key: jax.Array, obs: Any, state: Any, env: Any) -> jax.Array:
    """Scripted heuristic (module docstring) → i32[N] actions for the deciding robots.

    Args:
      key: PRNG key (back-off distances, random fallback).
      obs: ``Observation`` of one env (``decide`` bool[N], ``action_mask`` bool[N, A]).
      state: the env ``State`` (ground truth).
      env: the static environment.
    """
    t = ground_truth(obs, state, env)
    cpm = float(_cells_per_metre(env))
    s = int(env.map_size)
    n = len(env.robot_types)
    k_rand, k_back, k_esc = jax.random.split(key, 3)
    fallback = random_policy(k_rand, obs, state, env)
    back_keys = jax.random.split(k_back, n)
    esc_keys = jax.random.split(k_esc, n)
    # Cubes the busy robots are after: near their current target.
    near = jnp.linalg.norm(t.cube_rc[None] - t.target_rc[:, None], axis=-1) <= CLAIM_RADIUS * cpm
    taken = jnp.any(near & t.busy[:, None], axis=0)
    # Escapes: a robot whose last macro-action was blocked short of its stop (a cube pinned
    # against a wall), or that would repeat a macro-action that did not move it, drives to a
    # random cell at most ESCAPE_CELLS away (a random action anywhere would push cubes into
    # walls on the way).
    blocked = (state.path_idx < state.path_stop) & ~state.hit_robot
    crop = jnp.asarray(np.asarray(env.default_params.crop))  # i32[8, S, S, 2]
    hw = jnp.asarray(t.free_cell.shape[1:], jnp.int32)  # the env clips targets to the grid
    actions = []
    for i, kind in enumerate(env.robot_types):
        target, channel, chosen, has_plan = _plan_robot(back_keys[i], t, i, kind, taken, cpm, s)
        a, _ = egocentric_action(env, t.robot_rc[i], t.heading[i], target, channel)
        pix = a % (s * s)
        cell = jnp.clip(state.pos[i] + crop[state.head[i], pix // s, pix % s], 0, hw - 1)
        repeat = (state.path_stop[i] == 0) & jnp.all(cell == state.target[i])
        escape = blocked[i] | (repeat & ~t.hit_robot[i])
        jitter = jax.random.randint(esc_keys[i], (2,), -ESCAPE_CELLS, ESCAPE_CELLS + 1)
        a_esc, _ = egocentric_action(
            env, t.robot_rc[i], t.heading[i], t.robot_rc[i] + jitter.astype(jnp.float32), 0
        )
        a = jnp.where(escape, a_esc, jnp.where(has_plan, a, fallback[i]))
        actions.append(jnp.where(obs.action_mask[i, a], a, fallback[i]))
        taken = taken | ((jnp.arange(t.cube_rc.shape[0]) == chosen) & obs.decide[i])
    actions = jnp.stack(actions).astype(jnp.int32)
    return jnp.where(obs.decide, actions, 0)


# The baseline policies by name (evaluation commands, the trainer's baseline table, benchmarks).
BY_NAME = {"random": random_policy, "scripted": scripted_policy}
