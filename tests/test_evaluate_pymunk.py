"""``python -m experiments.evaluate RUN_DIR --sim pymunk``: a run's policy in the physics env.

The run directory comes from the fake trainer (no training); the backend used for evaluation is
the fake one with a real grid env and the scripted heuristic as every member's "greedy policy",
so the test checks the plumbing (grid-world figures, then the pymunk episodes beside them)
without a trained network.
"""

from __future__ import annotations

import contextlib
import io
import json
import types

import fake_trainer
import numpy as np
import pytest

from experiments import evaluate
from experiments import train as cli
from gridworld import policies as P
from gridworld.physics import policy_eval as pe


def _backend() -> types.ModuleType:
    import gridworld

    backend = types.ModuleType("pymunk_eval_backend")
    backend.__dict__.update({k: v for k, v in vars(fake_trainer).items() if not k[:2] == "__"})

    def make_env(scenario, overrides):
        env = gridworld.make(scenario, **overrides)
        return env, env.default_params

    def greedy_policy(program, member):
        return P.scripted_policy

    backend.make_env, backend.greedy_policy = make_env, greedy_policy
    return backend


@pytest.fixture(scope="module")
def rescue_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("pymunk") / "run"
    args = ["--scenario", "4R-SmallEmpty", "--out", str(root), "--seeds", "1"]
    args += ["--steps", "8", "--chunk", "4", "--eval-episodes", "2", "--no-progress"]
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(args, backend=fake_trainer) == 0
    return root


def test_layout_of_grid_env_names():
    assert pe.layout_of(types.SimpleNamespace(name="4L-LargeDoors")) == "LargeDoors"
    assert pe.layout_of(types.SimpleNamespace(name="SmallEmpty:lifting")) == "SmallEmpty"
    with pytest.raises(ValueError, match="layout"):
        pe.layout_of(types.SimpleNamespace(name="fake"))


def test_fake_backend_has_no_grid_env(rescue_run, capsys):
    rc = evaluate.main([str(rescue_run), "--sim", "pymunk", "--episodes", "1"], fake_trainer)
    assert rc == 2 and "needs a grid-world run" in capsys.readouterr().err


def test_evaluate_in_pymunk_beside_the_grid(rescue_run, capsys):
    argv = [str(rescue_run), "--sim", "pymunk", "--episodes", "2", "--max-decisions", "300"]
    assert evaluate.main([*argv, "--overwrite"], backend=_backend()) == 0
    out = capsys.readouterr().out
    latest = sorted((rescue_run / "eval").iterdir())[-1]
    res = json.loads((latest / "results.json").read_text())
    assert res["sim"] == "pymunk" and res["members"][0]["episodes"] == 2  # grid figures
    phys = res["pymunk"]
    assert phys["members"][0]["episodes"] == 2 and phys["pooled"][0]["seed"] == "pooled"
    assert set(phys["metrics"]) >= {"time_cost", "robot_collisions", "cubes_delivered"}
    # the scripted heuristic rescues every cube in physics too, well within 300 decisions
    assert phys["episode_ends"] == {"terminated": 2, "truncated": 0, "capped": 0}
    assert phys["pooled"][0]["cubes_delivered_mean"] == 10
    assert phys["pooled"][0]["time_cost_mean"] > 0
    table = (latest / "table.md").read_text()
    assert "grid world" in table and "pymunk physics" in table and "pymunk episode ends" in out


def test_policy_eval_is_reproducible():
    import gridworld

    genv = gridworld.make("4R-SmallEmpty")
    view = pe.make_view(genv)
    a = pe.evaluate_policy(view, P.scripted_policy, n_episodes=1, seed=3, max_decisions=40)
    b = pe.evaluate_policy(view, P.scripted_policy, n_episodes=1, seed=3, max_decisions=40)
    for f in pe.FIELDS:
        np.testing.assert_array_equal(a[f], b[f])
    assert a["decisions"][0] <= 40 + 3  # all deciding robots act in the step that hits the cap
