#!/usr/bin/env bash
# The whole study of docs/results.md on one machine: the five sweeps in their fixed order,
# rollout fidelity on the three mazes, the reports and the diagnostics, into
# experiments/results/study/ (about 2 h 50 min on 2 CPU cores: 1 h 57 min for the first grid,
# 51 min for the large maze).
#
#   bash scripts/study.sh [STORE]      # STORE defaults to artifacts/
set -euo pipefail
cd "$(dirname "$0")/.."
store="${1:-artifacts}"
out=experiments/results/study
cargo build --release -q -p cobimo
bin=target/release/cobimo
for s in variants real-ratio iql large large-iql bcq; do
  "$bin" --store "$store" sweep "experiments/study/$s.toml" --jobs 2 --out "$out/$s" || true
  "$bin" --store "$store" report "experiments/study/$s.toml" --out "$out/$s"
done
for task in pointmaze-umaze pointmaze-medium pointmaze-large; do
  "$bin" --store "$store" fidelity experiments/study/base.toml --set "data.collect.env=$task" \
    --seed 0 --starts 500 --horizon 10 --max-horizon 10 --out "$out/fidelity-$task"
done
python3 experiments/study/diagnostics.py "$store" "$out/variants" "$out/real-ratio" "$out/iql" \
  "$out/large" "$out/large-iql" "$out/bcq" \
  > "$out/diagnostics.md"
