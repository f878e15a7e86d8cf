#!/usr/bin/env python3
"""The learner's values and cloning error by the rows' origin (values.toml, H7a-H7d).

    python3 experiments/study/values.py RESULTS_DIR [STORE]

Reads RESULTS_DIR/results.parquet (each run's arm, as diagnostics.py labels it, and seed)
and each run's RESULTS_DIR/runs/<run_id>/metrics.jsonl, else its policy's in STORE (a run
in neither is left out and named on stderr):
TD3+BC's `q_pi_data`, `q_pi_model` (Q1(s, pi(s)) on the batch's D rows and B rows), `q1_*`
(Q1(s, a)) and `bc_*` (mean (pi(s) - a)^2), logged every 1000 updates on that update's
batch. A run's
figure for a metric is its mean over the lines of a window of steps; the hypotheses' window
is 51k-100k. Prints Markdown: each arm's figures in both halves of the run, the metrics per
10k block averaged over seeds, and the paired rows of H7a-H7d (stream.py's bootstrap, H1's
rule).
Needs pyarrow (`cargo xtask setup` installs it).
"""

import statistics
import sys
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq

from diagnostics import label_of, read_metrics
from paired import describe

METRICS = ["q_pi_data", "q_pi_model", "q1_data", "q1_model", "bc_data", "bc_model"]
HALVES = {"1k-50k": (1_000, 50_000), "51k-100k": (51_000, 100_000)}
WINDOW = "51k-100k"
ARMS = [
    "none", "cobimo", "cobimo, simulator rewards", "cobimo, clone data", "cobimo, actor data",
    "cobimo, actor batch data", "cobimo, latent clip 10.0",
    "cobimo, simulator rewards, simulator successors",
    "cobimo, simulator rewards, simulator forward dynamics",
    "forward-only, simulator rewards", "forward-only, simulator rewards, simulator forward dynamics",
    "forward-only, data rows", "forward-only, behaviour rows", "cobimo, CVAE 50000 steps",
    "forward-only, simulator rewards, simulator forward dynamics, CVAE 50000 steps",
    "forward-only, simulator rewards, CVAE 50000 steps",
    "cobimo, simulator rewards, simulator forward dynamics, CVAE 50000 steps",
    "cobimo, simulator rewards, CVAE 50000 steps",
]


def window_mean(lines, metric, lo, hi):
    values = [m[metric] for m in lines if lo <= m["step"] <= hi and metric in m]
    return statistics.fmean(values) if values else None


def main():
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    out, store = Path(sys.argv[1]), (sys.argv[2:] or [None])[0]
    lines = {}  # (arm, seed) -> metrics lines
    for r in pq.read_table(out / "results.parquet").to_pylist():
        if r["status"] != "ok":
            continue
        run = read_metrics(out, r, store)
        if run is not None:
            lines[(label_of(r), r["seed"])] = run
    arms = [a for a in ARMS if any(k[0] == a for k in lines)]
    seeds = sorted({s for (_, s) in lines})

    def figure(arm, seed, metric, window=WINDOW):
        run = lines.get((arm, seed))
        return None if run is None else window_mean(run, metric, *HALVES[window])

    print("Each arm's mean over its seeds of a run's mean in each half (per seed in brackets)\n")
    print("| arm | half | " + " | ".join(f"`{m}`" for m in METRICS) + " |")
    print("| --- | --- |" + " --- |" * len(METRICS))
    for arm in arms:
        for half in HALVES:
            cells = []
            for m in METRICS:
                per_seed = [figure(arm, s, m, half) for s in seeds]
                per_seed = [v for v in per_seed if v is not None]
                cells.append(
                    f"{statistics.fmean(per_seed):.3f} ({', '.join(f'{v:.2f}' for v in per_seed)})"
                    if per_seed else "–"
                )
            print(f"| {arm} | {half} | " + " | ".join(cells) + " |")

    print("\nMeans over seeds per 10k block of updates (lines at steps in (s − 10k, s])\n")
    blocks = list(range(10_000, 100_001, 10_000))
    print("| arm | metric | " + " | ".join(f"{b // 1000}k" for b in blocks) + " |")
    print("| --- | --- |" + " --- |" * len(blocks))
    for arm in arms:
        for m in ["q_pi_data", "q_pi_model", "bc_data", "bc_model"]:
            cells = []
            for b in blocks:
                per_seed = [
                    window_mean(lines[(arm, s)], m, b - 9_000, b)
                    for s in seeds if (arm, s) in lines
                ]
                per_seed = [v for v in per_seed if v is not None]
                cells.append(f"{statistics.fmean(per_seed):.2f}" if per_seed else "–")
            if any(c != "–" for c in cells):
                print(f"| {arm} | `{m}` | " + " | ".join(cells) + " |")

    within = [
        ("H7a", "cobimo"),
        ("H7d", "cobimo, simulator rewards"),
    ]
    found = []
    for name, arm in within:
        diffs = paired(seeds, lambda s: figure(arm, s, "q_pi_model"), lambda s: figure(arm, s, "q_pi_data"))
        if diffs:
            found.append(describe(f"{name}. {arm}: q_pi_model − q_pi_data", diffs))
    across = [("H7b", "q_pi_data", 1), ("H7c", "bc_data", 3)]
    for name, metric, digits in across:
        diffs = paired(seeds, lambda s: figure("cobimo", s, metric), lambda s: figure("none", s, metric))
        if diffs:
            found.append(describe(f"{name}. {metric}: cobimo − none", diffs, digits))
    # The heading only over differences there are: a grid whose kept runs have no metrics
    # here has none.
    if found:
        print(f"\nPaired differences over seeds, each run's mean at steps {WINDOW}\n")
        print("\n".join(found))

def paired(seeds, a, b):
    """a(s) − b(s) over the seeds where both exist."""
    both = [(a(s), b(s)) for s in seeds]
    return [x - y for x, y in both if x is not None and y is not None]


if __name__ == "__main__":
    main()
