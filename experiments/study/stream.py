#!/usr/bin/env python3
"""The learner-stream grid (hopper-stream.toml): S1 and S2 as fixed in the sweep file.

    python3 experiments/study/stream.py RESULTS_DIR

S1: per run seed and mix, the standard deviation (n − 1) of the final score over the learner
seeds (cells with every learner seed only), against 1.75 (half of hopper.toml's uniform − 0.5 gap). S2: per run seed, the
uniform − 0.5 difference of the scores averaged over the learner seeds; its mean and a 95 %
percentile bootstrap interval over run seeds (10 000 resamples, seeded). Prints Markdown.
Needs pyarrow (`cargo xtask setup` installs it).
"""

import random
import statistics
import sys
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq

GAP_HALF = 1.75


def mix(row):
    r = row.get("axis.learner.real_ratio")
    return "uniform" if r in (None, "-", "") else f"real {r}"


def bootstrap(xs, resamples=10_000, seed=0):
    rng = random.Random(seed)
    means = sorted(
        statistics.fmean(rng.choice(xs) for _ in xs) for _ in range(resamples)
    )
    return means[int(0.025 * resamples)], means[int(0.975 * resamples) - 1]


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    rows = pq.read_table(Path(sys.argv[1]) / "results.parquet").to_pylist()
    scores = defaultdict(dict)  # (run seed, mix) -> {learner seed: score}
    for r in rows:
        if r["status"] == "ok" and r["score"] is not None:
            scores[(r["seed"], mix(r))][r["axis.learner.seed"]] = r["score"]
    seeds = sorted({s for s, _ in scores})
    mixes = sorted({m for _, m in scores}, key=lambda m: (m != "uniform", m))
    print(f"{len(rows)} runs, {sum(len(v) for v in scores.values())} with a score\n")
    print("S1: the score over the learner seeds, per run seed\n")
    print("| run seed | " + " | ".join(f"{m}: scores | {m}: std" for m in mixes) + " |")
    print("| --- |" + " --- | --- |" * len(mixes))
    # A cell counts once it has every learner seed of the grid (a stopped sweep leaves some
    # short).
    full = max(len(v) for v in scores.values())
    stds = defaultdict(list)
    for s in seeds:
        cells = []
        for m in mixes:
            xs = [scores[(s, m)][k] for k in sorted(scores.get((s, m), {}))]
            sd = statistics.stdev(xs) if len(xs) == full else float("nan")
            if len(xs) == full:
                stds[m].append(sd)
            cells += [", ".join(f"{x:.1f}" for x in xs) or "–", f"{sd:.2f}"]
        print(f"| {s} | " + " | ".join(cells) + " |")
    for m in (m for m in mixes if stds[m]):
        held = sum(sd >= GAP_HALF for sd in stds[m])
        print(
            f"\n{m}: std over learner seeds {statistics.fmean(stds[m]):.2f} on average "
            f"(per run seed {min(stds[m]):.2f}–{max(stds[m]):.2f}); at least {GAP_HALF} on "
            f"{held} of {len(stds[m])} run seeds"
        )
    if "uniform" in mixes and len(mixes) == 2:
        other = mixes[1]
        diffs = [
            statistics.fmean(scores[(s, "uniform")].values())
            - statistics.fmean(scores[(s, other)].values())
            for s in seeds
            if len(scores.get((s, "uniform"), {})) == full
            and len(scores.get((s, other), {})) == full
        ]
        if not diffs:
            return
        lo, hi = bootstrap(diffs)
        print(
            f"\nS2: uniform − {other}, averaged over the learner seeds per run seed: "
            f"{statistics.fmean(diffs):+.2f} [{lo:+.2f}, {hi:+.2f}] over {len(diffs)} run "
            f"seeds (per seed: {', '.join(f'{d:+.1f}' for d in diffs)})"
        )


if __name__ == "__main__":
    main()
