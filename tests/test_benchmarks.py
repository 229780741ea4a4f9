"""The training benchmark's table and options (no training: rows are written by hand)."""

from __future__ import annotations

import argparse

import pytest

from benchmarks import train_bench


def _row(n_seeds: int, upi: float | None, decisions_per_s: float, trips: float) -> dict:
    return {
        "n_seeds": n_seeds,
        "updates_per_iteration": upi,
        "n_envs": 8,
        "replay_capacity": 10000,
        "decisions_per_s": decisions_per_s,
        "updates_per_s": decisions_per_s / 4,
        "loop_trips_per_update": trips,
        "compile_plus_first_chunk_s": 40.0,
        "peak_rss_mb": 2000.0,
        "steal_share": 0.05,
    }


def test_vs_separate_runs_is_against_the_one_seed_row_of_the_same_schedule():
    rows = [
        _row(1, None, 100.0, 1.0),
        _row(8, None, 120.0, 1.25),
        _row(1, 2.75, 200.0, 1.0),  # a faster one-seed row must not be the default's baseline
        _row(8, 2.75, 300.0, 1.0),
    ]
    lines = train_bench.table({"runs": rows}).splitlines()
    body = [line for line in lines if line.startswith("| per decisions") or "per iteration" in line]
    assert len(body) == 4
    assert "| ×1.20 |" in body[1] and "| 1.25 |" in body[1]
    assert "| ×1.50 |" in body[3] and body[3].startswith("| 2.75 per iteration | 8 |")
    assert all(line.endswith("| 5% |") for line in body)


def test_update_schedule_option_parses_and_rejects_clearly(capsys):
    assert train_bench._schedule("none") is None
    assert train_bench._schedule(" None ") is None
    assert train_bench._schedule("2.75") == 2.75
    for bad in ("0", "-1", "fast"):
        with pytest.raises(argparse.ArgumentTypeError, match=f"'{bad}'.*'none' or a number > 0"):
            train_bench._schedule(bad)
    with pytest.raises(SystemExit) as stop:
        train_bench.main(["--updates-per-iteration", "fast"])
    assert stop.value.code == 2
    assert "'fast': give 'none' or a number > 0" in capsys.readouterr().err


def _final_row(cubes: float, time_cost: float) -> dict:
    row = {"episodes": 20}
    for key, v in (("cubes_delivered", cubes), ("time_cost", time_cost)):
        row |= {f"{key}_mean": v, f"{key}_std": 1.0}
    return (
        row
        | {"robot_collisions_mean": 5.0, "robot_collisions_std": 1.0}
        | {
            "return_mean": -3.0,
            "return_std": 1.0,
        }
    )


@pytest.mark.parametrize(
    ("trained", "beats"), [((3.0, 100.0), True), ((3.0, 200.0), False), ((2.0, 100.0), False)]
)
def test_make_train_record_needs_more_cubes_and_less_time_than_random(tmp_path, trained, beats):
    import json
    import time

    from benchmarks import make_train_record

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(
        json.dumps({"scenario": "4L-SmallEmpty", "algo": "qrainbow", "steps": 24000})
    )
    final = {
        "pooled": [_final_row(*trained)],
        "baselines": {"random": _final_row(2.5, 160.0), "scripted": _final_row(10.0, 35.0)},
    }
    (run / "final_eval.json").write_text(json.dumps(final))
    out = tmp_path / "make_train.json"
    assert (
        make_train_record.main([str(run), "--started", str(time.time() - 5), "--out", str(out)])
        == 0
    )
    rec = json.loads(out.read_text())
    assert rec["beats_random"] is beats
    assert (
        rec["trained"]["cubes"]["mean"] == trained[0]
        and rec["random"]["time_cost"]["mean"] == 160.0
    )
    assert 5.0 <= rec["wall_s"] < 60.0
    (run / "final_eval.json").write_text(json.dumps({"pooled": final["pooled"]}))
    assert make_train_record.main([str(run), "--started", "0", "--out", str(out)]) == 2
    assert json.loads(out.read_text()) == rec  # a failed record keeps the last one
