"""The results page is generated from the committed result files and matches them."""

from __future__ import annotations

from pathlib import Path

from benchmarks import report

PAGE = Path(__file__).parents[1] / "docs" / "results.md"


def test_the_committed_results_page_is_what_the_result_files_generate():
    """Rerun ``python -m benchmarks.report --write docs/results.md`` after a result changes."""
    assert PAGE.read_text() == report.render()


def test_a_result_the_present_code_would_run_differently_is_marked_stale():
    from experiments import compare

    result = {
        "scenario": "4L-SmallEmpty",
        "decisions": 100,
        "episodes": 2,
        "algos": {"qrainbow": {"seeds": [0, 1], "config": {}}},
    }
    args = compare.build_parser().parse_args(["--steps", "100", "--seeds", "2"])
    args.eval_episodes, args.eval_every = 2, 0  # what compare's validation fills in
    want = compare.expected_config(args, "qrainbow", [])
    assert compare.stale_fields(result, "qrainbow") == []  # nothing stored: nothing compared
    result["algos"]["qrainbow"]["config"] = want
    assert compare.stale_fields(result, "qrainbow") == []
    changed = {**want, "learner": {**want["learner"], "lr": 0.5}}
    result["algos"]["qrainbow"]["config"] = changed
    assert compare.stale_fields(result, "qrainbow") == ["learner.lr"]
