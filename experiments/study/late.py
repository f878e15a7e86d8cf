#!/usr/bin/env python3
"""Each run's mean over its evaluations at 60k-100k updates (its *late mean*), and paired
differences of it between arms.

    python3 experiments/study/late.py [STUDY_RESULTS]
    python3 experiments/study/late.py STUDY_RESULTS --grid FOLDER --compare NAME A B [...]

The first form looks again at the study's 100k-update TD3+BC verdicts on the medium maze:
after the fact, described, not verdicts (those are on final scores, as fixed before each
grid). The second gives the comparisons a grid fixed on late means beforehand (each
`--compare` names the hypothesis and the arms A and B, labelled as curves.py labels them;
the runs are FOLDER's), with H1's rule as the verdict.

STUDY_RESULTS (default experiments/results/study) holds the grids' results folders. A
run's evaluations come from its runs/<run_id>/metrics.jsonl in any of them, else from the
per-seed scores of the curves.md of a folder that holds the run (curves.py's, to 0.1:
each cell's scores in the order of that folder's seeds of the row's label). Per
comparison: the final scores' mean difference (from results.parquet), the late means'
with its 95 % percentile bootstrap interval (stream.py's) over the seeds both arms have,
and how many seeds lie above zero. Prints Markdown. Needs pyarrow.
"""

import json
import statistics
import sys
from pathlib import Path

import pyarrow.parquet as pq

from diagnostics import label_of
from stream import bootstrap
from stream_h1 import verdict

LATE_STEPS = range(60_000, 100_001, 10_000)

# (hypothesis, results folder, arm A, arm B): A − B, labels as curves.py prints them.
COMPARISONS = [
    ("H6a", "values", "cobimo", "none"),
    ("H6c", "budget-why", "cobimo, simulator rewards", "cobimo"),
    ("H6d", "budget-why", "cobimo, real 0.9", "cobimo"),
    ("H6e", "budget-why", "cobimo, simulator rewards", "none"),
    ("H6f", "budget-why", "cobimo, real 0.9", "none"),
    ("H8a", "clone-data", "cobimo, clone data", "cobimo"),
    ("H8b", "clone-data", "cobimo, clone data", "none"),
    ("H9a", "latent-wide", "cobimo, latent clip 10.0", "cobimo"),
    ("H9b", "latent-wide", "cobimo, latent clip 10.0", "none"),
    ("H10a", "actor-data", "cobimo, actor data", "cobimo"),
    ("H10b", "actor-data", "cobimo, actor data", "none"),
    ("H11a", "actor-batch", "cobimo, actor batch data", "cobimo"),
    ("H11b", "actor-batch", "cobimo, actor batch data", "none"),
    ("H11c", "actor-batch", "cobimo, actor batch data", "cobimo, actor data"),
    ("H12a", "sim-successors", "cobimo, simulator rewards, simulator successors", "none"),
    ("H12b", "sim-successors", "cobimo, simulator rewards, simulator successors",
     "cobimo, simulator rewards"),
    ("H13a", "forward-sim", "cobimo, simulator rewards, simulator forward dynamics", "none"),
    ("H13b", "forward-sim", "cobimo, simulator rewards, simulator forward dynamics",
     "cobimo, simulator rewards"),
    ("H14a", "forward-only-sim", "forward-only, simulator rewards, simulator forward dynamics",
     "none"),
    ("H14b", "forward-only-sim", "forward-only, simulator rewards, simulator forward dynamics",
     "forward-only, simulator rewards"),
    ("H14c", "forward-only-sim", "forward-only, simulator rewards", "cobimo, simulator rewards"),
    ("H15a", "data-rows", "forward-only, data rows", "none"),
    ("H15b", "data-rows", "forward-only, simulator rewards, simulator forward dynamics",
     "forward-only, data rows"),
]


def ok_runs(folder):
    parquet = Path(folder) / "results.parquet"
    if not parquet.exists():
        return []
    return [r for r in pq.read_table(parquet).to_pylist() if r["status"] == "ok"]


def from_curves(folder):
    """{run_id: {step: score}} from a folder's curves.md, where a row's cells hold one
    score per seed of its label in the folder."""
    curves, runs = Path(folder) / "curves.md", ok_runs(folder)
    if not curves.exists():
        return {}
    lines = curves.read_text().splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    found = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        if not line.startswith("|") or len(cells) != len(head):
            break  # the first table ends here
        of_label = sorted((r for r in runs if label_of(r) == cells[0]), key=lambda r: r["seed"])
        for name, cell in zip(head[1:], cells[1:]):
            per_seed = cell.partition("(")[2].rstrip(")").split(", ")
            if len(per_seed) != len(of_label):
                continue
            for r, x in zip(of_label, per_seed):
                found.setdefault(r["run_id"], {})[int(name.split()[1])] = float(x)
    return found


def curves_by_run(root):
    """Every run's evaluations under `root`: metrics files first, then curves.md."""
    found = {}
    for folder in sorted(Path(root).iterdir()):
        for run_id, curve in from_curves(folder).items():
            found.setdefault(run_id, curve)
    for path in sorted(Path(root).glob("*/runs/*/metrics.jsonl")):
        with open(path) as f:
            lines = [json.loads(line) for line in f]
        found[path.parent.name] = {
            m["step"]: m["eval_score"] for m in lines if m.get("eval_score") is not None
        }
    return found


def late_mean(curve):
    xs = [curve.get(s) for s in LATE_STEPS] if curve else [None]
    return statistics.fmean(xs) if None not in xs else None


def interval(diffs):
    if len(diffs) < 2:
        return "–", None
    lo, hi = bootstrap(diffs)
    return f"{statistics.fmean(diffs):+.1f} [{lo:+.1f}, {hi:+.1f}]", (lo, hi)


def compare(root, curves, folder, a, b):
    """A − B over the seeds of FOLDER's runs both arms have: the final scores' mean and
    interval, the late means' interval and its bounds, per seed, and seeds above zero."""
    by = {}
    for r in ok_runs(root / folder):
        by.setdefault(label_of(r), {})[r["seed"]] = r
    arm_a, arm_b = by.get(a, {}), by.get(b, {})
    seeds = sorted(arm_a.keys() & arm_b.keys())
    final = [arm_a[s]["score"] - arm_b[s]["score"] for s in seeds]
    late = [
        (la - lb)
        for s in seeds
        if (la := late_mean(curves.get(arm_a[s]["run_id"]))) is not None
        and (lb := late_mean(curves.get(arm_b[s]["run_id"]))) is not None
    ]
    cell, bounds = interval(late)
    return {
        "final": f"{statistics.fmean(final):+.1f}" if final else "–",
        "final_interval": interval(final)[0],
        "late": cell,
        "bounds": bounds,
        "per_seed": ", ".join(f"{d:+.1f}" for d in late),
        "above": f"{sum(d > 0 for d in late)} of {len(late)}",
    }


def main():
    args = sys.argv[1:]
    given = args and not args[0].startswith("--")
    root = Path(args.pop(0) if given else "experiments/results/study")
    curves = curves_by_run(root)
    if not args:
        print("| hypothesis | A − B | final score, mean | mean at 60k–100k [95 % CI] | "
              "per seed | seeds above 0 |")
        print("| --- | --- | --- | --- | --- | --- |")
        for name, folder, a, b in COMPARISONS:
            c = compare(root, curves, folder, a, b)
            print(f"| {name} | {a} − {b} | {c['final']} | {c['late']} | {c['per_seed']} | "
                  f"{c['above']} |")
        return
    flags = args[2::4]
    if len(args) < 6 or args[0] != "--grid" or (len(args) - 2) % 4 or set(flags) != {"--compare"}:
        sys.exit(__doc__)
    folder, pairs = args[1], [args[i + 1:i + 4] for i in range(2, len(args), 4)]
    print("| hypothesis | A − B | mean at 60k–100k [95 % CI] | per seed | seeds above 0 | "
          "verdict | final score [95 % CI] |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, a, b in pairs:
        c = compare(root, curves, folder, a, b)
        v = f"**{verdict(*c['bounds'])}**" if c["bounds"] else "–"
        print(f"| {name} | {a} − {b} | {c['late']} | {c['per_seed']} | {c['above']} | {v} | "
              f"{c['final_interval']} |")


if __name__ == "__main__":
    main()
