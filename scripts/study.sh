#!/usr/bin/env bash
# The whole study of docs/results.md on one machine: the sweeps in their fixed order,
# rollout fidelity on the three mazes and hopper, the reports and the diagnostics, into
# experiments/results/study/ (on 2 CPU cores: 1 h 57 min for the first grid, 51 min for the
# large maze, about 1 h 45 min for BCQ on the U-maze, 1 h 3 min for hopper with TD3+BC (39 of
# them the behaviour run) and 62 min for hopper with CQL).
#
#   bash scripts/study.sh [STORE]      # STORE defaults to artifacts/
set -euo pipefail
cd "$(dirname "$0")/.."
store="${1:-artifacts}"
out=experiments/results/study
cargo xtask setup-mujoco
cargo build --release -q -p cobimo --features mujoco
bin=target/release/cobimo
for s in variants real-ratio iql large large-iql bcq bcq-medium hopper hopper-cql hopper-stream \
  hopper-stream-h1 methods methods-hopper methods-hopper-long sim-rewards sim-rewards-iql \
  maze-stream budget task-rewards budget-iql budget-why budget-iql-5 values clone-data latent-wide \
  actor-data actor-batch sim-successors forward-sim forward-only-sim data-rows streams-100k \
  behaviour-rows cvae-budget cvae-budget-sim cvae-budget-parts \
  cvae-budget-rewards; do
  # Six grids' other points are values.toml's runs (actor-batch's also actor-data's;
  # their headers say so), copied in here; forward-only-sim.toml keeps them through its
  # `reuse`. The scripts below read those runs' metrics from the store.
  case "$s" in clone-data | latent-wide | actor-data | sim-successors | forward-sim)
    mkdir -p "$out/$s"
    [ -e "$out/$s/results.jsonl" ] || cp "$out/values/results.jsonl" "$out/$s/" ;;
  actor-batch)
    mkdir -p "$out/$s"
    [ -e "$out/$s/results.jsonl" ] || cp "$out/actor-data/results.jsonl" "$out/$s/" ;;
  esac
  "$bin" --store "$store" sweep "experiments/study/$s.toml" --jobs 2 --results "$out/$s" || true
  # budget-why.toml's pairs in its hypotheses' direction (H6c, H6d).
  extra=()
  [ "$s" = budget-why ] && extra=(--compare 'cobimo, simulator rewards' COBiMO \
    --compare 'cobimo, real 0.9' COBiMO)
  [ "$s" = clone-data ] && extra=(--compare 'cobimo, clone data' COBiMO)       # H8a
  [ "$s" = latent-wide ] && extra=(--compare 'cobimo, latent clip 10.0' COBiMO)  # H9a
  [ "$s" = actor-data ] && extra=(--compare 'cobimo, actor data' COBiMO)       # H10a
  [ "$s" = actor-batch ] && extra=(--compare 'cobimo, actor batch data' COBiMO \
    --compare 'cobimo, actor batch data' 'cobimo, actor data')                   # H11a, H11c
  [ "$s" = sim-successors ] && extra=(--compare \
    'cobimo, simulator rewards, simulator successors' 'cobimo, simulator rewards') # H12b
  [ "$s" = forward-sim ] && extra=(--compare \
    'cobimo, simulator rewards, simulator forward dynamics' 'cobimo, simulator rewards' \
    --compare 'cobimo, simulator rewards, simulator forward dynamics' none)     # H13b, H13a
  [ "$s" = forward-only-sim ] && extra=(--compare \
    'forward-only, simulator rewards, simulator forward dynamics' none \
    --compare 'forward-only, simulator rewards, simulator forward dynamics' \
    'forward-only, simulator rewards' \
    --compare 'forward-only, simulator rewards' 'cobimo, simulator rewards')   # H14a-H14c
  [ "$s" = data-rows ] && extra=(--compare 'forward-only, data rows' none \
    --compare 'forward-only, simulator rewards, simulator forward dynamics' \
    'forward-only, data rows')                                                 # H15a, H15b
  "$bin" --store "$store" report "experiments/study/$s.toml" --results "$out/$s" \
    ${extra[@]+"${extra[@]}"}
done
for task in pointmaze-umaze pointmaze-medium pointmaze-large; do
  "$bin" --store "$store" fidelity experiments/study/base.toml --set "data.collect.env=$task" \
    --seed 0 --starts 500 --horizon 10 --max-horizon 10 --out "$out/fidelity-$task"
done
"$bin" --store "$store" fidelity experiments/study/hopper-base.toml \
  --seed 0 --starts 500 --horizon 10 --max-horizon 10 --out "$out/fidelity-hopper"
python3 experiments/study/diagnostics.py "$store" "$out/variants" "$out/real-ratio" "$out/iql" \
  "$out/large" "$out/large-iql" "$out/bcq" "$out/bcq-medium" "$out/hopper" "$out/hopper-cql" \
  > "$out/diagnostics.md"
python3 experiments/study/stream.py "$out/hopper-stream" > "$out/hopper-stream/stream.md"
python3 experiments/study/stream_h1.py "$out/hopper-stream" "$out/hopper-stream-h1" \
  > "$out/hopper-stream-h1/h1.md"
python3 experiments/study/curves.py "$out/methods-hopper-long" > "$out/methods-hopper-long/curves.md"
python3 experiments/study/diagnostics.py "$store" "$out/sim-rewards" > "$out/sim-rewards/diagnostics.md"
python3 experiments/study/stream_maze.py "$out/maze-stream" > "$out/maze-stream/stream.md"
python3 experiments/study/diagnostics.py "$store" "$out/budget-why" > "$out/budget-why/diagnostics.md"
for s in budget-why budget-iql-5 values; do
  python3 experiments/study/curves.py "$out/$s" > "$out/$s/curves.md"
done
python3 experiments/study/values.py "$out/values" > "$out/values/values.md"  # H7a-H7d
python3 experiments/study/actions.py "$store" "$out/values" > "$out/values/actions.md"
for s in clone-data latent-wide actor-data actor-batch sim-successors forward-sim \
  forward-only-sim data-rows behaviour-rows cvae-budget cvae-budget-sim \
  cvae-budget-parts cvae-budget-rewards; do  # H8-H22
  python3 experiments/study/curves.py "$out/$s" "$store" > "$out/$s/curves.md"
  python3 experiments/study/values.py "$out/$s" "$store" > "$out/$s/values.md"
done
python3 experiments/study/actions.py "$store" "$out/latent-wide" > "$out/latent-wide/actions.md"
python3 experiments/study/actions.py "$store" "$out/behaviour-rows" > "$out/behaviour-rows/actions.md"
for s in budget budget-iql; do
  python3 experiments/study/curves.py "$out/$s" > "$out/$s/curves.md"
  python3 experiments/study/rescore.py "$bin" "$store" "$out/$s" > "$out/$s/rescore.md"
  python3 experiments/study/diagnostics.py "$store" "$out/$s" > "$out/$s/diagnostics.md"
done
python3 experiments/study/diagnostics.py "$store" "$out/task-rewards" > "$out/task-rewards/diagnostics.md"
r="$out/task-rewards"
for pair in "cobimo, task rewards|cobimo, simulator rewards" "cobimo, task rewards|none" \
  "cobimo, task rewards|cobimo"; do
  python3 experiments/study/paired.py "$r" "${pair%%|*}" "${pair##*|}"
done > "$r/paired.md"
python3 experiments/study/late.py "$out" > "$out/late.md"  # the 100k verdicts on late means
python3 experiments/study/streams_100k.py "$out/streams-100k" > "$out/streams-100k/streams.md"  # H16
python3 experiments/study/late.py "$out" --grid behaviour-rows \
  --compare H17a 'forward-only, behaviour rows' 'forward-only, data rows' \
  --compare H17b 'forward-only, simulator rewards, simulator forward dynamics' \
  'forward-only, behaviour rows' \
  --compare H17c 'forward-only, behaviour rows' none > "$out/behaviour-rows/late.md"  # H17
# H18: where the forward CVAE's actions sit among the behaviour's (no learner runs)
cargo run --release -p cobimo-pipeline --example behaviour_modes -- --store "$store" \
  --config experiments/study/base.toml --set data.collect.env=pointmaze-medium \
  --seeds 0,1,2,3,4 --out "$out/behaviour-modes/modes.json" > "$out/behaviour-modes/modes.md"
# H19: COBiMO with 50k-step CVAEs (its sweep runs in the loop above)
python3 experiments/study/late.py "$out" --grid cvae-budget \
  --compare H19a 'cobimo, CVAE 50000 steps' none \
  --compare H19b 'cobimo, CVAE 50000 steps' cobimo > "$out/cvae-budget/late.md"
cargo run --release -p cobimo-pipeline --example behaviour_modes -- --store "$store" \
  --config experiments/study/base.toml --set data.collect.env=pointmaze-medium \
  --set cvae.iterations=50000 --seeds 0,1,2,3,4 \
  --out "$out/cvae-budget/modes.json" > "$out/cvae-budget/modes.md"
for it in 5000 50000; do  # the CVAEs' draws against D's actions (docs/sweeps.md)
  "$bin" --store "$store" fidelity experiments/study/base.toml --actions --starts 2000 --seed 0 \
    --set data.collect.env=pointmaze-medium --set "cvae.iterations=$it" \
    --out "$out/action-fit/cvae-$it"
done
python3 experiments/study/late.py "$out" --grid cvae-budget-sim \
  --compare H20a 'forward-only, simulator rewards, simulator forward dynamics, CVAE 50000 steps' \
  'forward-only, behaviour rows' \
  --compare H20b 'forward-only, simulator rewards, simulator forward dynamics, CVAE 50000 steps' \
  'forward-only, simulator rewards, simulator forward dynamics' > "$out/cvae-budget-sim/late.md"  # H20
python3 experiments/study/late.py "$out" --grid cvae-budget-parts \
  --compare H21a 'forward-only, simulator rewards, CVAE 50000 steps' \
  'forward-only, simulator rewards, simulator forward dynamics, CVAE 50000 steps' \
  --compare H21b 'cobimo, simulator rewards, simulator forward dynamics, CVAE 50000 steps' \
  'forward-only, simulator rewards, simulator forward dynamics, CVAE 50000 steps' \
  > "$out/cvae-budget-parts/late.md"  # H21
python3 experiments/study/late.py "$out" --grid cvae-budget-rewards \
  --compare H22a 'cobimo, simulator rewards, CVAE 50000 steps' 'cobimo, CVAE 50000 steps' \
  --compare H22b 'cobimo, simulator rewards, CVAE 50000 steps' \
  'forward-only, simulator rewards, CVAE 50000 steps' > "$out/cvae-budget-rewards/late.md"  # H22
