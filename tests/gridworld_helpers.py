"""Shared hand-drawn test world for the grid-world dynamics tests.

Rows 1-13 are an open room with a wall piece (col 11, rows 5-8) and a receptacle (R) at the
bottom right; rows 15-17 hold three closed pockets where robots that are not under test sit
and "stay" (a stay macro-action ends at once, so a parked robot decides every primitive step).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

import gridworld

GRID = [
    "########################",
    "#......................#",
    "#......................#",
    "#......................#",
    "#......................#",
    "#..........#...........#",
    "#..........#...........#",
    "#..........#...........#",
    "#..........#...........#",
    "#......................#",
    "#......................#",
    "#..................RRRR#",
    "#..................RRRR#",
    "#..................RRRR#",
    "########################",
    "#...#...#...############",
    "#...#...#...############",
    "#...#...#...############",
    "########################",
]
POCKETS = [(16, 2), (16, 6), (16, 10)]
DUMMY_CUBE = (13, 1)  # out of the way of every test
TEAM = ("lifting", "pushing", "throwing", "lifting")


@functools.cache
def world(team=TEAM, n_cubes=6):
    env = gridworld.make_from_grid(GRID, team, n_cubes=n_cubes)
    return env, env.default_params, jax.jit(env.step)


def place(env, params, robots: dict[int, tuple[int, int, int]], cubes=()):
    """Robots given as {index: (row, col, heading)}; the others go to the pockets."""
    pos, head, k = [], [], 0
    for i in range(env.n_robots):
        if i in robots:
            r, c, h = robots[i]
        else:
            (r, c), h = POCKETS[k], 0
            k += 1
        pos.append((r, c))
        head.append(h)
    cubes = list(cubes) + [DUMMY_CUBE]  # keeps the episode from terminating at once
    return env.place(params, np.array(pos), np.array(head), np.array(cubes).reshape(-1, 2))


def stay(env, state, i):
    return gridworld.cell_to_action(env, state, i, state.pos[i], 0)


def act(env, state, orders: dict[int, tuple[tuple[int, int], int]]):
    """i32[N] actions: orders {robot: (cell, channel)}; everyone else stays."""
    out = []
    for i in range(env.n_robots):
        if i in orders:
            cell, ch = orders[i]
            out.append(gridworld.cell_to_action(env, state, i, jnp.array(cell), ch))
        else:
            out.append(stay(env, state, i))
    return jnp.stack(out)


def run(env, params, step, state, orders, until, max_steps=200, key=0, patch=None, finish=True):
    """Give ``orders`` to the deciding robots, then keep stepping (others stay) until robot
    ``until`` decides again. Returns (state, steps: list of (obs, reward, term, trunc, info))."""
    obs_decide = state.decide
    steps = []
    k = jax.random.key(key)
    for n in range(max_steps):
        orders_now = {i: o for i, o in orders.items() if bool(obs_decide[i])} if n == 0 else {}
        actions = act(env, state, orders_now)
        k, sub = jax.random.split(k)
        if n == 1 and patch is not None:
            state = patch(state)
        obs, state, reward, term, trunc, info = step(sub, state, actions, params)
        steps.append((obs, reward, term, trunc, info))
        obs_decide = obs.decide
        if bool(obs.decide[until]) or bool(term) or bool(trunc):
            return state, steps
    assert not finish, "robot never finished"
    return state, steps


def total(steps, key):
    return sum(float(s[4][key]) for s in steps)
