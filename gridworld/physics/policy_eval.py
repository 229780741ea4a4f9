"""Evaluate a grid-world policy in the pymunk reference (sim-to-sim transfer).

The policy sees the grid world's own Observation of the physics state (``GridView``: robots
snapped to cells and 8 headings, cubes to cells, the grid's camera memory), so a policy trained
in the grid world acts unchanged; its flat actions are decoded to world targets exactly as the
grid world decodes them. Episodes start from ``PhysicsEnv.reset`` (random snapped offsets,
cubes, robots, settling) and end as in the reference: every cube delivered, or 100 x N robot
decisions without a delivery; ``max_decisions`` caps an episode (flagged ``capped``, its
numbers are then lower bounds).

    view = make_view(genv)                       # the layout is read from the env's name
    results = evaluate_policy(view, policy, n_episodes=20, seed=0)   # {"time_cost": f64[20], ...}
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from gridworld import layouts
from gridworld.physics.env import PhysicsEnv
from gridworld.physics.render_obs import GridView

FIELDS = (
    "time_cost",
    "robot_collisions",
    "cubes_delivered",
    "return",
    "decisions",
    "terminated",
    "truncated",
    "capped",
)


def layout_of(genv: Any) -> str:
    """The layout a grid env was made for: ``gridworld.make`` names it '<team>-<layout>',
    ``make_custom`` '<layout>:<team>'."""
    name = str(getattr(genv, "name", ""))
    for part in (name.split("-")[-1], name.split(":")[0]):
        if part in layouts.LAYOUTS:
            return part
    raise ValueError(f"cannot tell the layout of grid env {name!r}; allowed: {layouts.LAYOUTS}")


def make_view(genv: Any, layout: str | None = None) -> GridView:
    """A ``GridView`` of a fresh ``PhysicsEnv`` with the grid env's layout and team."""
    layout = layout or layout_of(genv)
    n_cubes = layouts.layout_geometry(layout).n_cubes
    if genv.static.n_cubes != n_cubes:
        raise ValueError(
            f"the physics env spawns the reference's {n_cubes} cubes in {layout}; "
            f"the grid env has {genv.static.n_cubes}"
        )
    return GridView(genv, PhysicsEnv(layout, tuple(genv.robot_types)))


def run_episode(
    view: GridView,
    act: Callable[[jax.Array, Any, Any], Any],
    key: jax.Array,
    rng: np.random.Generator,
    max_decisions: int,
) -> dict[str, float]:
    """One physics episode with ``act(key, obs, state) -> i32[N]`` flat actions."""
    penv = view.penv
    penv.reset(rng)
    view.reset_memory()
    ret, term, trunc = 0.0, False, False
    info: dict[str, Any] = {}
    while True:
        key, k = jax.random.split(key)
        obs, state = view.observe()
        actions = np.asarray(act(k, obs, state))
        _, reward, term, trunc, info = penv.step_targets(view.targets(actions), rng=rng)
        ret += float(np.sum(reward))
        if term or trunc or info["decisions"] >= max_decisions:
            break
    return {
        "time_cost": float(info["clock_seconds"]),
        "robot_collisions": float(info["robot_collisions"]),
        "cubes_delivered": float(info["cubes_delivered"]),
        "return": ret,
        "decisions": float(info["decisions"]),
        "terminated": float(term),
        "truncated": float(trunc),
        "capped": float(not (term or trunc)),
    }


def evaluate_policy(
    view: GridView,
    policy: Callable[..., Any],
    n_episodes: int,
    seed: int,
    max_decisions: int = 2000,
) -> dict[str, np.ndarray]:
    """{field: f64[n_episodes]} (``FIELDS``) of ``policy(key, obs, state, env)`` in physics.

    Episode e uses numpy Generator seed (seed, e) for the room and throws and
    ``fold_in(key(seed), e)`` for the policy, so results are reproducible per episode.
    """
    genv = view.genv
    act = jax.jit(lambda k, o, s: policy(k, o, s, genv))
    rows = []
    for e in range(n_episodes):
        rng = np.random.default_rng([seed, e])
        key = jax.random.fold_in(jax.random.key(seed), e)
        rows.append(run_episode(view, act, key, rng, max_decisions))
    return {f: np.array([r[f] for r in rows], np.float64) for f in FIELDS}
