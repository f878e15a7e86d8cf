#!/usr/bin/env python3
"""The medium maze with the learner's stream averaged out (maze-stream.toml): H1s-m,
H5a-s and H5b-s as fixed in the sweep file.

    python3 experiments/study/stream_maze.py RESULTS

Per run seed, each arm's final score averaged over the learner seeds (only run seeds where
both arms of a comparison have every learner seed count); the paired difference's mean and
95 % percentile bootstrap interval over run seeds (10 000 resamples, seeded, as stream.py),
and H1's verdict. Prints Markdown.
"""

import sys
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq

from stream_h1 import compare, print_table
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
    print_table(scores, ARMS)
    print()
    for name, a, b in COMPARISONS:
        print("- " + compare(name, scores, a, b))


if __name__ == "__main__":
    main()
