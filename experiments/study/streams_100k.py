#!/usr/bin/env python3
"""The learner's stream at 100k updates on the medium maze (streams-100k.toml): H16a-H16c
as fixed in the sweep file, and the same differences, described, on each run's late mean.

    python3 experiments/study/streams_100k.py RESULTS

Per run seed, arm (D alone; D's own rows, forward-only) and learner stream (the run
seed's own; learner seed 1000): the final score, and the mean of the run's evaluations at
60k-100k (late.py's, from the results folders beside RESULTS; a run with any of the five
missing has none). Each difference's mean over the run seeds both sides
have, its 95 % percentile bootstrap interval (stream.py's) and, for final scores, H1's
verdict. Prints Markdown. Needs pyarrow (`cargo xtask setup` installs it).
"""

import statistics
import sys
from pathlib import Path

import pyarrow.parquet as pq

from late import curves_by_run, late_mean
from stream import bootstrap
from stream_h1 import verdict

ARMS = ["D alone", "D's own rows"]
STREAMS = ["own", 1000]
def arm_of(r):
    if r.get("axis.variant") == "none":
        return ARMS[0]
    if r.get("axis.variant") == "forward-only" and r.get("axis.rollout.source") == "data":
        return ARMS[1]
    return None


def stream_of(r):
    s = r.get("axis.learner.seed")
    return "own" if s in (None, "-") else int(s)


def read(out):
    """{"final": {(run seed, arm, stream): score}, "late": {...: late mean}}."""
    curves = curves_by_run(Path(out).parent)
    values = {"final": {}, "late": {}}
    for r in pq.read_table(Path(out) / "results.parquet").to_pylist():
        arm = arm_of(r)
        if arm is None or r["status"] != "ok" or r["score"] is None:
            continue
        cell = (r["seed"], arm, stream_of(r))
        values["final"][cell] = r["score"]
        late = late_mean(curves.get(r["run_id"]))
        if late is not None:
            values["late"][cell] = late
    return values


def side(values, arm, streams):
    """A run seed's value of `arm` averaged over `streams`, None unless it has them all."""
    def at(seed):
        xs = [values.get((seed, arm, s)) for s in streams]
        return statistics.fmean(xs) if None not in xs else None
    return at


COMPARISONS = [
    ("H16a (A/A)", "D alone, learner seed 1000 − D alone, own stream",
     (ARMS[0], [1000]), (ARMS[0], ["own"])),
    ("H16b", "D's own rows − D alone, both learner seed 1000",
     (ARMS[1], [1000]), (ARMS[0], [1000])),
    ("H16c", "D's own rows − D alone, both streams averaged per run seed",
     (ARMS[1], STREAMS), (ARMS[0], STREAMS)),
    ("H15a (for reference)", "D's own rows − D alone, both own stream",
     (ARMS[1], ["own"]), (ARMS[0], ["own"])),
]


def compare(values, a, b, with_verdict):
    fa, fb = side(values, *a), side(values, *b)
    seeds = sorted({s for s, _, _ in values})
    diffs = [fa(s) - fb(s) for s in seeds if fa(s) is not None and fb(s) is not None]
    if len(diffs) < 2:
        return f"{len(diffs)} run seeds", "–", "–"
    lo, hi = bootstrap(diffs)
    cell = f"{statistics.fmean(diffs):+.1f} [{lo:+.1f}, {hi:+.1f}]"
    per_seed = ", ".join(f"{d:+.1f}" for d in diffs)
    return cell, per_seed, (f"**{verdict(lo, hi)}**" if with_verdict else "described")


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    values = read(sys.argv[1])
    print("Final score per run seed (mean of the evaluations at 60k-100k in brackets)\n")
    cols = [(a, s) for a in ARMS for s in STREAMS]
    print("| run seed | " + " | ".join(f"{a}, {'own stream' if s == 'own' else f'learner seed {s}'}"
                                        for a, s in cols) + " |")
    print("| --- |" + " --- |" * len(cols))
    for seed in sorted({s for s, _, _ in values["final"]}):
        cells = []
        for a, s in cols:
            f, late = values["final"].get((seed, a, s)), values["late"].get((seed, a, s))
            cells.append("–" if f is None else f"{f:.1f}" + ("" if late is None else f" ({late:.1f})"))
        print(f"| {seed} | " + " | ".join(cells) + " |")
    print("\n| hypothesis | A − B | statistic | mean [95 % CI] | per run seed | verdict |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, what, a, b in COMPARISONS:
        for stat, label in (("final", "final score"), ("late", "mean at 60k-100k")):
            cell, per_seed, v = compare(values[stat], a, b, stat == "final")
            print(f"| {name} | {what} | {label} | {cell} | {per_seed} | {v} |")


if __name__ == "__main__":
    main()
