#!/usr/bin/env python3
"""H1 on hopper with the learner's stream averaged out (hopper-stream-h1.toml): H1s-a and
H1s-b as fixed in the sweep file.

    python3 experiments/study/stream_h1.py STREAM_RESULTS H1_RESULTS

STREAM_RESULTS is hopper-stream.toml's results folder (COBiMO at the uniform mix),
H1_RESULTS hopper-stream-h1.toml's (D alone, COBiMO at real 0.9). Per run seed, each arm's
final score averaged over the learner seeds (only run seeds where both arms have every
learner seed count); the paired difference's mean and 95 % percentile bootstrap interval
over run seeds (10 000 resamples, seeded, as stream.py), and H1's verdict. Prints Markdown.
"""

import statistics
import sys
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq

from stream import bootstrap, mix

LEARNER_SEEDS = 3


def arm(row):
    if row.get("axis.variant") == "none":
        return "D alone"
    return "COBiMO " + mix(row)


def read(folder, scores):
    for r in pq.read_table(Path(folder) / "results.parquet").to_pylist():
        if r["status"] == "ok" and r["score"] is not None:
            scores[(r["seed"], arm(r))][r["axis.learner.seed"]] = r["score"]


def verdict(lo, hi):
    if lo > 0:
        return "holds"
    if hi < 0:
        return "fails"
    return "not resolved"


def print_table(scores, arms):
    """Each arm's final score per learner seed and their mean, one row per run seed."""
    print("Final score per learner seed (1000, 1001, 1002) and their mean, per run seed\n")
    print("| run seed | " + " | ".join(arms) + " |")
    print("| --- |" + " --- |" * len(arms))
    for s in sorted({s for s, _ in scores}):
        cells = []
        for a in arms:
            xs = [scores[(s, a)][k] for k in sorted(scores.get((s, a), {}))]
            mean = f" (mean {statistics.fmean(xs):.1f})" if len(xs) == LEARNER_SEEDS else ""
            cells.append((", ".join(f"{x:.1f}" for x in xs) or "–") + mean)
        print(f"| {s} | " + " | ".join(cells) + " |")


def compare(name, scores, a, b):
    """A − B per run seed between the arms' means over the learner seeds (run seeds where
    both have every learner seed), its bootstrap interval and H1's verdict, as one line."""
    seeds = sorted({s for s, _ in scores})
    both = [
        s
        for s in seeds
        if len(scores.get((s, a), {})) == LEARNER_SEEDS
        and len(scores.get((s, b), {})) == LEARNER_SEEDS
    ]
    if len(both) < 2:
        return f"{name}: {a} − {b}: {len(both)} complete run seeds, no interval"
    diffs = [
        statistics.fmean(scores[(s, a)].values()) - statistics.fmean(scores[(s, b)].values())
        for s in both
    ]
    lo, hi = bootstrap(diffs)
    return (
        f"{name}: {a} − {b}, averaged over the learner seeds per run seed: "
        f"{statistics.fmean(diffs):+.2f} [{lo:+.2f}, {hi:+.2f}] over {len(both)} run seeds "
        f"(per seed: {', '.join(f'{d:+.1f}' for d in diffs)}): {verdict(lo, hi)}"
    )


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    scores = defaultdict(dict)  # (run seed, arm) -> {learner seed: score}
    for folder in sys.argv[1:]:
        read(folder, scores)
    print_table(scores, ["D alone", "COBiMO uniform", "COBiMO real 0.9"])
    for name, a in [("H1s-a", "COBiMO uniform"), ("H1s-b", "COBiMO real 0.9")]:
        print("\n" + compare(name, scores, a, "D alone"))


if __name__ == "__main__":
    main()
