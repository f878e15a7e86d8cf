#!/usr/bin/env python3
"""A sweep's final policies scored again on more episodes, and each variant's paired
difference from D alone (variant none) on those scores with H1's rule.

    python3 experiments/study/rescore.py COBIMO STORE RESULTS_DIR [EPISODES [SEED]]

COBIMO is the cobimo binary, STORE the store the sweep ran in, RESULTS_DIR its results
folder (results.parquet gives each run's variant, seed, score and policy key). Each policy
is scored by `cobimo eval KEY --episodes EPISODES --seed SEED` (defaults 500 and
5000000: resets that no training evaluation uses, whose seeds are below 1000000 + its
episodes). The interval is stream.py's bootstrap. Prints Markdown.
"""

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq

from diagnostics import label_of
from paired import describe


def main():
    if len(sys.argv) not in (4, 5, 6):
        sys.exit(__doc__)
    cobimo, store, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    episodes = int(sys.argv[4]) if len(sys.argv) > 4 else 500
    seed = int(sys.argv[5]) if len(sys.argv) > 5 else 5_000_000
    rows = [r for r in pq.read_table(out / "results.parquet").to_pylist() if r["status"] == "ok"]
    scores = {}  # (variant, seed) -> (score on the sweep's episodes, score on these)
    for r in sorted(rows, key=lambda r: (r["seed"], label_of(r))):
        e = subprocess.run(
            [cobimo, "--store", store, "eval", r["key.policy"], "--episodes", str(episodes),
             "--seed", str(seed), "--json", "--log-level", "error"],
            check=True, capture_output=True, text=True,
        )
        scores[(label_of(r), r["seed"])] = (r["score"], json.loads(e.stdout)["mean_score"])
    variants = sorted({v for v, _ in scores}, key=lambda v: (v == "none", v))
    seeds = sorted({s for _, s in scores})
    print(f"Final policies on {episodes} episodes (resets from {seed}), beside the sweep's score\n")
    print("| seed | " + " | ".join(f"{v}: sweep | {v}: {episodes} episodes" for v in variants) + " |")
    print("| --- |" + " --- | --- |" * len(variants))
    for s in seeds:
        cells = []
        for v in variants:
            a, b = scores.get((v, s), (None, None))
            cells += ["–", "–"] if a is None else [f"{a:.1f}", f"{b:.1f}"]
        print(f"| {s} | " + " | ".join(cells) + " |")
    print()
    for v in variants:
        if v == "none":
            continue
        both = [s for s in seeds if (v, s) in scores and ("none", s) in scores]
        for which, name in ((0, "the sweep's episodes"), (1, f"{episodes} episodes")):
            diffs = [scores[(v, s)][which] - scores[("none", s)][which] for s in both]
            if len(diffs) >= 2:
                print(describe(f"{v} − D alone on {name}", diffs))


if __name__ == "__main__":
    main()
