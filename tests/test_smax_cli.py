"""SMAX through the one training CLI (``experiments.train --scenario smax:<map>``).

The same program, loop, run directory, checkpoints, resume and evaluation tables as the grid
world; the episode learner and its counters come from ``experiments.smax_backend``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments import smax_backend
from experiments import train as cli

pytestmark = pytest.mark.compile_heavy

# 2 seeds, 2 episodes per iteration, batch 2 from a 16-episode buffer, one unroll length
TINY = ["--scenario", "smax:3m", "--seeds", "2", "--steps", "300", "--chunk", "2",
        "--eval-every", "2", "--eval-episodes", "4", "--checkpoint-every", "1", "--no-progress",
        "--set", "train.n_envs=2", "--set", "learner.replay.batch_size=2",
        "--set", "train.capacity=16", "--set", "train.row_buckets=1"]  # fmt: skip


# seed 0 of TINY, iteration by iteration: env steps after it and its loss, computed with
# sequence.train_iteration driven by its own loop before SMAX trained through this CLI
# (init_runner(key(0)), capacity 16, ε over 150 steps, β over 3 updates): rows pin the CLI to it
BEFORE = [
    (30, 0.131322175), (61, 0.087644227), (93, 0.051860288), (121, 0.021114014),
    (151, 0.011193586), (181, 0.012474344), (212, 0.018287156), (239, 0.016073525),
    (269, 0.022680502), (298, 0.032279279), (328, 0.022969233), (353, 0.030461863),
]  # fmt: skip


class _Interrupted(KeyboardInterrupt):
    """Raised from the chunk hook: the run stops there, as at Ctrl-C."""


def _logs(root: Path) -> dict:
    out = {}
    for p in sorted((root / "metrics").glob("*.jsonl")):
        rows = [json.loads(x) for x in p.read_text().splitlines()]
        out[p.name] = [
            {k: v for k, v in r.items() if k not in ("wall_s", "steps_per_s")} for r in rows
        ]
    final = json.loads((root / "final_eval.json").read_text())
    out["final"] = [final["members"], final["pooled"]]
    return out


def test_smax_trains_through_the_cli_and_a_resumed_run_is_the_uninterrupted_one(tmp_path, capsys):
    full, part = tmp_path / "full", tmp_path / "part"
    assert cli.main([*TINY, "--out", str(full)]) == 0
    config = json.loads((full / "config.json").read_text())
    assert config["learner"]["network"]["agent"] == "gru"
    assert config["learner"]["multistep"] == "td_lambda"  # the SMAC preset
    assert config["train"]["epsilon_anneal_steps"] == 150  # half the budget
    final = json.loads((full / "final_eval.json").read_text())
    assert final["metrics"] == ["return", "win_rate"]
    assert all(r["episodes"] == 4 and 0 <= r["win_rate_mean"] <= 1 for r in final["members"])
    assert min(final["decisions"][0]) >= 300
    rows = [json.loads(x) for x in (full / "metrics" / "seed0.jsonl").read_text().splitlines()]
    assert rows[-1]["decisions"] >= 300 and rows[-1]["updates"] > 0
    # chunks of 2 iterations: the env steps after each pair and the mean of its losses
    assert [r["decisions"] for r in rows] == [d for d, _ in BEFORE[1::2]]
    pairs = [(a + b) / 2 for (_, a), (_, b) in zip(BEFORE[::2], BEFORE[1::2], strict=True)]
    assert [r["loss"] for r in rows] == pytest.approx(pairs, rel=1e-4)
    assert {"return", "win_rate", "loss", "epsilon"} <= set(rows[-1])
    curves = {p.name for p in (full / "curves").iterdir()}
    assert {"return.png", "win_rate.png", "eval_win_rate.png"} <= curves
    assert "win rate" in (full / "final_eval.md").read_text()

    def stop_after_first_checkpoint(chunk: int, stage: str) -> None:
        if (chunk, stage) == (1, "saved"):
            raise _Interrupted

    rc = cli.main([*TINY, "--out", str(part)], on_chunk=stop_after_first_checkpoint)
    assert rc == cli.EXIT_INTERRUPTED
    assert cli.main(["--resume", str(part), "--no-progress"]) == 0
    assert "resuming from" in capsys.readouterr().err
    assert _logs(part) == _logs(full)
    # the learning rate is a traced argument: lr = 1e30 reuses the program and diverges
    bad = tmp_path / "nan"
    assert cli.main([*TINY, "--set", "lr=1e30", "--out", str(bad)]) == cli.EXIT_NONFINITE
    assert "non-finite loss" in capsys.readouterr().err
    assert json.loads((bad / "status.json").read_text())["reason"] == "nonfinite"


@pytest.mark.parametrize(
    "extra, named",
    [
        (["--scenario", "smax:4m"], ["smax:4m", "smax:3m", "smax:3s5z"]),
        (["--algo", "iql_sim"], ["iql_sim", "qrainbow", "vdn"]),
        (["--set", "env.n_cubes=2"], ["env.n_cubes", "env keys: none"]),
        (["--set", "learner.tau=0.5"], ["tau=0.5", "copies the target"]),
        (["--set", "learner.distributional=qr"], ["distributional='qr'", "off"]),
        (["--set", "learner.replay.batch_size=64"], ["batch_size=64", "capacity 16"]),
        (["--set", "train.epsilon_end=1.5"], ["epsilon_end=1.5", "[0, 1]"]),
    ],
)
def test_bad_smax_options_exit_2_naming_the_value_and_write_nothing(tmp_path, capsys, extra, named):
    out = tmp_path / "run"
    assert cli.main([*TINY, *extra, "--out", str(out)]) == cli.EXIT_BAD_OPTIONS
    err = capsys.readouterr().err
    for text in named:
        assert text in err, (text, err)
    assert not out.exists()


def test_the_smax_backend_is_chosen_by_the_scenario_name_and_keeps_its_own_defaults():
    assert cli.load_backend("smax:3m") is smax_backend
    assert cli.load_backend("4L-SmallEmpty") is not smax_backend
    train = smax_backend.make_train(smax_backend.base_learner("qmix"), {"total_decisions": 10**6})
    assert train.epsilon_anneal_steps == 100_000 and train.replay_capacity == 5000
    small = smax_backend.make_train(smax_backend.base_learner("vdn"), {"total_decisions": 2000})
    assert small.replay_capacity == 2000 // 20 + 8 and small.epsilon_anneal_steps == 1000


def test_smac_curves_draws_the_maps_from_their_comparisons_and_resumes_without_training(tmp_path):
    """The quick profile (the same program as TINY): one map's comparison, then the figure and
    Table II from its file; a second call reads the finished run directories."""
    from experiments import smac_curves

    argv = ["--quick", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "res")]
    assert smac_curves.main(argv) == 0
    res = tmp_path / "res"
    one = json.loads((res / "smax_3m.json").read_text())
    assert (one["task"], one["decisions"], one["episodes"]) == ("smax", 300, 4)
    rec = one["algos"]["qrainbow"]
    assert rec["seeds"] == [0, 1] and all(0 <= w <= 1 for w in rec["win_rate"])
    curves = rec["curves"]["win_rate"]
    assert len(curves) == 2 and any(v is not None for v in curves[0])  # periodic tests
    table = (res / "smax_winrates.md").read_text()
    assert "3m (2s_vs_1sc)" in table and "| paper: Qrainbow | 1.00 |" in table
    assert (res / "smax_winrates.png").stat().st_size > 0
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "runs").rglob("*") if p.is_file()}
    assert smac_curves.main(argv) == 0
    assert {
        p: p.stat().st_mtime_ns for p in (tmp_path / "runs").rglob("*") if p.is_file()
    } == mtimes
    both = json.loads((res / "smax_winrates.json").read_text())
    assert both["maps"]["3m"] == one
    seed1 = both["runs"]["3m"]["qrainbow"]["seeds"][1]
    assert seed1["seed"] == 1 and seed1["final_test_win_rate"] == rec["win_rate"][1]
    assert seed1["curve"]["test_win_rate"] == rec["curves"]["win_rate"][1]
    assert len(seed1["curve"]["env_steps"]) == len(seed1["curve"]["test_win_rate"])


@pytest.mark.parametrize(
    "extra, named",
    [
        (["--maps", "4m"], "smax:4m"),
        (["--algos", "iql_sim"], "iql_sim"),
        (["--steps", "0"], "--steps"),
    ],
)
def test_smac_curves_refuses_bad_values_before_writing(tmp_path, capsys, extra, named):
    from experiments import smac_curves

    argv = ["--quick", *extra, "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "res")]
    assert smac_curves.main(argv) == smac_curves.EXIT_BAD_OPTIONS
    assert named in capsys.readouterr().err
    assert not (tmp_path / "runs").exists() and not (tmp_path / "res").exists()


def test_a_stored_smax_record_is_checked_against_the_smax_configuration():
    """compare keeps a stored SMAX algorithm by comparing it with what the SMAX backend would
    run (it used to resolve the scenario with the grid world's backend and stop)."""
    from experiments import compare
    from experiments import settings as st

    argv = ["--scenario", "smax:3m", "--algos", "qmix", "--steps", "3000", "--seeds", "2"]
    args = st.parse_cli(compare.build_parser(), argv)
    compare._validate(args)  # fills the task's defaults, as compare.main does
    record = {"config": compare.expected_config(args, "qmix", [])}
    assert record["config"]["train"]["row_buckets"] == 4
    assert compare.record_differences(args, "qmix", record)[0] == []
