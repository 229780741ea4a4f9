"""The 16 scenario names of the paper, ``make`` and ``make_custom``, and grid-drawn envs."""

from __future__ import annotations

import math
import re

from gridworld import constants, layouts, tables
from gridworld.env import GridWorld

TEAMS = {
    "4L": ("lifting",) * 4,
    "4P": ("pushing",) * 4,
    "4R": ("rescue",) * 4,
    "2L2P": ("lifting", "lifting", "pushing", "pushing"),
    "2L2T": ("lifting", "lifting", "throwing", "throwing"),
}
SCENARIOS = (
    "4L-SmallEmpty", "4L-SmallDivider", "4L-LargeEmpty", "4L-LargeDoors", "4L-LargeTunnels",
    "4L-LargeRooms", "4P-SmallEmpty", "4P-SmallDivider", "4P-LargeEmpty", "4R-SmallEmpty",
    "4R-LargeEmpty", "2L2P-LargeEmpty", "2L2P-LargeDoors", "2L2P-LargeRooms", "2L2T-LargeEmpty",
    "2L2T-LargeDoors",
)  # fmt: skip
TEAM_LETTERS = {"L": "lifting", "P": "pushing", "T": "throwing", "R": "rescue"}
RESOLUTIONS = (24, 48, 96)
OVERRIDES = (
    "gamma_primitive",
    "primitive_steps_per_cell",
    "n_cubes",
    "robot_penalty",
    "obstacle_penalty",
)


def _check_overrides(cells_per_metre: int, overrides: dict) -> None:
    if not isinstance(cells_per_metre, int) or cells_per_metre < 8:
        raise ValueError(
            f"cells_per_metre must be an int >= 8 (tested: {RESOLUTIONS}), got {cells_per_metre!r}"
        )
    bad = sorted(set(overrides) - set(OVERRIDES))
    if bad:
        raise ValueError(f"unknown parameter(s) {bad}; allowed: {', '.join(OVERRIDES)}")
    g = overrides.get("gamma_primitive", 0.95)
    if not 0.0 < float(g) <= 1.0:
        raise ValueError(f"gamma_primitive must be in (0, 1], got {g!r}")
    k = overrides.get("primitive_steps_per_cell", 1)
    if not isinstance(k, int) or k < 1:
        raise ValueError(f"primitive_steps_per_cell must be an int >= 1, got {k!r}")
    m = overrides.get("n_cubes", 1)
    if not isinstance(m, int) or m < 1:
        raise ValueError(f"n_cubes must be an int >= 1, got {m!r}")
    for name in ("robot_penalty", "obstacle_penalty"):
        v = overrides.get(name, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v < math.inf:
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")


def _check_team(team) -> tuple[str, ...]:
    team = tuple(team)
    bad = [t for t in team if t not in constants.ROBOT_TYPES]
    if not team or bad:
        raise ValueError(
            f"bad robot type(s) {bad or team!r}; allowed: {', '.join(constants.ROBOT_TYPES)}"
        )
    if "rescue" in team and set(team) != {"rescue"}:
        raise ValueError(f"rescue robots cannot be mixed with other types, got {team!r}")
    return team


def make_custom(
    layout: str, team, cells_per_metre: int = 24, name: str | None = None, **overrides
) -> GridWorld:
    """Any layout (``layouts.LAYOUTS``) with any team of robot types (``ROBOT_TYPES``).

    Overrides: gamma_primitive (default 0.95), primitive_steps_per_cell (default 1),
    n_cubes (default 10 small / 20 large), robot_penalty and obstacle_penalty (reward lost
    per robot per collision; the reference's 1.0 and 0.25)."""
    if layout not in layouts.LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; allowed: {', '.join(layouts.LAYOUTS)}")
    team = _check_team(team)
    _check_overrides(cells_per_metre, overrides)
    rescue = team[0] == "rescue"
    radius = max(constants.RADIUS[t] for t in team)
    variants = tables.layout_variants(layout, cells_per_metre, radius, rescue=rescue)
    n_cubes = overrides.pop("n_cubes", 10 if layout.startswith("Small") else 20)
    return GridWorld(
        variants,
        team,
        cells_per_metre,
        n_cubes,
        rescue=rescue,
        name=name or f"{layout}:{'+'.join(team)}",
        **overrides,
    )


def parse_scenario(name: str) -> tuple[tuple[str, ...], str]:
    """``"<team>-<Layout>"`` -> (robot types, layout), e.g. ``"1L2P-SmallEmpty"``.

    The team is counts and letters (L lifting, P pushing, T throwing, R rescue), as in the
    paper's 16 names (``SCENARIOS``); any other composition of the six layouts works too.
    """
    team_code, sep, layout = str(name).partition("-")
    groups = re.fullmatch(r"(?:[1-9][0-9]*[LPTR])+", team_code) if sep else None
    if groups is None or layout not in layouts.LAYOUTS:
        raise ValueError(
            f"unknown scenario {name!r}; allowed: the paper's {', '.join(SCENARIOS)}, or any "
            "'<counts><L|P|T|R>...-<layout>' such as '1L-SmallEmpty' with layout one of "
            f"{', '.join(layouts.LAYOUTS)}"
        )
    team: list[str] = []
    for count, letter in re.findall(r"([0-9]+)([LPTR])", team_code):
        team += [TEAM_LETTERS[letter]] * int(count)
    return _check_team(team), layout


def make(name: str, cells_per_metre: int = 24, **overrides) -> GridWorld:
    """A scenario by name: one of the paper's 16 (``SCENARIOS``), e.g. ``make("4L-LargeDoors")``,
    or any team composed the same way (``parse_scenario``), e.g. ``make("1L-SmallEmpty")``."""
    team, layout = parse_scenario(name)
    return make_custom(layout, team, cells_per_metre, name=name, **overrides)


def make_from_grid(
    rows: list[str], team, cells_per_metre: int = 24, n_cubes: int = 4, **overrides
) -> GridWorld:
    """An env on a hand-drawn grid ('#' obstacle, '.' floor, 'R' receptacle), one variant."""
    team = _check_team(team)
    _check_overrides(cells_per_metre, {**overrides, "n_cubes": n_cubes})
    rescue = team[0] == "rescue"
    return GridWorld(
        [tables.grid_variant(rows)], team, cells_per_metre, n_cubes, rescue=rescue, **overrides
    )
