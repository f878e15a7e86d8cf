#!/usr/bin/env python3
"""Why a study's scores are what they are: per task, the components every run shared and
what they put into the buffer, read from a sweep's results.parquet and the store's
manifests (nothing is recomputed).

    python3 experiments/study/diagnostics.py STORE RESULTS_DIR [RESULTS_DIR ...]

Prints a Markdown table per question: the dynamics ensembles (epochs to early stopping,
held-out MSE of the elites), the buffers against the data (mean reward, reconstruction
error of the kept candidates against all candidates), buffers given true rewards
(`rollout.rewards = "simulator"` or `"task"`) against their models' twins, and the final
score by variant.
Needs pyarrow (`cargo xtask setup` installs it).
"""

import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

import pyarrow.parquet as pq


def manifest(store, kind, key):
    path = Path(store) / kind / key / "manifest.json"
    return json.loads(path.read_text()) if path.exists() else None


def mean(xs):
    xs = [x for x in xs if x is not None]
    return statistics.fmean(xs) if xs else float("nan")


# The true-reward sources of `rollout.rewards`, as the manifests and tables name them.
WHO = {"simulator": "the simulator", "task": "the task"}


def twin_buffers(rows, task):
    """Per (sweep, task, seed), the buffer key of each reward source's COBiMO buffer: the
    same rollouts, priced by the models, the simulator or the task."""
    twins = defaultdict(dict)  # (sweep, task, seed) -> {source: buffer key}
    for r in rows:
        if r.get("axis.variant") == "cobimo" and r.get("key.buffer"):
            source = r.get("axis.rollout.rewards") or "model"
            twins[(r["sweep"], task(r), r["seed"])][source] = r["key.buffer"]
    return twins


def buffer_rewards(store, key):
    path = Path(store) / "buffer" / key / "buffer.parquet"
    return pq.read_table(path, columns=["rewards"]).column("rewards").to_pylist()


def goal_rewards(store, rows, task, source):
    """Where a sparse reward goes: per task, the share of buffer rows `source` pays
    (reward 1) and the models' mean reward on those rows and on the others, from each
    seed's two buffers of the same rollouts (the models' rewards and the source's)."""
    per_task = defaultdict(list)
    for (_, t, _), keys in sorted(twin_buffers(rows, task).items()):
        if {"model", source} - keys.keys():
            continue
        model, true = buffer_rewards(store, keys["model"]), buffer_rewards(store, keys[source])
        paid = [m for m, s in zip(model, true) if s == 1.0]
        unpaid = [m for m, s in zip(model, true) if s == 0.0]
        if len(paid) + len(unpaid) == len(true):
            per_task[t].append((len(paid) / len(true), mean(paid), mean(unpaid)))
    if not per_task:
        return
    print(f"\nWhere the goal's reward goes (sparse tasks: {WHO[source]} pays 0 or 1):\n")
    print(f"| task | buffers | rows {WHO[source]} pays | models' mean reward there "
          "| models' mean reward elsewhere |")
    print("| --- | --- | --- | --- | --- |")
    for t, v in sorted(per_task.items()):
        print(f"| {t} | {len(v)} | {100 * mean([x[0] for x in v]):.2f} % "
              f"| {mean([x[1] for x in v]):.3f} | {mean([x[2] for x in v]):.4f} |")


def task_against_simulator(store, rows, task):
    """How often the reward of the row's own next state (the task's) differs from that of
    the true successor (the simulator's), per task, over the seeds with both buffers."""
    per_task = defaultdict(list)
    for (_, t, _), keys in sorted(twin_buffers(rows, task).items()):
        if {"simulator", "task"} - keys.keys():
            continue
        sim, own = buffer_rewards(store, keys["simulator"]), buffer_rewards(store, keys["task"])
        per_task[t].append((
            mean([s != o for s, o in zip(sim, own)]),
            mean([s > o for s, o in zip(sim, own)]),
            mean([s < o for s, o in zip(sim, own)]),
        ))
    if not per_task:
        return
    print("\nThe task's rewards against the simulator's (the same rows; share of rows):\n")
    print("| task | buffers | rewards differ | only the simulator pays | only the task pays |")
    print("| --- | --- | --- | --- | --- |")
    for t, v in sorted(per_task.items()):
        print(f"| {t} | {len(v)} | " + " | ".join(
            f"{100 * mean([x[i] for x in v]):.2f} %" for i in range(3)) + " |")


def metrics_path(out, r, store=None):
    """A run's learner metrics: its folder in the results RESULTS_DIR/runs/<run_id>/, else
    the same run's folder in another results folder beside it (a run id names its whole
    config, so a grid that kept another grid's runs finds their committed metrics there),
    else its policy's in STORE (as `cobimo report` reads them)."""
    path = Path(out) / "runs" / r["run_id"] / "metrics.jsonl"
    if not path.exists():
        elsewhere = sorted(Path(out).parent.glob(f"*/runs/{r['run_id']}/metrics.jsonl"))
        if elsewhere:
            return elsewhere[0]
    if not path.exists() and store is not None and r.get("key.policy"):
        path = Path(store) / "policy" / r["key.policy"] / "metrics.jsonl"
    return path


def read_metrics(out, r, store=None):
    """A run's learner metrics lines (metrics_path's), or None where neither its results
    folder nor STORE holds them (a run kept from another grid's log whose policy is in
    another store); each such run is named on stderr."""
    path = metrics_path(out, r, store)
    if not path.exists():
        print(f"left out: run {r['run_id']} ({label_of(r)}, seed {r['seed']}): no metrics "
              f"at {path}", file=sys.stderr)
        return None
    with open(path) as f:
        return [json.loads(line) for line in f]


def label_of(r, mix=True):
    """A run's variant with the settings that make their own report column (its buffer's
    alone without `mix`: the learner's real fraction and the rows its actor covers do not
    change the buffer). The report's COLUMN_AXES in Rust make the same names; the test
    `the_study_scripts_label_runs_as_the_report_heads_them` (tests/cli_sweep.rs) holds
    the two together. Needs the run's variant axis: a grid point without one is "?"."""
    label = r.get("axis.variant") or "?"
    if r.get("axis.rollout.source") not in (None, "-", "rollouts"):
        label += f", {r['axis.rollout.source']} rows"
    if r.get("axis.rollout.rewards") not in (None, "-", "model"):
        label += f", {r['axis.rollout.rewards']} rewards"
    if r.get("axis.rollout.successors") not in (None, "-", "model"):
        label += f", {r['axis.rollout.successors']} successors"
    if r.get("axis.rollout.forward_dynamics") not in (None, "-", "model"):
        label += f", {r['axis.rollout.forward_dynamics']} forward dynamics"
    if mix and r.get("axis.learner.real_ratio") not in (None, "-"):
        label += f", real {r['axis.learner.real_ratio']}"
    if mix and r.get("axis.learner.td3bc.clone_rows") not in (None, "-", "all"):
        label += f", clone {r['axis.learner.td3bc.clone_rows']}"
    if mix and r.get("axis.learner.td3bc.actor_rows") not in (None, "-", "all"):
        label += f", actor {r['axis.learner.td3bc.actor_rows']}"
    if mix and r.get("axis.learner.td3bc.actor_batch") not in (None, "-", "shared"):
        label += f", actor batch {r['axis.learner.td3bc.actor_batch']}"
    if r.get("axis.cvae.latent_clip") not in (None, "-", "0.5"):
        label += f", latent clip {r['axis.cvae.latent_clip']}"
    if r.get("axis.cvae.iterations") not in (None, "-"):
        label += f", CVAE {r['axis.cvae.iterations']} steps"
    return label


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    store, dirs = sys.argv[1], sys.argv[2:]
    rows = []
    for d in dirs:
        for r in pq.read_table(Path(d) / "results.parquet").to_pylist():
            r["sweep"] = Path(d).name
            rows.append(r)
    rows = [r for r in rows if r["status"] == "ok"]
    # The maze sweeps name their task on an axis or fix it in [set] (then the dataset's
    # manifest names it); the hopper sweeps' base config is hopper.
    def task(r):
        if r.get("axis.data.collect.env"):
            return r["axis.data.collect.env"]
        if r["sweep"].startswith("hopper"):
            return "hopper-medium"
        m = manifest(store, "dataset", r.get("key.dataset"))
        return (m or {}).get("metrics", {}).get("env", "base")

    # Dynamics: one forward and one backward ensemble per (task, seed).
    dyn = defaultdict(lambda: defaultdict(list))
    seen = set()
    for r in rows:
        for direction in ("forward", "backward"):
            key = r.get(f"key.dynamics_{direction}")
            if not key or key in seen:
                continue
            seen.add(key)
            m = manifest(store, "dynamics", key)
            if m is None:
                continue
            met = m["metrics"]
            elite_mse = [met["best_holdout_mse"][i] for i in met["elites"]]
            dyn[task(r)][direction].append((met["epochs"], mean(elite_mse)))
    print("## Dynamics ensembles (per seed: epochs to early stopping, elites' held-out MSE)\n")
    print("| task | direction | ensembles | epochs (mean, range) | elites' held-out MSE (mean) |")
    print("| --- | --- | --- | --- | --- |")
    for t in sorted(dyn):
        for direction in ("forward", "backward"):
            v = dyn[t][direction]
            if v:
                ep = [e for e, _ in v]
                print(f"| {t} | {direction} | {len(v)} | {mean(ep):.0f} ({min(ep)}–{max(ep)}) "
                      f"| {mean([x for _, x in v]):.5f} |")

    # Buffers against their data: rewards and the selection's effect on reconstruction.
    buf = defaultdict(lambda: defaultdict(list))
    relabelled = defaultdict(list)
    data_reward = defaultdict(dict)
    seen = set()
    for r in rows:
        key = r.get("key.buffer")
        variant = label_of(r, mix=False)
        if not key or key in seen:
            continue
        seen.add(key)
        m = manifest(store, "buffer", key)
        if m is None:
            continue
        true = [(s, m["metrics"].get(f"{s}_rewards")) for s in WHO]
        true = [(s, x) for s, x in true if x]
        if true:
            # The rollout's statistics are the models' (the rewards are replaced after
            # it): this buffer's rollouts are its model-reward twin's, listed there.
            relabelled[(task(r), true[0][0])].append(true[0][1])
            continue
        st = m["metrics"]["stats"]
        for direction in ("forward", "backward"):
            s = st.get(direction, {})
            if s.get("transitions", 0) > 0:
                buf[(task(r), variant)][direction].append(
                    (s["reward_mean"], s["recon_error_chosen"], s["recon_error_all"]))
        dkey = r.get("key.dataset")
        data = Path(store) / "dataset" / str(dkey) / "data.parquet"
        if dkey and r["seed"] not in data_reward[task(r)] and data.exists():
            rewards = pq.read_table(data, columns=["rewards"]).column("rewards").to_pylist()
            data_reward[task(r)][r["seed"]] = mean(rewards)
    print("\n## Buffers against the data (means over seeds)\n")
    print("| task | variant | data's mean reward | direction | buffer's mean reward "
          "| recon. error kept | recon. error all candidates |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for (t, variant) in sorted(buf):
        dr = mean(list(data_reward[t].values()))
        for direction, v in sorted(buf[(t, variant)].items()):
            print(f"| {t} | {variant} | {dr:.4f} | {direction} | {mean([x[0] for x in v]):.4f} "
                  f"| {mean([x[1] for x in v]):.4f} | {mean([x[2] for x in v]):.4f} |")

    for source, who in WHO.items():
        found = {t: v for (t, s), v in relabelled.items() if s == source}
        if not found:
            continue
        print(f"\n## {who[0].upper() + who[1:]}'s rewards against the models' (buffers "
              f"relabelled by `rollout.rewards = \"{source}\"`, means over seeds)\n")
        print("| task | buffers | rows relabelled | rows kept | models' mean reward "
              f"| {who}'s mean reward | mean change per row |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for t, v in sorted(found.items()):
            print(f"| {t} | {len(v)} | {mean([x['relabelled'] for x in v]):.0f} "
                  f"| {mean([x['kept'] for x in v]):.0f} | {mean([x['mean_before'] for x in v]):.4f} "
                  f"| {mean([x['mean_after'] for x in v]):.4f} "
                  f"| {mean([x['mean_abs_change'] for x in v]):.4f} |")
        goal_rewards(store, rows, task, source)
    task_against_simulator(store, rows, task)

    # Scores and wall time by task and variant (learner settings as columns of the label).
    scores = defaultdict(list)
    for r in rows:
        scores[(r["sweep"], task(r), label_of(r))].append(
            (r["score"], r["wall_s"], r.get("seconds.policy")))
    print("\n## Final score and compute per run\n")
    print("| sweep | task | variant | runs | mean score | mean wall (s) | mean learner stage (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for (sweep, t, label), v in sorted(scores.items()):
        print(f"| {sweep} | {t} | {label} | {len(v)} | {mean([x[0] for x in v]):.1f} "
              f"| {mean([x[1] for x in v]):.0f} | {mean([x[2] for x in v]):.0f} |")


if __name__ == "__main__":
    main()
