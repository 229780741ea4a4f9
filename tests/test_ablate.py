"""``python -m experiments.ablate``: its statistics, its variants, its bad options, a tiny run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import ablate


def test_iqm_is_the_mean_of_the_middle_half():
    assert ablate.iqm(np.array([1.0, 2, 3, 4, 10])) == pytest.approx(3.0)  # drops 1 and 10
    assert ablate.iqm(np.array([0.0, 1, 2, 3, 4, 5, 6, 100])) == pytest.approx(3.5)


def test_probability_of_improvement_counts_pairs_and_half_ties():
    x, y = np.array([1.0, 2, 3]), np.array([2.0, 2])
    # pairs (x > y): 3 > 2 twice; ties: 2 = 2 twice -> (2 + 0.5 * 2) / 6
    assert ablate.probability_of_improvement(x, y, higher=True) == pytest.approx(0.5)
    # lower is better: 1 < 2 twice -> (2 + 1) / 6
    assert ablate.probability_of_improvement(x, y, higher=False) == pytest.approx(0.5)
    assert ablate.probability_of_improvement(y + 5, y, higher=True) == 1.0


def test_summary_intervals_bracket_their_statistic_and_collapse_on_equal_values():
    x, full = [1.0, 2, 3, 4, 10], [1.0, 1, 2, 2, 3]
    s = ablate.summarise(x, full, higher=True)
    for stat in ("mean", "iqm", "p_improvement"):
        lo, hi = s[f"{stat}_ci95"]
        assert lo <= s[stat] <= hi and lo < hi, stat
    same = ablate.summarise([2.0] * 3, [2.0] * 3, higher=False)
    assert same["iqm_ci95"] == [2.0, 2.0] and same["p_improvement"] == 0.5


@pytest.mark.parametrize(
    "task, name",
    [("4R-SmallEmpty", n) for n in ablate.GRID_VARIANTS]
    + [("smax:3m", n) for n in ablate.SMAX_VARIANTS],
)
def test_every_variant_is_a_valid_training_configuration(task, name):
    """Each variant's overrides pass the training CLI's parser and validation on its task,
    and change the full method's configuration (the full method itself excepted)."""
    from experiments import settings, train

    backend = train.load_backend(task)
    overrides = dict(s.split("=", 1) for s in ablate.variants_for(task)[name])
    owned = {"total_decisions": 100_000}
    learner, trained, _ = settings.apply_overrides(ablate.BASE_PRESET, overrides, backend, owned)
    backend.validate(learner, trained, {})
    full, _, _ = settings.apply_overrides(ablate.BASE_PRESET, {}, backend, owned)
    assert (learner == full) == (name == ablate.FULL)


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--task", "4X-Nowhere"], "4X-Nowhere"),
        (["--variants", "qrainbow,no_wings"], "no_wings"),
        (["--task", "smax:3m", "--variants", "plus_noisy"], "plus_noisy"),
        (["--task", "smax:9m"], "smax:9m"),
        (["--variants", "no_per,no_per"], "twice"),
        (["--seeds", "1"], "--seeds=1"),
        (["--steps", "0"], "--steps=0"),
    ],
)
def test_bad_options_exit_2_and_write_nothing(tmp_path: Path, capsys, args, named):
    out = tmp_path / "res" / "abl"
    rc = ablate.main([*args, "--runs", str(tmp_path / "runs"), "--out", str(out)])
    assert rc == ablate.EXIT_BAD_OPTIONS
    assert named in capsys.readouterr().err
    assert not (tmp_path / "runs").exists() and not out.parent.exists()


@pytest.mark.slow  # two real programs (the full method and one without PER)
def test_tiny_ablation_writes_results_and_refuses_a_mixed_run_directory(tmp_path: Path):
    runs, out = tmp_path / "runs", tmp_path / "abl"
    argv = ["--task", "4L-SmallEmpty", "--variants", "no_per", "--seeds", "2", "--steps", "60"]
    argv += ["--chunk", "4", "--eval-episodes", "2", "--runs", str(runs), "--out", str(out)]
    assert ablate.main(argv) == 0
    res = json.loads(out.with_suffix(".json").read_text())
    assert list(res["variants"]) == ["qrainbow", "no_per"]
    assert res["variants"]["no_per"]["sets"] == ["replay.per=false"]
    full = res["variants"]["qrainbow"]["summary"]["cubes"]
    assert full["p_improvement"] == 0.5  # against itself
    assert out.with_suffix(".png").stat().st_size > 0
    # a run directory of another variant under this name is refused
    (runs / "no_per").rename(runs / "no_dueling")
    bad = [*argv[:3], "no_dueling", *argv[4:]]
    assert ablate.main(bad) == ablate.EXIT_BAD_OPTIONS
