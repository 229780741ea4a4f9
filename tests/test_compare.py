"""``python -m experiments.compare``: its statistics, its bad options, and one tiny real run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import compare, tasks

pytestmark = pytest.mark.compile_heavy


def test_bootstrap_ci_brackets_the_mean_and_collapses_on_equal_values():
    assert compare.bootstrap_ci([3.0, 3.0, 3.0]) == (3.0, 3.0)
    assert compare.bootstrap_ci([7.0]) == (7.0, 7.0)
    lo, hi = compare.bootstrap_ci([0.0, 10.0, 10.0, 10.0])
    # resampled means lie on the grid {0, 2.5, 5, 7.5, 10}; P(mean = 10) = (3/4)^4 ≈ 0.32 > 2.5%
    assert lo in (0.0, 2.5, 5.0) and hi == 10.0
    assert lo < np.mean([0.0, 10.0, 10.0, 10.0]) < hi


def test_curve_band_skips_seeds_without_a_value():
    curves = np.array([[1.0, 2.0, np.nan], [3.0, np.nan, np.nan]])
    mean, lo, hi = compare.curve_band(curves)
    assert mean[0] == 2.0 and lo[0] >= 1.0 and hi[0] <= 3.0
    assert (mean[1], lo[1], hi[1]) == (2.0, 2.0, 2.0)
    assert np.isnan(mean[2])


def test_learning_curves_smooth_and_interpolate_a_seeds_chunks(tmp_path: Path):
    root = tmp_path / "run"
    (root / "metrics").mkdir(parents=True)
    (root / "config.json").write_text(json.dumps({"seed_values": [4]}))
    rows = [
        {"decisions": 100, "cubes": 0.0, "collisions": 10.0},
        {"decisions": 200, "cubes": None, "collisions": None},  # no episode ended
        {"decisions": 300, "cubes": 2.0, "collisions": 6.0},
        {"decisions": 400, "cubes": 4.0, "collisions": 2.0},
    ]
    (root / "metrics" / "seed4.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    grid = np.array([0.0, 300.0, 350.0, 400.0])
    out = compare.learning_curves(root, grid, tasks.GRID, smooth=2)
    # running means over 2 rows: cubes (0+2)/2 = 1 at 300, (2+4)/2 = 3 at 400
    np.testing.assert_allclose(out["cubes"][0], [np.nan, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(out["collisions"][0], [np.nan, 8.0, 6.0, 4.0])


def test_smax_curves_are_the_periodic_tests_of_setting_0_taken_as_they_are(tmp_path: Path):
    root = tmp_path / "run"
    (root / "metrics").mkdir(parents=True)
    (root / "config.json").write_text(json.dumps({"seed_values": [0, 1]}))
    rows = [
        {"k": 0, "seed": 0, "final": False, "decisions": 100, "win_rate_mean": 0.0},
        {"k": 0, "seed": 1, "final": False, "decisions": 120, "win_rate_mean": 0.5},
        {"k": 1, "seed": 0, "final": False, "decisions": 100, "win_rate_mean": 0.9},
        {"k": 0, "seed": 0, "final": False, "decisions": 300, "win_rate_mean": 1.0},
        {"k": 0, "seed": 0, "final": True, "decisions": 300, "win_rate_mean": 0.2},
    ]
    (root / "metrics" / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    grid = np.array([0.0, 100.0, 200.0, 300.0])
    out = compare.learning_curves(root, grid, tasks.SMAX)
    np.testing.assert_allclose(out["win_rate"][0], [np.nan, 0.0, 0.5, 1.0])
    np.testing.assert_allclose(out["win_rate"][1], [np.nan] * 4)  # one point at 120: no span
    assert np.isnan(out["return"]).all()  # no return in these rows


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--algos", "qrainbow,qmax"], ["qmax", "iql_sim"]),
        (["--algos", "qrainbow,qrainbow"], ["twice"]),
        (["--scenario", "4L-Nowhere"], ["4L-Nowhere", "SmallEmpty"]),
        (["--seeds", "0"], ["--seeds=0", ">= 1"]),
        (["--set", "qmix:lr=1e-3"], ["'qmix'", "qrainbow"]),
    ],
)
def test_bad_options_exit_2_and_write_nothing(tmp_path: Path, capsys, args, named):
    out = tmp_path / "res" / "ref"
    rc = compare.main([*args, "--runs", str(tmp_path / "runs"), "--out", str(out)])
    assert rc == compare.EXIT_BAD_OPTIONS
    err = capsys.readouterr().err
    for text in named:
        assert text in err
    assert not any(tmp_path.iterdir())


GRID_BEFORE = {
    0: [(59, 0.45326828956604004), (129, 0.46610501408576965)],
    1: [(64, 0.3331756293773651)],
}


@pytest.mark.slow  # 261 s of a cold default run (two real programs and the baselines')
def test_tiny_comparison_writes_the_results_and_resumes_without_retraining(tmp_path: Path, capsys):
    """Two presets × two seeds for 60 decisions, built one algorithm per command (as across
    sessions), then both at once: the second reads the finished run directories instead of
    training them anew and gives the same file."""
    runs, out = tmp_path / "runs", tmp_path / "res" / "ref"
    argv = ["--algos", "qrainbow,iql_sim", "--seeds", "2", "--steps", "60", "--chunk", "4"]
    argv += ["--eval-episodes", "2", "--runs", str(runs), "--out", str(out)]
    assert compare.main(["--algos", "qrainbow", *argv[2:]]) == 0
    # the qrainbow run is the one the code gave before its presets held their whole
    # configuration and SMAX joined the CLI (the same command at 773bf4c): rows and final means
    for seed, pinned in GRID_BEFORE.items():
        log = runs / "qrainbow" / "metrics" / f"seed{seed}.jsonl"
        rows = [json.loads(x) for x in log.read_text().splitlines()]
        assert [r["decisions"] for r in rows] == [d for d, _ in pinned]
        assert [r["loss"] for r in rows] == pytest.approx([x for _, x in pinned], rel=1e-5)
    final = json.loads((runs / "qrainbow" / "final_eval.json").read_text())["members"]
    assert [m["cubes_delivered_mean"] for m in final] == [0.5, 1.5]
    assert [m["return_mean"] for m in final] == pytest.approx([-348.1119, -332.0893], rel=1e-5)
    alone = json.loads(out.with_suffix(".json").read_text())
    assert list(alone["algos"]) == ["qrainbow"]
    capsys.readouterr()
    assert compare.main(["--algos", "iql_sim", *argv[2:]]) == 0
    assert "qrainbow: kept from" in capsys.readouterr().err
    result = json.loads(out.with_suffix(".json").read_text())
    assert result["algos"]["qrainbow"] == alone["algos"]["qrainbow"]
    assert (result["scenario"], result["decisions"]) == ("4L-SmallEmpty", 60)
    assert set(result["algos"]) == {"qrainbow", "iql_sim"}
    for r in result["algos"].values():
        assert r["seeds"] == [0, 1]
        for m in ("cubes", "time_cost", "collisions", "return"):
            assert len(r[m]) == 2
            s = r["summary"][m]
            assert s["ci95"][0] <= s["mean"] <= s["ci95"][1]
            assert s["mean"] == pytest.approx(np.mean(r[m]))
    assert result["algos"]["qrainbow"]["config"]["learner"]["gamma"] == pytest.approx(0.967)
    sim = result["algos"]["iql_sim"]["config"]["learner"]
    assert (sim["gamma"], sim["optimiser"], sim["lr"], sim["grad_clip"]) == (0.85, "sgd", 0.01, 100)
    assert set(result["baselines"]) == {"random", "scripted"}
    assert result["paper"]["qrainbow"]["collisions"] == [12.10, 2.02]
    md = out.with_suffix(".md").read_text()
    assert "| qrainbow | 2 |" in md and "paper: Qrainbow" in md
    assert out.with_suffix(".png").stat().st_size > 0
    mtimes = {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert compare.main(argv) == 0
    assert "has finished; reading it" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.is_file()} == mtimes
    assert json.loads(out.with_suffix(".json").read_text()) == result
    curves = result["algos"]["iql_sim"]["curves"]
    assert len(curves["decisions"]) == len(curves["cubes"][0]) and len(curves["cubes"]) == 2
    # a stored result whose configuration the present code would not run is dropped, not kept
    stale = json.loads(out.with_suffix(".json").read_text())
    stale["algos"]["qrainbow"]["config"]["learner"]["gamma"] = 0.5
    out.with_suffix(".json").write_text(json.dumps(stale))
    capsys.readouterr()
    assert compare.main(["--algos", "iql_sim", *argv[2:]]) == 0
    assert "qrainbow: dropped" in (err := capsys.readouterr().err) and "learner.gamma" in err
    assert list(json.loads(out.with_suffix(".json").read_text())["algos"]) == ["iql_sim"]
    # another budget in the same run directories is refused, not mixed in
    assert compare.main([*argv[:5], "61", *argv[6:]]) == compare.EXIT_BAD_OPTIONS
