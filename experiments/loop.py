"""The host side of a training run: chunks, logs, evaluations, checkpoints, progress.

:class:`TrainLoop` runs the compiled chunks of a :class:`experiments.program.Program` until
every run has ``steps`` robot decisions (a run that has them stands still in the chunks the
others still need, and writes no rows for them), writing rows to ``metrics/*.jsonl`` and
TensorBoard after each chunk, evaluating every ``eval_every`` chunks, and checkpointing every
``checkpoint_every`` chunks (and at the end) with the host counters and the metrics files'
byte offsets, so that a resume truncates the logs back to the checkpoint and continues exactly.
A chunk whose loss went NaN/inf is neither logged nor saved: the run stops with exit code 3
(``nonfinite="stop"``, the CLI's rule); with ``nonfinite="halt"`` (a sweep's rule) only the
members that diverged are halted and the others go on. ``on_eval(chunk, summary, totals)`` may
return a bool [K, S] mask of members to halt after an evaluation (a sweep's pruning). A halted
member stands still in every later chunk and writes no more rows; the halted mask is part of
the checkpoint.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from experiments import checkpoint as ckpt
from experiments import logging_utils as lu
from experiments import run_dir as rdir
from experiments import settings as st

EXIT_NONFINITE = 3
EXIT_INTERRUPTED = 130
PLAIN_PROGRESS_EVERY_S = 30.0  # without a terminal: one progress line at most this often


class TrainLoop:
    """The host side of a run: chunks, logs, evaluations, checkpoints, progress."""

    def __init__(
        self,
        resolved,
        rd: rdir.RunDir,
        program,
        progress: bool,
        on_chunk=None,
        on_eval=None,
        nonfinite: str = "stop",
    ):
        if nonfinite not in ("stop", "halt"):
            raise ValueError(f"nonfinite {nonfinite!r} not in ('stop', 'halt')")
        self.cfg, self.rd, self.program = resolved, rd, program
        self.progress, self.on_chunk, self.on_eval = progress, on_chunk, on_eval
        self.nonfinite = nonfinite
        shape = (program.n_settings, program.n_seeds)
        self.halted = np.zeros(shape, bool)
        self.diverged: list[tuple[int, int, int]] = []  # (k, s, chunk) halted for NaN/inf
        self.names = rdir.member_names(program.n_settings, program.seeds)
        self.labels = [st.setting_label(s) for s in resolved["settings"]] or ["default"]
        self.rels = [f"metrics/{n}.jsonl" for row in self.names for n in row]
        self.rels.append("metrics/eval.jsonl")
        self.log = lu.MetricsLog(rd.root)
        self.tb: lu.TensorBoard | None = None
        self.bar = None
        self.last_eval: str = ""
        self.last_ckpt: Path | None = None
        self._last_plain = -float("inf")

    def say(self, msg: str) -> None:
        if self.bar is not None:
            self.bar.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr)

    def status(self, state: str, **extra: Any) -> None:
        body = {"state": state, "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **extra}
        rdir.write_json(self.rd.status, body)

    def _fresh_host(self) -> dict[str, Any]:
        shape = (self.program.n_settings, self.program.n_seeds)
        zeros = np.zeros(shape, np.int64).tolist()
        return {
            "chunk": 0,
            "decisions": zeros,
            "episodes": zeros,
            "iterations": zeros,
            "offsets": {},
            "train_wall_s": 0.0,
            "last_eval": "",
            "halted": np.zeros(shape, bool).tolist(),
            "diverged": [],
        }

    def _start(self, resume: bool) -> tuple[Any, dict[str, Any]]:
        runner, host = None, None
        if resume:
            found = ckpt.restore_latest(self.rd.checkpoints, self.program.template(), self.say)
            if found.runner is None:
                self.say(f"no complete checkpoint in {self.rd.checkpoints}: starting from chunk 0")
            else:
                runner, host = found.runner, found.host
                self.last_ckpt = found.path
                self.say(f"resuming from {found.path} (chunk {found.chunk})")
            for moved in ckpt.set_aside(self.rd.checkpoints, found.chunk):
                self.say(f"moved the damaged checkpoint aside to {moved}")
        host = host or self._fresh_host()
        self.log.truncate(host["offsets"], self.rels)
        purge = None
        if resume:
            dec = np.asarray(host["decisions"])
            purge = {
                n: (int(dec[k, s]) + 1 if host["chunk"] else 0)
                for k, row in enumerate(self.names)
                for s, n in enumerate(row)
            }
        self.tb = lu.TensorBoard(self.rd.tb, purge)
        return (runner if runner is not None else self.program.init()), host

    def running(self, totals) -> np.ndarray:
        """bool [K, S]: the members with budget left that are not halted."""
        return (totals["decisions"] < int(self.cfg["steps"])) & ~self.halted

    def least(self, totals) -> int:
        """The fewest decisions of the members that are not halted (progress, titles)."""
        dec = totals["decisions"][~self.halted]
        return int(dec.min()) if dec.size else int(totals["decisions"].min())

    def halt(self, runner, stop: np.ndarray):
        """Halt the members where ``stop`` (bool [K, S]); returns the new runner."""
        stop = np.asarray(stop, bool) & ~self.halted
        if not stop.any():
            return runner
        self.halted |= stop
        return self.program.halt(runner, stop)

    def run(self, resume: bool) -> int:
        cfg, prog = self.cfg, self.program
        runner, host = self._start(resume)
        totals = {k: np.asarray(host[k], np.int64) for k in ("decisions", "episodes", "iterations")}
        self.halted = np.asarray(host.get("halted", self.halted), bool)
        self.diverged = [tuple(x) for x in host.get("diverged", [])]
        chunk, self.last_eval = int(host["chunk"]), host.get("last_eval", "")
        train_wall = float(host["train_wall_s"])
        self.status("compiling", chunk=chunk)
        t0 = time.perf_counter()
        prog.compile(runner, cfg["chunk"], cfg["eval_episodes"])
        self.say(
            f"compiled in {time.perf_counter() - t0:.1f} s; {prog.n_settings} setting(s) × "
            f"{prog.n_seeds} seed(s); run directory {self.rd.root}"
        )
        self._open_bar(self.least(totals))
        while self.running(totals).any():
            t0 = time.perf_counter()
            runner, metrics = prog.run_chunk(runner, cfg["chunk"])
            wall = time.perf_counter() - t0
            from experiments.program import nonfinite_members

            # Runs that had their budget, or were halted, stood still through the chunk (the
            # trainer's rule): they get no rows, so every run's logs are what it would write
            # alone.
            active = self.running(totals)
            bad = [b for b in nonfinite_members(metrics) if active[b[0], b[1]]]
            if bad and self.nonfinite == "stop":
                return self._fail_nonfinite(bad, chunk + 1)
            chunk += 1
            if bad:
                stop = np.zeros_like(active)
                for k, s, it in bad:
                    stop[k, s] = True
                    self.diverged.append((k, s, chunk))
                    self.say(f"{self._who(k, s)} diverged at iteration {it + 1} of chunk {chunk}")
                runner = self.halt(runner, stop)
                active &= ~stop
            train_wall += wall
            before = self.least(totals)
            rows = lu.summarise_chunk(metrics, totals, chunk, wall, active)
            self._write_rows(rows, active)
            self.log.flush()  # rows past the last checkpoint are cut back on resume
            if cfg["eval_every"] and chunk % cfg["eval_every"] == 0:
                summary = self._evaluate(runner, chunk, totals, active=active)
                if self.on_eval is not None:
                    stop = self.on_eval(chunk, summary, totals)
                    if stop is not None:
                        runner = self.halt(runner, np.asarray(stop, bool) & active)
            self._hook(chunk, "logged")
            done = not self.running(totals).any()
            if chunk % cfg["checkpoint_every"] == 0 or done:
                host = {
                    "chunk": chunk,
                    "offsets": self.log.offsets(self.rels),
                    "train_wall_s": train_wall,
                    "last_eval": self.last_eval,
                    "halted": self.halted.tolist(),
                    "diverged": [list(x) for x in self.diverged],
                    **{k: v.tolist() for k, v in totals.items()},
                }
                self.last_ckpt = ckpt.save(self.rd.checkpoints, chunk, runner, host)
                ckpt.prune(self.rd.checkpoints, cfg["keep_checkpoints"])
                self._hook(chunk, "saved")
            self._advance(self.least(totals) - before, rows)
            self.status("running", chunk=chunk, decisions_min=self.least(totals))
        return self._finish(runner, chunk, totals, train_wall)

    def _who(self, k: int, s: int) -> str:
        settings = self.cfg["settings"]
        label = st.setting_label(settings[k]) if settings else "default"
        return f"setting {k} ({label}) seed {self.program.seeds[s]}"

    def _hook(self, chunk: int, stage: str) -> None:
        if self.on_chunk is not None:
            self.log.flush()
            self.on_chunk(chunk, stage)

    def _open_bar(self, initial: int) -> None:
        if not self.progress or not sys.stderr.isatty():
            return
        from tqdm import tqdm

        self.bar = tqdm(
            total=int(self.cfg["steps"]),
            initial=min(initial, self.cfg["steps"]),
            unit="dec",
            unit_scale=True,
            dynamic_ncols=True,
            desc=f"{self.cfg['scenario']} {self.cfg['algo']}",
        )
        if self.last_eval:
            self.bar.set_postfix_str(self.last_eval)

    def _advance(self, n: int, rows) -> None:
        rate = sum(r["chunk_decisions"] for row in rows for r in row) / max(
            rows[0][0]["wall_s"], 1e-9
        )
        post = f"{rate:,.0f} dec/s (all seeds)"
        if self.bar is None:
            self._plain_progress(rows, post)
            return
        self.bar.set_postfix_str(f"{post} | {self.last_eval}" if self.last_eval else post)
        self.bar.update(max(0, min(n, self.bar.total - self.bar.n)))

    def _plain_progress(self, rows, rate: str) -> None:
        """Without a terminal (a log file, CI), a line at most every PLAIN_PROGRESS_EVERY_S."""
        now = time.monotonic()
        if not self.progress or now - self._last_plain < PLAIN_PROGRESS_EVERY_S:
            return
        self._last_plain = now
        self.say(f"{lu.progress_line(rows, int(self.cfg['steps']))}, {rate}")

    def _write_rows(self, rows, active: np.ndarray) -> None:
        for k, row in enumerate(rows):
            for s, r in enumerate(row):
                if not active[k, s]:
                    continue
                name = self.names[k][s]
                self.log.append(f"metrics/{name}.jsonl", r)
                self.tb.scalars(name, "train", r, r["decisions"])

    def _evaluate(
        self, runner, chunk: int, totals, final: bool = False, active: np.ndarray | None = None
    ) -> dict[str, Any]:
        """Evaluate every run; log rows only for those in ``active`` (default all)."""
        from experiments.program import FINAL_EVAL

        out = self.program.evaluate(
            runner, FINAL_EVAL if final else chunk, self.cfg["eval_episodes"]
        )
        summary = lu.eval_summary(out, self.program.seeds, self.cfg["settings"])
        for r in summary["members"]:
            k, s = r["k"], self.program.seeds.index(r["seed"])
            if active is not None and not active[k, s]:
                continue
            row = {"chunk": chunk, "final": final, "decisions": int(totals["decisions"][k, s]), **r}
            if not final:
                self.log.append("metrics/eval.jsonl", row)
            self.tb.scalars(
                self.names[k][s],
                "final_eval" if final else "eval",
                {n: v for n, v in r.items() if n.endswith(("_mean", "_std"))},
                row["decisions"],
            )
        self.last_eval = lu.eval_brief(summary)
        if self.bar is not None:
            self.bar.set_postfix_str(self.last_eval)
        elif self.progress and not final:
            dec = self.least(totals)
            self.say(
                f"chunk {chunk}: {dec}/{self.cfg['steps']} decisions per seed, {self.last_eval}"
            )
        return summary

    def _fail_nonfinite(self, bad, chunk: int) -> int:
        who = "; ".join(f"{self._who(k, s)} at iteration {it + 1} of the chunk" for k, s, it in bad)
        good = self.last_ckpt or "none (no checkpoint was saved yet)"
        msg = (
            f"non-finite loss (NaN or inf) in chunk {chunk}: {who}. The run is stopped and "
            f"this chunk was not saved; last good checkpoint: {good}"
        )
        self.close()
        self.say(f"error: {msg}")
        self.status(
            "failed",
            reason="nonfinite",
            chunk=chunk,
            message=msg,
            members=[{"k": k, "seed": self.program.seeds[s]} for k, s, _ in bad],
        )
        return EXIT_NONFINITE

    def _finish(self, runner, chunk: int, totals, train_wall: float) -> int:
        self.say("final evaluation ...")
        summary = self._evaluate(runner, chunk, totals, final=True)
        title = (
            f"{self.cfg['scenario']} {self.cfg['algo']}: final evaluation after "
            f"{self.least(totals)}+ decisions per seed"
        )
        summary["decisions"] = totals["decisions"].tolist()
        table = lu.eval_markdown(summary, self.labels, title)
        baselines = self._baselines()
        if baselines:
            summary["baselines"] = baselines
            table += "\n" + lu.baselines_markdown(summary, baselines, self.labels)
        if self.halted.any():
            summary["halted"] = self.halted.tolist()
            summary["diverged"] = [list(x) for x in self.diverged]
        rdir.write_json(self.rd.final_json, summary)
        self.rd.final_md.write_text(table)
        self.log.flush()
        logs = [[lu.read_jsonl(self.rd.member_log(n)) for n in row] for row in self.names]
        evals = lu.read_jsonl(self.rd.eval_log)
        backend = self.program.backend
        curves = lu.plot_curves(
            logs,
            evals,
            self.labels,
            self.rd.curves,
            f"{self.cfg['scenario']} {self.cfg['algo']}",
            getattr(backend, "CURVES", lu.CURVES),
            getattr(backend, "X_LABEL", "robot decisions (per seed)"),
        )
        self.close()
        self.status("finished", decisions=totals["decisions"].tolist(), train_wall_s=train_wall)
        print(table)
        print(
            f"results in {self.rd.root}/: config.json, metrics/*.jsonl, final_eval.md/.json, "
            f"curves/ ({len(curves)} PNGs), tb/ (tensorboard --logdir {self.rd.tb}), "
            f"checkpoints/ (latest {self.last_ckpt.name if self.last_ckpt else 'none'})"
        )
        return 0

    def _baselines(self) -> dict[str, Any] | None:
        """The backend's baseline policies (random, scripted) over the final-eval episodes."""
        from experiments.program import BASELINE_EVAL

        fn = getattr(self.program.backend, "baselines", None)
        n = int(self.cfg.get("baseline_episodes", 0))
        if fn is None or n == 0:
            return None
        self.say(f"baseline policies, {n} episodes each ...")
        return fn(self.program, self.program.eval_keys(BASELINE_EVAL)[0, 0], n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        self.log.close()
        if self.tb is not None:
            self.tb.close()
