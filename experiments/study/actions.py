#!/usr/bin/env python3
"""The buffer's actions against the data's: per buffer arm and seed of a sweep's COBiMO
runs (the models' rewards) and its runs on the behaviour policy's rollouts, how large the
actions of D and of its buffer B are, and how far the buffer's first action from a start
state (the forward CVAE's, or the behaviour policy's) lies from D's own action there.

    python3 experiments/study/actions.py STORE RESULTS_DIR

Reads RESULTS_DIR/results.parquet (each run's dataset and buffer keys) and the two tables
from the store. An arm is named by the settings that change its buffer (diagnostics.py's
`label_of` without the learner's). Columns: mean |a| over every action component; the
share of components with |a| > 0.9 (the maze's actions are bounded by 1); the mean over
components of (a_B − a_D) and of (a_B − a_D)² on the buffer's forward rows at offset 0,
whose state is the start state, D's row `origin`. Each arm but plain COBiMO then gets
its paired difference in B's mean |a| against COBiMO's, with H1's rule. Prints Markdown.
Needs pyarrow (`cargo xtask setup` installs it).
"""

import statistics
import sys
from pathlib import Path

import pyarrow.parquet as pq

from diagnostics import label_of
from paired import describe


def table(path, columns):
    return pq.read_table(path, columns=columns).to_pydict()


def components(actions):
    return [x for a in actions for x in a]


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    store, out = Path(sys.argv[1]), Path(sys.argv[2])
    runs = {}
    for r in pq.read_table(out / "results.parquet").to_pylist():
        cobimo = (r.get("axis.variant") == "cobimo"
                  and r.get("axis.rollout.rewards") in (None, "-", "model"))
        if r["status"] == "ok" and (cobimo or r.get("axis.rollout.source") == "behaviour"):
            runs.setdefault((label_of(r, mix=False), r["seed"]), r)
    print("| arm | seed | mean abs(a), D | mean abs(a), B | abs(a) > 0.9, D | abs(a) > 0.9, B "
          "| a_B − a_D at the start state | (a_B − a_D)² there |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    size_b = {}
    for (arm, seed), r in sorted(runs.items(), key=lambda x: (x[0][0] != "cobimo", x[0])):
        [d_file] = (store / "dataset" / r["key.dataset"]).glob("*.parquet")
        d = table(d_file, ["actions"])["actions"]
        b = table(store / "buffer" / r["key.buffer"] / "buffer.parquet",
                  ["actions", "direction", "offset", "origin"])
        a_d, a_b = components(d), components(b["actions"])
        starts = [i for i, (w, o) in enumerate(zip(b["direction"], b["offset"]))
                  if w == "forward" and o == 0]
        diffs = [x - y for i in starts for x, y in zip(b["actions"][i], d[b["origin"][i]])]
        share = lambda xs: sum(abs(x) > 0.9 for x in xs) / len(xs)
        size_b[(arm, seed)] = statistics.fmean(abs(x) for x in a_b)
        print(f"| {arm} | {seed} | {statistics.fmean(abs(x) for x in a_d):.3f} "
              f"| {size_b[(arm, seed)]:.3f} | {100 * share(a_d):.1f} % "
              f"| {100 * share(a_b):.1f} % | {statistics.fmean(diffs):+.3f} "
              f"| {statistics.fmean(x * x for x in diffs):.3f} |")
    # Each other arm against COBiMO, where the sweep has COBiMO's runs on the same seeds.
    paired = {}
    for arm in sorted({arm for arm, _ in size_b} - {"cobimo"}):
        seeds = sorted(s for a, s in size_b if a == arm and ("cobimo", s) in size_b)
        if len(seeds) >= 2:
            paired[arm] = [size_b[(arm, s)] - size_b[("cobimo", s)] for s in seeds]
    if paired:
        print()
    for arm, diffs in paired.items():
        print(describe(f"mean abs(a) of B, {arm} − cobimo", diffs, digits=3))

if __name__ == "__main__":
    main()
