#!/usr/bin/env bash
# The GPU run of issue 10, in one script that fits the GPU machine's 10-minute call:
#   1. `cobimo bench --device cuda:0` (every stage's throughput on the GPU),
#   2. the PyTorch reference of the same workloads on the same GPU (bench/torch_reference.py),
#   3. a paper-scale hopper-sized run (1M synthetic rows, paper hyper-parameters, capped
#      stages: experiments/device/hopper-synthetic.toml) with its per-stage rates,
# then a summary table. Figures go to OUT (JSON), the summary to stdout.
#
# Usage: scripts/device-bench.sh [BINARY] [OUT]
#   BINARY  a `--features cuda` build, or its .gz (default target/cuda/cobimo-cuda.gz, what
#           `cargo xtask check-cuda` writes: stripped and gzipped, 17 MiB, since the GPU
#           machine takes 64 MiB with the checkout); OUT defaults to target/device-bench.
# The GPU machine has no Rust toolchain: send the binary with the checkout and run this from
# the repository root. The CUDA libraries the binary links (cudart, cublas,
# cublasLt, curand, nvrtc, all CUDA 13) are found in the Python packages PyTorch installed
# there, or in COBIMO_CUDA_LIBS (a ':'-separated list) if set. DEVICE overrides cuda:0
# (`DEVICE=cpu` tries the script here); QUICK=1 shrinks every stage to a trial of the script
# itself (1 repeat, 20k rows, a few hundred steps per stage: figures not meaningful).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-target/cuda/cobimo-cuda.gz}
OUT=${2:-target/device-bench}
DEVICE=${DEVICE:-cuda:0}
SCALE_ROWS=${SCALE_ROWS:-1000000}
REPEATS=5
RUN_SETS=()
if [ -n "${QUICK:-}" ]; then
    SCALE_ROWS=20000 REPEATS=1
    RUN_SETS=(--set dynamics.max_epochs=1 --set cvae.iterations=100 --set learner.steps=100
              --set learner.log_every=50)
fi
mkdir -p "$OUT" target/device-run
if [[ "$BIN" == *.gz ]]; then
    gunzip -c "$BIN" > target/device-run/cobimo
    chmod +x target/device-run/cobimo
    BIN=target/device-run/cobimo
fi
[ -x "$BIN" ] || { echo "device-bench: no binary at $BIN (cargo xtask check-cuda builds one)" >&2; exit 2; }

# The CUDA 13 libraries from the NVIDIA wheels PyTorch depends on (nvidia/cu13/lib), unless given.
if [ -z "${COBIMO_CUDA_LIBS:-}" ]; then
    COBIMO_CUDA_LIBS=$(python3 - <<'EOF' 2>/dev/null || true
import glob, os, sys
dirs = []
for p in sys.path:
    for d in sorted(glob.glob(os.path.join(p, "nvidia", "*", "lib"))):
        if glob.glob(os.path.join(d, "lib*.so*")) and d not in dirs:
            dirs.append(d)
print(":".join(dirs))
EOF
)
fi
export LD_LIBRARY_PATH="${COBIMO_CUDA_LIBS}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
if ! "$BIN" --version >/dev/null 2>"$OUT/ld-error.txt"; then
    echo "device-bench: $BIN does not start:" >&2
    cat "$OUT/ld-error.txt" >&2
    echo "missing libraries: $(ldd "$BIN" | grep 'not found' | tr -s ' \t' ' ')" >&2
    exit 2
fi
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
echo "binary: $("$BIN" --version), device $DEVICE"

stage() { # name, seconds, command…: runs with a time limit, keeps going if it fails
    local name=$1 limit=$2
    shift 2
    echo "== $name (at most ${limit}s)"
    local t0=$SECONDS
    if timeout "$limit" "$@"; then
        echo "== $name: done in $((SECONDS - t0))s"
    else
        echo "== $name: FAILED or timed out (exit $?) after $((SECONDS - t0))s"
    fi
}

stage "cobimo bench on $DEVICE" 200 \
    "$BIN" --log-level warn bench --device "$DEVICE" --repeats "$REPEATS" --out "$OUT/cobimo.json"
TORCH_DEVICE=${DEVICE%%:*}
[ "$TORCH_DEVICE" = cuda ] && TORCH_DEVICE=$DEVICE
stage "PyTorch reference on $TORCH_DEVICE" 150 \
    python3 bench/torch_reference.py --device "$TORCH_DEVICE" --threads "$(nproc)" --repeats "$REPEATS" --out "$OUT/torch.json"
stage "synthetic hopper data ($SCALE_ROWS rows)" 60 \
    "$BIN" --log-level warn data synth --rows "$SCALE_ROWS" --out target/device-run/hopper-synthetic.parquet
rm -rf target/device-run/store
stage "paper-scale run on $DEVICE" 300 \
    "$BIN" --store target/device-run/store run experiments/device/hopper-synthetic.toml \
    --set "device=$DEVICE" "${RUN_SETS[@]}" --metrics "$OUT/run-metrics.json"

python3 - "$OUT" <<'EOF'
import json, os, sys
out = sys.argv[1]
def load(name):
    try:
        with open(os.path.join(out, name)) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None
ours = {f["name"]: f for f in load("cobimo.json") or []}
# Per workload the fastest of the reference's forms (NAME@FORM).
theirs = {}
for f in load("torch.json") or []:
    name = f["name"].removeprefix("torch/").split("@")[0]
    if name not in theirs or f["median"] > theirs[name]["median"]:
        theirs[name] = f
print(f"\n{'figure':<36} {'cobimo':>12} {'PyTorch':>12} {'ratio':>8}")
for name, f in ours.items():
    t = theirs.get(name)
    ratio = f"{f['median'] / t['median']:7.2f}x" if t else ""
    tv = f"{t['median']:12.1f}" if t else f"{'':>12}"
    print(f"{name:<36} {f['median']:12.1f} {tv} {ratio:>8}  {f['unit']}")
try:
    with open(os.path.join(out, "run-metrics.json")) as f:
        stages = [json.loads(line) for line in f if line.strip()]
except (OSError, ValueError):
    stages = []
if stages:
    print("\npaper-scale run: stage, seconds, rates")
    for s in stages:
        m = s.get("metrics") or {}
        rates = ", ".join(f"{k} {v:.1f}" for k, v in m.items()
                          if k.endswith("_per_s") and isinstance(v, (int, float)))
        print(f"  {s['stage']:<22} {s.get('wall_time_s', 0):8.1f} s  {rates}")
EOF
