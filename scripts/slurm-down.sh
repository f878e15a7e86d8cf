#!/usr/bin/env bash
# Stops the daemons scripts/slurm-up.sh started under DIR, by their pid files.
set -uo pipefail
dir=$(realpath -m "${1:?usage: slurm-down.sh DIR}")
for name in slurmd slurmctld munged; do
    pidfile="$dir/$name.pid"
    [ -f "$pidfile" ] || continue
    pid=$(cat "$pidfile")
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 40); do
        kill -0 "$pid" 2>/dev/null || break
        sleep 0.25
    done
    kill -9 "$pid" 2>/dev/null || true
    rm -f "$pidfile"
done
