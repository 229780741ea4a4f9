"""gridworld: the Spatial Intention Maps multi-robot tasks as a pure-JAX, vmapped grid world.

    env = gridworld.make("4L-LargeDoors")   # or "1L2P-SmallEmpty", or make_custom(layout, team)
    obs, state = env.reset(key, env.default_params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, actions, params)

See docs/architecture.md §1 and gridworld/README.md.
"""

from gridworld.env import GridWorld, cell_to_action
from gridworld.registry import (
    SCENARIOS,
    TEAMS,
    make,
    make_custom,
    make_from_grid,
    parse_scenario,
)
from gridworld.types import EnvParams, Observation, State

__all__ = [
    "SCENARIOS",
    "TEAMS",
    "EnvParams",
    "GridWorld",
    "Observation",
    "State",
    "cell_to_action",
    "make",
    "make_custom",
    "make_from_grid",
    "parse_scenario",
]
