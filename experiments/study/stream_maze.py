#!/usr/bin/env python3
"""The medium maze with the learner's stream averaged out (maze-stream.toml): H1s-m,
H5a-s and H5b-s as fixed in the sweep file.

    python3 experiments/study/stream_maze.py RESULTS

Per run seed, each arm's final score averaged over the learner seeds (only run seeds where
both arms of a comparison have every learner seed count); the paired difference's mean and
95 % percentile bootstrap interval over run seeds (10 000 resamples, seeded, as stream.py),
and H1's verdict. Prints Markdown.
"""

import statistics
import sys
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq

from stream import bootstrap
from stream_h1 import verdict

LEARNER_SEEDS = 3
ARMS = ["D alone", "COBiMO, models' rewards", "COBiMO, simulator's rewards"]
COMPARISONS = [
    ("H1s-m", ARMS[1], ARMS[0]),
    ("H5a-s", ARMS[2], ARMS[1]),
    ("H5b-s", ARMS[2], ARMS[0]),
]


def arm(row):
    if row.get("axis.variant") == "none":
        return ARMS[0]
    return ARMS[2] if row.get("axis.rollout.rewards") == "simulator" else ARMS[1]


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    scores = defaultdict(dict)  # (run seed, arm) -> {learner seed: score}
    for r in pq.read_table(Path(sys.argv[1]) / "results.parquet").to_pylist():
        if r["status"] == "ok" and r["score"] is not None:
            scores[(r["seed"], arm(r))][r["axis.learner.seed"]] = r["score"]
    seeds = sorted({s for s, _ in scores})
    print("Final score per learner seed (1000, 1001, 1002) and their mean, per run seed\n")
    print("| run seed | " + " | ".join(ARMS) + " |")
    print("| --- |" + " --- |" * len(ARMS))
    for s in seeds:
        cells = []
        for a in ARMS:
            xs = [scores[(s, a)][k] for k in sorted(scores.get((s, a), {}))]
            mean = f" (mean {statistics.fmean(xs):.1f})" if len(xs) == LEARNER_SEEDS else ""
            cells.append((", ".join(f"{x:.1f}" for x in xs) or "–") + mean)
        print(f"| {s} | " + " | ".join(cells) + " |")
    print()
    for name, a, b in COMPARISONS:
        both = [
            s
            for s in seeds
            if len(scores.get((s, a), {})) == LEARNER_SEEDS
            and len(scores.get((s, b), {})) == LEARNER_SEEDS
        ]
        if len(both) < 2:
            print(f"- {name}: {a} − {b}: {len(both)} complete run seeds, no interval")
            continue
        diffs = [
            statistics.fmean(scores[(s, a)].values()) - statistics.fmean(scores[(s, b)].values())
            for s in both
        ]
        lo, hi = bootstrap(diffs)
        print(
            f"- {name}: {a} − {b}, averaged over the learner seeds per run seed: "
            f"{statistics.fmean(diffs):+.2f} [{lo:+.2f}, {hi:+.2f}] over {len(both)} run seeds "
            f"(per seed: {', '.join(f'{d:+.1f}' for d in diffs)}): {verdict(lo, hi)}"
        )


if __name__ == "__main__":
    main()
