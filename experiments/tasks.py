"""What the comparison commands report on each kind of task (grid world or SMAX).

:mod:`experiments.compare` and :mod:`experiments.ablate` train through ``experiments.train`` on
any scenario it accepts; a :class:`TaskReport` says which final-evaluation metrics their tables
hold, which way is better, where their learning curves come from and what the paper reports.
"""

from __future__ import annotations

import dataclasses

from experiments import paper
from experiments.settings import SMAX_PREFIX


@dataclasses.dataclass(frozen=True)
class TaskReport:
    """The reporting profile of one kind of task.

    metrics: table name -> key in ``final_eval.json`` (``<key>_mean`` per member).
    labels / higher_is_better: per table name. curves: curve name -> (log, row key, label):
    ``log`` "train" reads the members' chunk rows (training episodes), "eval" the periodic
    greedy evaluations of ``metrics/eval.jsonl``. eval_every: train's ``--eval-every`` in a
    comparison (chunks; 0: only the final evaluation). eval_episodes: greedy episodes per
    seed by default. baselines: whether the random and scripted policies are evaluated.
    """

    kind: str
    metrics: dict[str, str]
    labels: dict[str, str]
    higher_is_better: dict[str, bool]
    curves: dict[str, tuple[str, str, str]]
    x_label: str
    eval_every: int
    eval_episodes: int
    baselines: bool


GRID = TaskReport(
    kind="grid",
    metrics={
        "cubes": "cubes_delivered",
        "time_cost": "time_cost",
        "collisions": "robot_collisions",
        "return": "return",
    },
    labels={
        "cubes": "cubes delivered",
        "time_cost": "time cost (s)",
        "collisions": "robot collisions",
        "return": "return",
    },
    higher_is_better={"cubes": True, "time_cost": False, "collisions": False, "return": True},
    curves={
        "cubes": ("train", "cubes", "cubes delivered per training episode"),
        "collisions": ("train", "collisions", "robot collisions per training episode"),
    },
    x_label="robot decisions per seed",
    eval_every=0,
    eval_episodes=20,
    baselines=True,
)

SMAX = TaskReport(
    kind="smax",
    metrics={"win_rate": "win_rate", "return": "return"},
    labels={"win_rate": "test win rate", "return": "test return"},
    higher_is_better={"win_rate": True, "return": True},
    curves={
        "win_rate": ("eval", "win_rate_mean", "test win rate"),
        "return": ("eval", "return_mean", "test return"),
    },
    x_label="env steps per seed",
    eval_every=2,
    eval_episodes=32,
    baselines=False,
)


def report_for(scenario: str) -> TaskReport:
    """SMAX for ``smax:<map>``, else the grid world (the scenario is checked elsewhere)."""
    return SMAX if scenario.startswith(SMAX_PREFIX) else GRID


def check_scenario(scenario: str) -> None:
    """ValueError naming the scenario and the allowed ones (the training CLI's rule)."""
    from experiments import settings as st
    from experiments import train

    st.check_scenario(scenario, train.load_backend(scenario))


def paper_record(scenario: str) -> dict[str, dict[str, object]]:
    """The paper's figures for ``scenario`` (empty when it reports none).

    Grid world: ``{"qrainbow" | "baseline": {"time_cost": [mean, std], "collisions": [mean,
    std]}}`` (Tables III, IV; every cube delivered). SMAX: ``{method: {"win_rate": fraction,
    "smac_map": the SMAC map of Table II this map stands for}}``.
    """
    if report_for(scenario) is SMAX:
        return {
            name: {"win_rate": rate / 100, "smac_map": smac}
            for name, smac, rate in paper.smac_win_rates(scenario.removeprefix(SMAX_PREFIX))
        }
    if scenario not in paper.TIME_COST_S:
        return {}
    return {
        method: {
            "time_cost": list(paper.TIME_COST_S[scenario][method]),
            "collisions": list(paper.ROBOT_COLLISIONS[scenario][method]),
        }
        for method in ("qrainbow", "baseline")
    }


def paper_rows(task: TaskReport, record: dict) -> list[tuple[str, dict[str, str]]]:
    """``paper_record``'s figures as table rows: [(label, {table name: cell text})]."""
    rows = []
    for method, p in record.items():
        if task is SMAX:
            label = f"paper: {method} on {p['smac_map']}"
            rows.append((label, {"win_rate": f"{p['win_rate']:.2f}"}))
            continue
        t, c = p["time_cost"], p["collisions"]
        cells = {"cubes": "all", "time_cost": f"{t[0]:.2f} ± {t[1]:.2f}"}
        cells["collisions"] = f"{c[0]:.2f} ± {c[1]:.2f}"
        rows.append((f"paper: {paper.METHOD_NAMES[method]}", cells))
    return rows
