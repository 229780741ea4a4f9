"""``experiments.sweep``: the space file, batches as one program, pruning, NaN trials, workers
sharing a study, and a worker killed with SIGKILL and started again.

Training runs on the test double ``tests/fake_trainer.py`` (in-process, or in worker processes
through ``tests/sweep_worker.py``: those tests are ``slow``, to keep the default run within its
budget); the real trainer's halting is checked in test_train.py.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import fake_trainer
import numpy as np
import pytest

from experiments import search_space as ss
from experiments import settings as st
from experiments import sweep

optuna = pytest.importorskip("optuna")

WORKER = [sys.executable, str(Path(__file__).parent / "sweep_worker.py")]
RUN = """
scenario = "4L-SmallEmpty"
steps = {steps}
chunk = 5
eval_every = 2
eval_episodes = 4
baseline_episodes = 0
seeds = 2
"""
SPACE = """
[space]
lr = {low = 1e-3, high = 0.1, log = true}
gamma = {choices = [0.9, 0.99]}

[objective]
metric = "return"
"""


def _space_file(tmp_path: Path, steps: int = 400, extra: str = "") -> Path:
    path = tmp_path / "space.toml"
    path.write_text(RUN.format(steps=steps) + extra + SPACE)
    return path


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "trials.csv").open() as f:
        return list(csv.DictReader(f))


def _batches(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(out.glob("batches/*/config.json"))]


# ------------------------------------------------------------------------------ the space file


def test_space_entries_of_every_kind():
    sweepable = fake_trainer.SWEEPABLE
    space = ss.parse_space(
        {
            "lr": {"low": 1e-4, "high": 3e-3, "log": True},
            "gamma": {"low": 0.9, "high": 0.99},
            "seed_noise": {"choices": [0.1, 0.2]},
            "learner.gamma": {"low": 1, "high": 9, "step": 2},
        },
        sweepable,
        "test",
    )
    d = {k: p.distribution() for k, p in space.items()}
    assert isinstance(d["lr"], optuna.distributions.FloatDistribution) and d["lr"].log
    assert isinstance(d["gamma"], optuna.distributions.FloatDistribution) and not d["gamma"].log
    assert isinstance(d["seed_noise"], optuna.distributions.CategoricalDistribution)
    assert isinstance(d["learner.gamma"], optuna.distributions.IntDistribution)
    assert space["learner.gamma"].grid() == [1, 3, 5, 7, 9]
    assert space["seed_noise"].grid() == [0.1, 0.2]


@pytest.mark.parametrize(
    "entry, words",
    [
        ({"low": 1e-3}, "needs low and high"),
        ({"low": 1e-2, "high": 1e-3}, "must be below"),
        ({"low": 0.0, "high": 1.0, "log": True}, "needs low > 0"),
        ({"low": "a", "high": 1.0}, "is not a number"),
        ({"low": 1e-3, "high": 1.0, "scale": 2}, "unknown fields ['scale']"),
        ({"choices": []}, "non-empty list"),
        ({"choices": [1], "low": 0}, "cannot be mixed"),
        ({"low": 1, "high": 5, "step": 0.5}, "integer step"),
        ({"low": 1e-3, "high": 1.0, "log": True, "step": 0.1}, "cannot be combined"),
        (3.0, "must be a table"),
    ],
)
def test_bad_space_entries_are_named(entry, words):
    with pytest.raises(st.ConfigError) as err:
        ss.parse_space({"lr": entry}, fake_trainer.SWEEPABLE, "space.toml")
    assert words in str(err.value) and "'lr'" in str(err.value)


def test_the_shipped_search_spaces_load_on_the_real_trainer():
    from experiments import backend

    files = sorted((Path(__file__).parents[1] / "experiments" / "configs").glob("search_*.toml"))
    assert files
    for f in files:
        search = ss.load(f, backend.SWEEPABLE)
        cli = {name: None for name in st.OPTIONS} | {"set": {}}
        resolved = st.resolve(cli, search.run, backend)
        st.with_settings(resolved, [sweep._mid_point(search.space)], backend)


def test_a_structural_key_cannot_be_searched():
    with pytest.raises(st.ConfigError) as err:
        ss.parse_space({"n_envs": {"low": 1, "high": 8}}, fake_trainer.SWEEPABLE, "f")
    msg = str(err.value)
    assert "'n_envs' is not a vmappable hyperparameter" in msg and "gamma, lr, seed_noise" in msg


def test_the_grid_sampler_needs_discrete_entries():
    (p,) = ss.parse_space({"lr": {"low": 1e-4, "high": 1e-2}}, fake_trainer.SWEEPABLE, "f").values()
    with pytest.raises(st.ConfigError, match="continuous range"):
        p.grid()


@pytest.mark.parametrize(
    "text, words",
    [
        ("", "non-empty [space]"),
        ('[space]\nlr = {low = 1e-3, high = 1e-1}\n[objective]\nmetric = "speed"', "'speed'"),
        ('[space]\nlr = {low = 1e-3, high = 1e-1}\n[objective]\ndirection = "up"', "'up'"),
        ('colour = "red"\n[space]\nlr = {low = 1e-3, high = 1e-1}', "unknown keys ['colour']"),
        ("[space\n", "cannot parse"),
    ],
)
def test_bad_space_files_fail_before_anything_is_written(tmp_path, capsys, text, words):
    path = tmp_path / "space.toml"
    path.write_text(text)
    out = tmp_path / "study"
    rc = sweep.main(["--space", str(path), "--study", "s", "--out", str(out)], fake_trainer)
    assert rc == 2 and words in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--trials", "0"], "--trials"),
        (["--sampler", "cmaes"], "'cmaes'"),
        (["--pruner", "hyperband"], "'hyperband'"),
        (["--set", "lr=1e-3"], "both set"),
        (["--steps", "-5"], "--steps"),
    ],
)
def test_bad_options_fail_before_anything_is_written(tmp_path, capsys, flags, words):
    out = tmp_path / "study"
    argv = ["--space", str(_space_file(tmp_path)), "--study", "s", "--out", str(out), *flags]
    assert sweep.main(argv, fake_trainer) == 2
    assert words in capsys.readouterr().err and not out.exists()


# ------------------------------------------------------------------------------ one worker


def _run(tmp_path: Path, *flags: str, steps: int = 400, study: str = "s") -> Path:
    out = tmp_path / "study"
    argv = ["--space", str(_space_file(tmp_path, steps)), "--study", study, "--out", str(out)]
    assert sweep.main([*argv, "--no-progress", *flags], fake_trainer) == 0
    return out


def test_a_batch_is_one_program_and_the_outputs_are_written(tmp_path):
    out = _run(tmp_path, "--trials", "5", "--batch", "3", "--sampler", "random")
    rows = _rows(out)
    assert [r["number"] for r in rows] == ["0", "1", "2", "3", "4"]
    assert {r["state"] for r in rows} == {"COMPLETE"}
    batches = _batches(out)
    assert [b["trials"] for b in batches] == [[0, 1, 2], [3, 4]]
    assert [len(b["settings"]) for b in batches] == [3, 2]  # K settings of one program
    for b in batches:
        for number, setting in zip(b["trials"], b["settings"], strict=True):
            row = rows[number]
            assert setting["learner.lr"] == pytest.approx(float(row["lr"]))
            assert setting["learner.gamma"] == pytest.approx(float(row["gamma"]))
    # each trial's value is its setting's final evaluation, averaged over the two seeds
    final = json.loads(next(out.glob("batches/*trials_0-2/final_eval.json")).read_text())
    for k in range(3):
        assert float(rows[k]["value"]) == pytest.approx(final["pooled"][k]["return_mean"])
    best = max(rows, key=lambda r: float(r["value"]))
    data = st.load_config_file(out / "best.toml")
    assert data["steps"] == 400 and data["seeds"] == 2
    assert data["set"]["lr"] == pytest.approx(float(best["lr"]))
    assert (out / "history.png").stat().st_size > 0 and (out / "importance.png").exists()


def _queued(tmp_path: Path, lr_gamma: list[tuple[float, float]]) -> Path:
    """The study directory of a study whose first trials are queued with these settings."""
    out = tmp_path / "study"
    out.mkdir()
    backend = optuna.storages.journal.JournalFileBackend(str(out / "journal.log"))
    study = optuna.create_study(
        study_name="s", storage=optuna.storages.JournalStorage(backend), direction="maximize"
    )
    for lr, gamma in lr_gamma:
        study.enqueue_trial({"lr": lr, "gamma": gamma})
    return out


def test_a_nonfinite_trial_fails_and_the_rest_of_its_batch_reports(tmp_path):
    # the middle one lies outside the space and overflows the fake's loss
    out = _queued(tmp_path, [(0.01, 0.9), (1e30, 0.9), (0.02, 0.99)])
    _run(tmp_path, "--trials", "3", "--batch", "3")
    rows = _rows(out)
    assert [(r["state"], r["reason"]) for r in rows] == [
        ("COMPLETE", ""),
        ("FAIL", "nonfinite"),
        ("COMPLETE", ""),
    ]
    assert np.isfinite([float(rows[0]["value"]), float(rows[2]["value"])]).all()
    (metrics,) = out.glob("batches/*/metrics")
    kept = [json.loads(x) for x in (metrics / "k0_seed0.jsonl").open()]
    assert kept[-1]["decisions"] >= 400  # its neighbour trained to the budget
    bad = metrics / "k1_seed0.jsonl"  # it diverged in the first chunk: no rows from it on
    assert not bad.exists() or bad.read_text() == ""


def test_a_pruned_trial_stops_inside_the_program(tmp_path):
    """Five good trials, then a batch with one far worse trial: the median pruner stops it at
    its first evaluation and its member stands still while the others train to the budget."""
    out = _queued(tmp_path, [(lr, 0.9) for lr in (0.02, 0.03, 0.04, 0.05, 0.06, 0.02, 1e-6)])
    _run(tmp_path, "--trials", "7", "--batch", "5")
    rows = _rows(out)
    assert [r["state"] for r in rows] == ["COMPLETE"] * 6 + ["PRUNED"]
    (batch,) = [p for p in out.glob("batches/*trials_5-6")]
    logs = {
        k: [json.loads(x) for x in (batch / f"metrics/k{k}_seed0.jsonl").open()] for k in (0, 1)
    }
    assert logs[0][-1]["decisions"] >= 400  # the kept trial trained to its budget
    assert logs[1][-1]["decisions"] < 400  # the pruned one stopped
    assert len(logs[1]) < len(logs[0])


# ------------------------------------------------------------------------------ several workers


def _worker(space: Path, out: Path, storage: str, *flags: str) -> subprocess.Popen:
    argv = [*WORKER, "--space", str(space), "--study", "shared", "--out", str(out)]
    argv += ["--storage", storage, "--no-progress", *flags]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)


@pytest.mark.slow  # worker processes (about 25 s each case): make test-slow
@pytest.mark.parametrize("kind", ["journal", "sqlite"])
def test_two_workers_share_a_study_and_run_no_trial_twice(tmp_path, kind):
    space, out = _space_file(tmp_path), tmp_path / "study"
    storage = str(tmp_path / "j.log") if kind == "journal" else f"sqlite:///{tmp_path}/s.db"
    procs = [_worker(space, out, storage, "--trials", "8", "--batch", "2") for _ in range(2)]
    logs = [p.communicate(timeout=600)[0].decode() for p in procs]
    assert [p.returncode for p in procs] == [0, 0], logs
    rows = _rows(out)
    assert sorted(int(r["number"]) for r in rows if r["state"] == "COMPLETE") == list(range(8))
    trained = [n for b in _batches(out) for n in b["trials"]]
    assert sorted(trained) == list(range(8))  # every trial trained once, by one worker
    assert len({r["worker"] for r in rows}) == 2  # both took trials


@pytest.mark.slow  # two worker processes one after the other: make test-slow
def test_a_killed_worker_restarted_under_its_name_continues_the_study(tmp_path):
    space, out = _space_file(tmp_path, steps=2000), tmp_path / "study"
    storage = str(tmp_path / "j.log")
    flags = ("--trials", "4", "--batch", "2", "--worker", "w1", "--heartbeat", "0.5")
    proc = _worker(space, out, storage, *flags)
    second = out / "batches" / "w1_trials_2-3" / "metrics" / "k0_seed0.jsonl"
    deadline = time.monotonic() + 300
    while not (second.exists() and second.stat().st_size > 0):  # inside the second batch
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read().decode()
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = {r["number"]: r for r in _rows(out)}  # the first batch was told before the kill
    assert [before[n]["state"] for n in ("0", "1")] == ["COMPLETE", "COMPLETE"]
    restarted = _worker(space, out, storage, *flags)
    log = restarted.communicate(timeout=600)[0].decode()
    assert restarted.returncode == 0, log
    assert "trial 2 (worker w1) was abandoned: queued again" in log
    rows = {r["number"]: r for r in _rows(out)}
    for n in ("0", "1"):  # nothing told before is lost
        assert rows[n]["value"] == before[n]["value"] and rows[n]["state"] == "COMPLETE"
    assert [rows[n]["reason"] for n in ("2", "3")] == ["abandoned", "abandoned"]
    retried = [r for r in rows.values() if r["state"] == "COMPLETE"]
    assert sorted(int(r["slot"]) for r in retried) == [0, 1, 2, 3]
    for r in retried[2:]:
        old = rows[str(r["slot"])]
        assert (r["lr"], r["gamma"]) == (old["lr"], old["gamma"])  # the same settings again


def _server_user() -> str | None:
    """The user PostgreSQL's commands run as: None (this one) unless this is root, which
    PostgreSQL refuses; then an unprivileged user through ``runuser`` (or a skip)."""
    if os.geteuid() != 0:
        return None
    import pwd

    for user in ("postgres", "nobody"):
        try:
            pwd.getpwnam(user)
        except KeyError:
            continue
        if shutil.which("runuser") is not None:
            return user
    pytest.skip("running as root with no runuser or unprivileged user: initdb refuses root")


def _as_server_user(argv: list[str]) -> list[str]:
    user = _server_user()
    return argv if user is None else ["runuser", "-u", user, "--", *argv]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("initdb") is None, reason="PostgreSQL's server binaries absent")
def test_two_workers_share_a_study_on_postgresql(tmp_path):
    """The multi-machine set-up: both workers on one PostgreSQL server (started here)."""
    import tempfile

    pytest.importorskip("psycopg")
    home = Path(tempfile.mkdtemp(prefix="sweep-pg-"))  # the server's own directory
    try:
        _postgres_study(home, tmp_path)
    finally:
        shutil.rmtree(home, ignore_errors=True)


def _postgres_study(home: Path, tmp_path: Path) -> None:
    data, sock, port = home / "data", home / "sock", "54329"
    sock.mkdir()
    owner = _server_user()
    if owner is not None:
        shutil.chown(home, owner)
        shutil.chown(sock, owner)
    run = lambda argv: subprocess.run(_as_server_user(argv), check=True, capture_output=True)  # noqa: E731
    run(["initdb", "-D", str(data), "-U", "sweep", "-A", "trust"])
    opts = f"-k {sock} -c listen_addresses='' -p {port}"
    ctl = ["pg_ctl", "-D", str(data), "-o", opts, "-l", str(home / "pg.log"), "-w"]
    run([*ctl, "start"])
    try:
        run(["createdb", "-h", str(sock), "-p", port, "-U", "sweep", "optuna"])
        url = f"postgresql+psycopg://sweep@/optuna?host={sock}&port={port}"
        space, out = _space_file(tmp_path), tmp_path / "study"
        procs = [_worker(space, out, url, "--trials", "8", "--batch", "2") for _ in range(2)]
        logs = [p.communicate(timeout=600)[0].decode() for p in procs]
        assert [p.returncode for p in procs] == [0, 0], logs
        rows = _rows(out)
        assert sorted(int(r["number"]) for r in rows if r["state"] == "COMPLETE") == list(range(8))
        assert sorted(n for b in _batches(out) for n in b["trials"]) == list(range(8))
        assert len({r["worker"] for r in rows}) == 2
    finally:
        subprocess.run(_as_server_user([*ctl, "stop", "-m", "fast"]), capture_output=True)
