#!/usr/bin/env python3
"""The paired difference of two arms of a sweep: A − B per seed on the final score, its
mean and 95 % percentile bootstrap interval (stream.py's), and H1's verdict.

    python3 experiments/study/paired.py RESULTS_DIR "ARM A" "ARM B"

An arm is named as diagnostics.py labels runs: the variant, then ", <source> rewards" for
a true-reward source and ", real <x>" for a real fraction (e.g. "cobimo, task rewards",
"none"). Prints one Markdown line.
"""

import statistics
import sys
from pathlib import Path

import pyarrow.parquet as pq

from diagnostics import label_of
from stream import bootstrap
from stream_h1 import verdict


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    out, a, b = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
    scores = {}
    for r in pq.read_table(out / "results.parquet").to_pylist():
        if r["status"] == "ok" and r["score"] is not None:
            scores[(label_of(r), r["seed"])] = r["score"]
    seeds = sorted(s for (arm, s) in scores if arm == a and (b, s) in scores)
    if len(seeds) < 2:
        sys.exit(f"{out}: {len(seeds)} seeds with both '{a}' and '{b}'")
    print(describe(f"{a} − {b}", [scores[(a, s)] - scores[(b, s)] for s in seeds]))


def describe(name, diffs, digits=1):
    """One Markdown line: the paired differences' mean, interval, per-seed values (to
    `digits` decimals; the mean and interval to one more), verdict."""
    lo, hi = bootstrap(diffs)
    m = digits + 1
    return (
        f"- {name}: {statistics.fmean(diffs):+.{m}f} [{lo:+.{m}f}, {hi:+.{m}f}] over "
        f"{len(diffs)} seeds (per seed: {', '.join(f'{d:+.{digits}f}' for d in diffs)}): "
        f"{verdict(lo, hi)}"
    )


if __name__ == "__main__":
    main()
