"""Print the README's benchmark tables from ``benchmarks/results/*.json``.

Run as ``python -m benchmarks.report``; every figure it prints was written by one of the
benchmark commands (``make bench``), so the README never carries a number by hand.
"""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
# The reference (Spatial Intention Maps, pybullet), random policy, this kind of machine.
REFERENCE_DECISIONS_PER_S = {"4L-SmallEmpty": "9.0–9.7", "4L-LargeDoors": "7.0"}


def _load(name: str) -> dict | None:
    path = RESULTS / name
    return json.loads(path.read_text()) if path.exists() else None


def _meta_line(meta: dict) -> str:
    keys = ("date_utc", "python", "jax", "cpu_count", "load_average", "note")
    parts = [f"{k}: {meta[k]}" for k in keys if k in meta]
    return "_" + "; ".join(str(p) for p in parts) + "_"


def env_table(data: dict) -> str:
    rows = [
        "| scenario | envs | robot decisions/s | primitive steps/s | compile (s) | peak RSS (MB) "
        "| reference decisions/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for scenario, by_n in data.items():
        if scenario.startswith("_"):
            continue
        for n, r in sorted(by_n.items(), key=lambda kv: int(kv[0])):
            rows.append(
                f"| {scenario} | {n} | {r['decisions_per_s']:,.0f} | "
                f"{r['primitive_steps_per_s']:,.0f} | {r.get('compile_s', float('nan')):.1f} | "
                f"{r.get('peak_rss_mb', float('nan')):,.0f} | "
                f"{REFERENCE_DECISIONS_PER_S.get(scenario, '–')} |"
            )
    return "\n".join(rows)


def learner_table(data: dict) -> str:
    rows = ["| task | mixer | PER | updates/s (median) | min–max | compile + first (s) |"]
    rows.append("|---|---|---|---|---|---|")
    for task in ("robot", "smac"):
        for mixer, by_per in data.get(task, {}).items():
            for per, r in by_per.items():
                rows.append(
                    f"| {task} | {mixer} | {per} | {r['updates_per_s']:.1f} | "
                    f"{r['updates_per_s_min']:.1f}–{r['updates_per_s_max']:.1f} | "
                    f"{r['compile_plus_first_s']:.1f} |"
                )
    return "\n".join(rows)


def main() -> None:
    for name, table in (("env.json", env_table), ("learner.json", learner_table)):
        data = _load(name)
        if data is None:
            print(f"## {name}: not measured yet (run `make bench`)\n")
            continue
        print(f"## {name}\n")
        print(table(data))
        if "_meta" in data:
            print("\n" + _meta_line(data["_meta"]))
        print()


if __name__ == "__main__":
    main()
