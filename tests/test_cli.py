"""The experiment CLI: --help, bad values (exit 2, nothing touched), overwrite rules, outputs.

Runs ``experiments.train.main`` in-process against ``tests/fake_trainer.py`` (a tiny
trainer with the real backend API), so these tests check the host side only.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import fake_trainer
import pytest

from experiments import train as cli

TINY = ["--steps", "60", "--chunk", "4", "--eval-episodes", "3", "--no-progress"]


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def existing_run(tmp_path: Path) -> Path:
    root = tmp_path / "run"
    (root / "metrics").mkdir(parents=True)
    (root / "config.json").write_text('{"precious": true}\n')
    (root / "metrics" / "seed0.jsonl").write_text('{"chunk": 1}\n')
    return root


def test_help_lists_every_option(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    flags = [a for action in cli.build_parser()._actions for a in action.option_strings]
    for flag in flags:
        assert flag in out
    wanted = "--scenario --algo --seeds --steps --set --sweep --config --out --resume --overwrite"
    for flag in (wanted + " --eval-episodes --eval-every --chunk --checkpoint-every").split():
        assert flag in out
    flat = " ".join(out.split())
    assert "(default: 4L-SmallEmpty)" in flat and "(default: 200000)" in flat
    assert "2L2T-LargeDoors" in flat and "qrainbow" in flat


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--scenario", "4L-Nowhere"], ["4L-Nowhere", "4L-SmallEmpty", "2L2T-LargeDoors"]),
        (["--algo", "qmax"], ["qmax", "qrainbow", "vdn", "iql"]),
        (["--steps", "-5"], ["--steps=-5", ">= 1"]),
        (["--steps", "lots"], ["lots"]),
        (["--seeds", "0"], ["--seeds=0"]),
        (["--set", "learner.nope=1"], ["learner.nope", "lr"]),
        (["--set", "bogus=1"], ["bogus", "n_envs"]),
        (["--set", "learner.lr=fast"], ["learner.lr='fast'", "float"]),
        (["--set", "learner.lr=-1"], ["lr=-1.0"]),
        (["--set", "train.n_envs=2.5"], ["train.n_envs='2.5'", "int"]),
        (["--set", "novalue"], ["novalue", "key=value"]),
        (["--sweep", "double_q=true,false"], ["double_q", "vmappable", "lr"]),
        (["--sweep", "lr=0.1,oops"], ["oops"]),
        (["--config", "/nonexistent/cfg.toml"], ["/nonexistent/cfg.toml"]),
    ],
)
def test_bad_values_exit_2_and_touch_nothing(existing_run, capsys, args, named):
    before = tree_digest(existing_run)
    rc = cli.main([*TINY, "--out", str(existing_run), "--overwrite", *args], backend=fake_trainer)
    err = capsys.readouterr().err
    assert rc == 2
    for text in named:
        assert text in err, (text, err)
    assert tree_digest(existing_run) == before


def test_refuses_to_overwrite_without_flag(existing_run, capsys):
    before = tree_digest(existing_run)
    assert cli.main(["--out", str(existing_run), *TINY], backend=fake_trainer) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and "--resume" in err
    assert tree_digest(existing_run) == before


def test_refuses_to_overwrite_a_non_run_directory(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    rc = cli.main(["--out", str(tmp_path), "--overwrite", *TINY], backend=fake_trainer)
    assert rc == 2 and "does not look like a run directory" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_resume_refuses_config_changes(existing_run, capsys):
    before = tree_digest(existing_run)
    rc = cli.main(["--resume", str(existing_run), "--algo", "vdn"], backend=fake_trainer)
    assert rc == 2 and "--algo" in capsys.readouterr().err
    assert tree_digest(existing_run) == before
    rc = cli.main(["--resume", str(existing_run / "metrics")], backend=fake_trainer)
    assert rc == 2 and "not a run directory" in capsys.readouterr().err


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("fake") / "run"
    args = ["--out", str(root), "--seeds", "2", "--eval-every", "2", *TINY]
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli.main([*args, "--set", "train.n_envs=3"], backend=fake_trainer) == 0
    return root, buf.getvalue()


def test_run_writes_the_run_directory(fake_run):
    root, out = fake_run
    assert f"results in {root}" in out and "pooled" in out
    cfg = json.loads((root / "config.json").read_text())
    assert cfg["seed_values"] == [0, 1] and cfg["train"]["n_envs"] == 3
    assert cfg["versions"]["jax"] and cfg["learner"]["mixer"]["kind"] == "qatten"
    rows = [json.loads(x) for x in (root / "metrics" / "seed1.jsonl").read_text().splitlines()]
    assert [r["chunk"] for r in rows] == list(range(1, len(rows) + 1))
    assert rows[-1]["decisions"] >= 60 and rows[-2]["decisions"] < 60
    for col in ("decisions", "episodes", "time_cost", "cubes", "collisions", "return", "loss",
                "steps_per_s"):  # fmt: skip
        assert col in rows[0]
    evals = [json.loads(x) for x in (root / "metrics" / "eval.jsonl").read_text().splitlines()]
    assert {e["seed"] for e in evals} == {0, 1} and "time_cost_std" in evals[0]
    final = json.loads((root / "final_eval.json").read_text())
    assert [p["seed"] for p in final["pooled"]] == ["pooled"] and len(final["members"]) == 2
    md = (root / "final_eval.md").read_text()
    assert "time cost (s)" in md and "robot collisions" in md and "cubes delivered" in md
    assert sorted(final["baselines"]) == ["random", "scripted"]
    assert "| random | 20 | 100.0 ± 1.0 | 40.0 ± 2.0 | 1.0 ± 0.5 |" in md
    learned = final["pooled"][0]["cubes_delivered_mean"]  # the fake always delivers 3
    assert f"cubes delivered {learned:.1f} vs 1.0 (+2.0, ×3.00)" in md
    assert f"cubes delivered {learned:.1f} vs 6.0 (-3.0, ×0.50)" in md
    assert list((root / "tb" / "seed0").glob("events.out.tfevents.*"))
    assert (root / "curves" / "return.png").stat().st_size > 1000
    steps = sorted(p.name for p in (root / "checkpoints").iterdir())
    assert steps[-1].startswith("chunk_") and (root / "checkpoints" / steps[-1] / "MANIFEST.json")
    assert json.loads((root / "status.json").read_text())["state"] == "finished"


def _rows(path: Path) -> list[dict]:
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in ("wall_s", "steps_per_s")} for r in rows]


def test_each_seed_stops_at_its_own_budget(tmp_path):
    """Seeds in one program write what each writes alone: no rows, evaluations or decisions
    past the chunk in which it reaches --steps, however long the slower seed goes on."""
    base = ["--chunk", "1", "--eval-every", "2", "--eval-episodes", "3", "--no-progress"]
    base += ["--steps", "60", "--baseline-episodes", "0"]  # seeds 0-2 need 10, 11, 11 chunks
    both = tmp_path / "both"
    assert cli.main([*base, "--seeds", "3", "--out", str(both)], backend=fake_trainer) == 0
    final = json.loads((both / "final_eval.json").read_text())
    evals = _rows(both / "metrics" / "eval.jsonl")
    for seed in range(3):
        alone = tmp_path / f"seed{seed}"
        argv = [*base, "--seeds", "1", "--seed", str(seed), "--out", str(alone)]
        assert cli.main(argv, backend=fake_trainer) == 0
        mine, its = (_rows(d / "metrics" / f"seed{seed}.jsonl") for d in (both, alone))
        assert [r["decisions"] for r in mine] == [r["decisions"] for r in its]
        assert mine[-1]["decisions"] >= 60 > mine[-2]["decisions"]
        for a, b in zip(mine, its, strict=True):
            assert a.keys() == b.keys()
            for key, v in a.items():
                assert v == (b[key] if v is None else pytest.approx(b[key], rel=1e-5)), key
        solo_evals = _rows(alone / "metrics" / "eval.jsonl")
        assert [e["chunk"] for e in evals if e["seed"] == seed] == [e["chunk"] for e in solo_evals]
        solo = json.loads((alone / "final_eval.json").read_text())
        assert final["decisions"][0][seed] == solo["decisions"][0][0]
        assert final["members"][seed] == pytest.approx(solo["members"][0], rel=1e-5)
    chunks = {len(_rows(both / "metrics" / f"seed{s}.jsonl")) for s in range(3)}
    assert len(chunks) > 1, "the seeds should have needed different numbers of chunks"


def test_progress_lines_without_a_terminal(tmp_path, capsys, monkeypatch):
    """Without a tty (a log file) the run still reports decisions and training episodes."""
    from experiments import loop

    monkeypatch.setattr(loop, "PLAIN_PROGRESS_EVERY_S", 0.0)  # a line per chunk
    args = ["--out", str(tmp_path / "run"), "--steps", "60", "--chunk", "4", "--eval-every", "0"]
    assert cli.main([*args, "--eval-episodes", "3"], backend=fake_trainer) == 0
    lines = [x for x in capsys.readouterr().err.splitlines() if "decisions per run" in x]
    assert len(lines) >= 2 and "training episodes: cubes 3.00" in lines[-1]
    assert "/60 decisions per run" in lines[0] and "dec/s (all seeds)" in lines[0]


def test_sweep_and_config_file(tmp_path):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(
        'algo = "vdn"\nseeds = 2\nsteps = 30\nchunk = 4\neval_every = 0\neval_episodes = 2\n'
        '[set]\n"train.n_envs" = 2\n[sweep]\nlr = [0.1, 0.01]\n'
    )
    root = tmp_path / "run"
    argv = ["--config", str(cfg), "--out", str(root), "--steps", "40", "--no-progress"]
    assert cli.main(argv, backend=fake_trainer) == 0
    resolved = json.loads((root / "config.json").read_text())
    assert resolved["algo"] == "vdn" and resolved["steps"] == 40  # the flag beats the file
    assert resolved["settings"] == [{"learner.lr": 0.1}, {"learner.lr": 0.01}]
    names = sorted(p.stem for p in (root / "metrics").glob("k*_seed*.jsonl"))
    assert names == ["k0_seed0", "k0_seed1", "k1_seed0", "k1_seed1"]
    final = json.loads((root / "final_eval.json").read_text())
    assert len(final["pooled"]) == 2 and len(final["members"]) == 4


def test_a_run_directorys_config_json_runs_the_same_configuration_again(fake_run, tmp_path):
    """``--config RUN/config.json`` resolves to the stored run's configuration."""
    from experiments import settings as st

    root, _ = fake_run
    stored = json.loads((root / "config.json").read_text())
    data = st.load_config_file(root / "config.json")
    cli = {name: None for name in st.OPTIONS} | {"set": {}, "sweep": {}}
    again = st.resolve(cli, data, fake_trainer)
    for key in ("learner", "train", "env", "settings", "seed_values", "set", *st.OPTIONS):
        assert json.loads(json.dumps(again[key])) == stored[key], key
    rerun = tmp_path / "again"
    args = ["--config", str(root / "config.json"), "--out", str(rerun), "--no-progress"]
    assert cli_main_quiet(args) == 0
    assert json.loads((rerun / "config.json").read_text())["learner"] == stored["learner"]


def cli_main_quiet(args: list[str]) -> int:
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        return cli.main(args, backend=fake_trainer)


def test_example_configs_resolve():
    from experiments import settings as st

    files = sorted((Path(__file__).parents[1] / "experiments" / "configs").glob("*.*"))
    files = [f for f in files if not f.name.startswith("search_")]  # sweep spaces: test_sweep
    assert files
    for f in files:
        data = st.load_config_file(f)
        st.sweep_settings(data.get("sweep", {}), fake_trainer)
        assert set(data) <= set(st.OPTIONS) | {"set", "sweep"}


def test_evaluate_cli(fake_run, tmp_path, capsys):
    from experiments import evaluate

    root = tmp_path / "run"
    shutil.copytree(fake_run[0], root)
    before = tree_digest(root)
    assert evaluate.main([str(root), "--sim", "pymunk"], backend=fake_trainer) == 2
    assert "--sim pymunk needs a grid-world run" in capsys.readouterr().err
    assert evaluate.main([str(root), "--sim", "bullet"], backend=fake_trainer) == 2
    assert "'bullet'" in capsys.readouterr().err
    assert evaluate.main([str(root), "--episodes", "0"], backend=fake_trainer) == 2
    assert "--episodes=0" in capsys.readouterr().err
    assert evaluate.main([str(root / "metrics")], backend=fake_trainer) == 2
    assert tree_digest(root) == before
    assert evaluate.main([str(root), "--episodes", "4"], backend=fake_trainer) == 0
    latest = sorted((root / "checkpoints").glob("chunk_*"))[-1].name
    res = json.loads((root / "eval" / latest / "results.json").read_text())
    assert res["chunk"] == int(latest.split("_")[1]) and res["members"][0]["episodes"] == 4
    assert "pooled" in (root / "eval" / latest / "table.md").read_text()
    assert evaluate.main([str(root)], backend=fake_trainer) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert evaluate.main([str(root), "--overwrite"], backend=fake_trainer) == 0


def test_curves_keep_the_tail_of_runs_that_went_on():
    """Seeds that stop at different chunks: the curve runs to the longest one, and past the
    shorter one's end it is the mean (no band) of the seeds still running."""
    import numpy as np

    from experiments import logging_utils as lu

    longer = [{"decisions": d, "return": v} for d, v in ((10, 1.0), (20, 2.0), (30, 5.0))]
    shorter = [{"decisions": d, "return": v} for d, v in ((12, 3.0), (24, None))]
    xs, ys = lu._curve_data("return", 0, [longer, shorter], [])
    assert xs.shape == ys.shape == (2, 3)
    np.testing.assert_array_equal(np.nanmean(xs, axis=0), [11.0, 22.0, 30.0])
    mean, lo, hi = lu.t_interval(ys)
    np.testing.assert_array_equal(mean, [2.0, 2.0, 5.0])
    assert lo[0] < 2.0 < hi[0] and lo[1] == hi[1] == 2.0 and lo[2] == hi[2] == 5.0


# ------------------------------------------------------------------ spelled-out configurations

_CONFIGS = Path(__file__).parents[1] / "experiments" / "configs"
_FULL = ("make_train", "reference_qrainbow", "reference_iql_sim", "smax_3m_qrainbow")


@pytest.mark.parametrize("name", _FULL)
def test_a_spelled_out_config_is_what_its_command_resolves_to_today(name, capsys):
    """Each file holds every value a run of its command uses (its third line); when a default
    changes, regenerate it with that command."""
    import shlex

    text = (_CONFIGS / f"{name}.toml").read_text()
    head, body = text.split("\nscenario = ", 1)
    command = head.splitlines()[2].removeprefix("#   python -m experiments.train ")
    capsys.readouterr()
    assert cli.main(shlex.split(command)) == 0
    assert capsys.readouterr().out == "scenario = " + body


def test_print_config_reads_back_to_the_same_configuration(tmp_path, capsys):
    argv = ["--scenario", "4R-SmallEmpty", "--steps", "500", "--set", "lr=1e-3", "--sweep"]
    assert cli.main([*argv, "gamma=0.9,0.99", "--print-config"]) == 0
    printed = capsys.readouterr().out
    assert '"learner.lr" = 0.001' in printed and '"learner.gamma" = [0.9, 0.99]' in printed
    path = tmp_path / "run.toml"
    path.write_text(printed)
    assert cli.main(["--config", str(path), "--print-config"]) == 0
    assert capsys.readouterr().out == printed
    assert not any(tmp_path.glob("runs*"))
