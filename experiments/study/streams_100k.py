#!/usr/bin/env python3
"""The learner's stream at 100k updates on the medium maze (streams-100k.toml): H16a-H16c
as fixed in the sweep file, and the same differences, described, on each run's late mean.

    python3 experiments/study/streams_100k.py RESULTS [STORE]

Per run seed, arm (D alone; D's own rows, forward-only) and learner stream (the run
seed's own; learner seed 1000): the final score, and the mean of the run's evaluations at
60k-100k (its metrics.jsonl as diagnostics.py finds it; for a run kept without them, the
per-seed scores in the curves.md of the results folder it came from, printed to 0.1; a
run with any of the five missing has none). Each difference's mean over the run seeds both sides
have, its 95 % percentile bootstrap interval (stream.py's) and, for final scores, H1's
verdict. Prints Markdown. Needs pyarrow (`cargo xtask setup` installs it).
"""

import json
import statistics
import sys
from pathlib import Path

import pyarrow.parquet as pq

from diagnostics import label_of, metrics_path
from stream import bootstrap
from stream_h1 import verdict

ARMS = ["D alone", "D's own rows"]
STREAMS = ["own", 1000]
LATE_STEPS = range(60_000, 100_001, 10_000)


def arm_of(r):
    if r.get("axis.variant") == "none":
        return ARMS[0]
    if r.get("axis.variant") == "forward-only" and r.get("axis.rollout.source") == "data":
        return ARMS[1]
    return None


def stream_of(r):
    s = r.get("axis.learner.seed")
    return "own" if s in (None, "-") else int(s)


def late_mean(lines):
    at = {m["step"]: m["eval_score"] for m in lines if m.get("eval_score") is not None}
    xs = [at.get(s) for s in LATE_STEPS]
    return statistics.fmean(xs) if None not in xs else None


def late_from_curves(out, r):
    """The late mean of a kept run from the curves.md beside the results folder that holds
    it: curves.py's row of its label, each cell's per-seed scores in the order of that
    folder's seeds of the label."""
    for folder in sorted(Path(out).parent.iterdir()):
        curves, parquet = folder / "curves.md", folder / "results.parquet"
        if folder == Path(out) or not (curves.exists() and parquet.exists()):
            continue
        rows = [x for x in pq.read_table(parquet).to_pylist() if x["status"] == "ok"]
        if r["run_id"] not in {x["run_id"] for x in rows}:
            continue
        label = label_of(r)
        seeds = sorted(x["seed"] for x in rows if label_of(x) == label)
        lines = curves.read_text().splitlines()
        head = [c.strip() for c in lines[0].strip("|").split("|")]
        for line in lines:
            cells = [c.strip() for c in line.strip("|").split("|")]
            if cells[0] != label:
                continue
            at = {}
            for name, cell in zip(head[1:], cells[1:]):
                per_seed = cell.partition("(")[2].rstrip(")").split(", ")
                if len(per_seed) == len(seeds) and "–" not in per_seed:
                    at[int(name.split()[1])] = float(per_seed[seeds.index(r["seed"])])
            xs = [at.get(s) for s in LATE_STEPS]
            return statistics.fmean(xs) if None not in xs else None
    return None


def read(out, store):
    """{"final": {(run seed, arm, stream): score}, "late": {...: late mean}}."""
    values = {"final": {}, "late": {}}
    for r in pq.read_table(out / "results.parquet").to_pylist():
        arm = arm_of(r)
        if arm is None or r["status"] != "ok" or r["score"] is None:
            continue
        cell = (r["seed"], arm, stream_of(r))
        values["final"][cell] = r["score"]
        path = metrics_path(out, r, store)
        if path.exists():
            with open(path) as f:
                late = late_mean([json.loads(line) for line in f])
        else:
            late = late_from_curves(out, r)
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
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    out, store = Path(sys.argv[1]), (sys.argv[2:] or [None])[0]
    values = read(out, store)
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
