"""Print the README's benchmark tables from ``benchmarks/results/*.json``.

Run as ``python -m benchmarks.report``; every figure it prints was written by one of the
benchmark commands (``make bench``), so the README never carries a number by hand. The tables
are the benchmarks' own (``env_bench.markdown``, ``learner_bench.table``, ``train_bench.table``).
"""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def _meta_line(meta: dict) -> str:
    keys = ("date_utc", "python", "jax", "cpu_count", "load_average", "note")
    return "_" + "; ".join(f"{k}: {meta[k]}" for k in keys if k in meta) + "_"


def main() -> None:
    from benchmarks import env_bench, learner_bench, train_bench

    tables = (
        ("env.json", env_bench.markdown),
        ("learner.json", learner_bench.table),
        ("train.json", train_bench.table),
    )
    for name, table in tables:
        path = RESULTS / name
        if not path.exists():
            print(f"## {name}: not measured yet (run `make bench`)\n")
            continue
        data = json.loads(path.read_text())
        print(f"## {name}\n\n{table(data)}")
        if "_meta" in data:
            print("\n" + _meta_line(data["_meta"]))
        print()


if __name__ == "__main__":
    main()
