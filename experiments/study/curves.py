#!/usr/bin/env python3
"""The evaluations during training of a sweep's runs, per variant: the mean normalised
score over seeds at each evaluation step, and each seed's score in brackets; then, where the
sweep has D alone (variant none), each variant's paired difference from it at each step:
the mean over the seeds both have and its 95 % percentile bootstrap interval (stream.py's).

    python3 experiments/study/curves.py RESULTS_DIR [STORE]

Reads RESULTS_DIR/results.parquet (the arm and seed of each run: its variant with its
reward source and real fraction, as diagnostics.py labels them; one task per sweep) and
each run's RESULTS_DIR/runs/<run_id>/metrics.jsonl, else its policy's in STORE (its
`eval_score` lines; a run in neither is left out and named on stderr). Prints Markdown.
Needs pyarrow (`cargo xtask setup` installs it).
"""

import statistics
import sys
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq

from diagnostics import label_of, read_metrics
from stream import bootstrap


def main():
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    out, store = Path(sys.argv[1]), (sys.argv[2:] or [None])[0]
    rows = pq.read_table(out / "results.parquet").to_pylist()
    scores = defaultdict(dict)  # (variant, step) -> {seed: score}
    order = []
    for row in sorted(rows, key=lambda r: r["seed"]):
        if row["status"] != "ok":
            continue
        variant, lines = label_of(row), read_metrics(out, row, store)
        if lines is None:
            continue
        if variant not in order:
            order.append(variant)
        for m in lines:
            if m.get("eval_score") is not None:
                scores[(variant, m["step"])][row["seed"]] = m["eval_score"]
    steps = sorted({s for (_, s) in scores})
    print("| variant | " + " | ".join(f"step {s}" for s in steps) + " |")
    print("| --- |" + " --- |" * len(steps))
    # The grids' column order first, then any other variant as it came.
    known = ["cobimo", "bimo", "forward-only", "backward-only", "mopo", "mobile", "combo", "none"]
    def rank(arm):
        variant = arm.split(",")[0]
        return (known.index(variant) if variant in known else len(known), arm)

    order.sort(key=rank)
    for v in order:
        cells = []
        for s in steps:
            by_seed = scores.get((v, s), {})
            if not by_seed:
                cells.append("–")
                continue
            each = ", ".join(f"{by_seed[k]:.1f}" for k in sorted(by_seed))
            cells.append(f"{statistics.fmean(by_seed.values()):.1f} ({each})")
        print(f"| {v} | " + " | ".join(cells) + " |")
    if "none" in order and len(order) > 1:
        print_differences(scores, [v for v in order if v != "none"], steps)


def print_differences(scores, variants, steps):
    """Each variant − D alone at each step, paired by seed."""
    print("\nPaired difference from D alone (mean [95 % interval])\n")
    print("| variant − D alone | " + " | ".join(f"step {s}" for s in steps) + " |")
    print("| --- |" + " --- |" * len(steps))
    for v in variants:
        cells = []
        for s in steps:
            a, b = scores.get((v, s), {}), scores.get(("none", s), {})
            diffs = [a[k] - b[k] for k in sorted(a.keys() & b.keys())]
            if len(diffs) < 2:
                cells.append("–")
                continue
            lo, hi = bootstrap(diffs)
            cells.append(f"{statistics.fmean(diffs):+.1f} [{lo:+.1f}, {hi:+.1f}]")
        print(f"| {v} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
