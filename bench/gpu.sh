#!/usr/bin/env bash
# The GPU figures of BENCHMARKS.md in one prepared run: `mintrl bench learner` for MT10 and MT50
# on CUDA, compiled (the learner's default there), compiled with CUDA graphs (`--compile-mode
# reduce-overhead`) and eager, with the task-grouped eager reference for MT10; the learner loop
# (default and CUDA-graph modes) too where eclipse-zenoh is installed.
#
#   bash bench/gpu.sh [OUT_DIR]          (default: $OUT, else /tmp/mintrl-gpu)
#
# Needs python3 with CUDA torch, numpy and msgpack (no project venv: the code runs from this
# checkout). Each result is one JSON file in OUT_DIR, stderr beside it, nvidia-smi's view in
# gpu.txt. About 8-10 minutes on an H100 (compiling included). Dry run on a CPU:
#   MINTRL_BENCH_DEVICE=cpu MINTRL_BENCH_SECONDS=1 MINTRL_BENCH_COMPILE=off \
#   MINTRL_BENCH_LOOP_UPDATES=20 PYTHON=.venv/bin/python bash bench/gpu.sh /tmp/gpu-dry
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-${OUT:-/tmp/mintrl-gpu}}
device=${MINTRL_BENCH_DEVICE:-cuda}
seconds=${MINTRL_BENCH_SECONDS:-20}
compiled=${MINTRL_BENCH_COMPILE:-on}
py=${PYTHON:-python3}
mkdir -p "$out"
export PYTHONPATH="$PWD/shared:$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
{ nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv 2>&1
  $py -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"; } \
  > "$out/gpu.txt"
cat "$out/gpu.txt"

failed=0
bench() {  # NAME TIMEOUT_S ARGS...: one bench run into NAME.json
  local name=$1 limit=$2
  shift 2
  echo "== $name: mintrl bench $*"
  timeout "$limit" $py -m bench.cli "$@" --json >"$out/$name.json" 2>"$out/$name.err"
  local rc=$?
  [ "$rc" -eq 0 ] || { failed=1; echo "rc=$rc"; tail -5 "$out/$name.err"; }
  $py - "$out/$name.json" <<'EOF'
import json, sys
try:
    r = json.loads(open(sys.argv[1]).read().strip().splitlines()[-1])
except (OSError, ValueError, IndexError):
    sys.exit(0)
keys = ("suite", "device", "compiled", "compile_mode", "cudagraph_skips", "compile_s", "updates_per_s", "update_ms", "utilisation",
        "speedup", "eager_updates_per_s", "speedup_vs_eager", "cost_ratio", "step_ms",
        "outside_ms", "outside_share")
print({k: r[k] for k in keys if k in r})
for suite, sr in r.get("suites", {}).items():
    print(" ", suite, {k: sr[k] for k in ("updates_per_s", "update_ms", "utilisation") if k in sr})
EOF
}

bench mt10-compiled 240 learner --device "$device" --suite MT10 --seconds "$seconds" \
  --compile "$compiled"
bench mt10-mt50-compiled 300 learner --device "$device" --suite MT10,MT50 --no-reference \
  --seconds "$seconds" --compile "$compiled"
bench mt10-mt50-cudagraphs 300 learner --device "$device" --suite MT10,MT50 --no-reference \
  --seconds "$seconds" --compile "$compiled" --compile-mode reduce-overhead
bench mt10-mt50-eager 180 learner --device "$device" --suite MT10,MT50 --no-reference \
  --seconds "$seconds" --compile off
if $py -c "import zenoh" 2>/dev/null; then
  bench loop-mt10 180 loop --updates "${MINTRL_BENCH_LOOP_UPDATES:-2000}" --rows 4096 \
    --compile "$compiled"
  # the learner's own step (guard, staging, publishing) around CUDA-graph phases
  bench loop-mt10-cudagraphs 180 loop --updates "${MINTRL_BENCH_LOOP_UPDATES:-2000}" \
    --rows 4096 --compile "$compiled" --compile-mode reduce-overhead
else
  echo "== loop: skipped (no eclipse-zenoh here)"
fi
exit "$failed"
