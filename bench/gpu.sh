#!/usr/bin/env bash
# The GPU figures of BENCHMARKS.md in one prepared run: `mintrl bench learner` for MT10 and MT50
# on CUDA, compiled (the learner's default there), compiled with CUDA graphs (`--compile-mode
# reduce-overhead`) and eager, with the task-grouped eager reference for MT10; the learner loop
# (default and CUDA-graph modes, the replay on the GPU as the learner has it there, and the draw
# of one batch from it against the host replay's) too where eclipse-zenoh is installed.
#
#   bash bench/gpu.sh [OUT_DIR]          (default: $OUT, else /tmp/mintrl-gpu)
#
# Needs python3 with CUDA torch, numpy and msgpack (no project venv: the code runs from this
# checkout). Each result is one JSON file in OUT_DIR, stderr beside it, nvidia-smi's view in
# gpu.txt. The runs go most important first and share one time budget (MINTRL_GPU_BUDGET_S,
# default 570 s: one device call of at most 600 s); a run that would not fit is cut to what is
# left, or skipped, and MINTRL_GPU_RUNS="name ..." picks runs by name. Expected on an H100:
# about 8 minutes, compiling included. The loop runs import the learner service, so they need
# eclipse-zenoh and Meta-World's stack, which a bare GPU image may lack (they are skipped then):
# wheels in .whl/ (git-ignored) are installed first, e.g. after, on the host (55 MB; carry .whl;
# for the device image's Python 3.12, which has torch, numpy, scipy, msgpack, prometheus-client):
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
#     --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
#     -d .whl eclipse-zenoh==1.10.2 metaworld==3.1.1 mujoco==3.3.0 gymnasium==1.4.0 \
#     farama-notifications glfw==2.11.0 PyOpenGL==3.1.10 pytest pluggy iniconfig pygments \
#     packaging
# Dry run on a CPU:
#   MINTRL_BENCH_DEVICE=cpu MINTRL_BENCH_SECONDS=1 MINTRL_BENCH_COMPILE=off \
#   MINTRL_BENCH_LOOP_UPDATES=20 PYTHON=.venv/bin/python bash bench/gpu.sh /tmp/gpu-dry
set -uo pipefail
SECONDS=0  # the budget counts from here (bash would take SECONDS from the environment)
cd "$(dirname "$0")/.."
out=${1:-${OUT:-/tmp/mintrl-gpu}}
device=${MINTRL_BENCH_DEVICE:-cuda}
seconds=${MINTRL_BENCH_SECONDS:-15}
compiled=${MINTRL_BENCH_COMPILE:-on}
py=${PYTHON:-python3}
mkdir -p "$out"
export PYTHONPATH="$PWD/shared:$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
if compgen -G ".whl/*.whl" >/dev/null; then
  site=$(mktemp -d)
  $py -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" \
    .whl/*.whl && export PYTHONPATH="$PYTHONPATH:$site"
fi
{ nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv 2>&1
  $py -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"; } \
  > "$out/gpu.txt"
cat "$out/gpu.txt"

failed=0
budget=${MINTRL_GPU_BUDGET_S:-570}
runs=${MINTRL_GPU_RUNS:-}
names=""  # every run's name, to find unknown names in MINTRL_GPU_RUNS
selected() {  # NAME: whether MINTRL_GPU_RUNS (empty: all) names it
  names+=" $1"
  [ -z "$runs" ] || [[ " $runs " == *" $1 "* ]]
}
bench() {  # NAME TIMEOUT_S ARGS...: one bench run into NAME.json, within the budget left
  local name=$1 limit=$2 left
  shift 2
  selected "$name" || return 0
  left=$((budget - SECONDS))
  if [ "$left" -lt 45 ]; then
    echo "== $name: skipped (${left} s of the budget left)"
    failed=1
    return
  fi
  [ "$limit" -le "$left" ] || limit=$left
  echo "== $name (at most ${limit} s): mintrl bench $*"
  timeout -k 10 "$limit" $py -m bench.cli "$@" --json >"$out/$name.json" 2>"$out/$name.err"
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
        "outside_ms", "outside_share", "replay_on_device", "draw_host_ms", "draw_device_ms",
        "draw_speedup")
print({k: r[k] for k in keys if k in r})
for suite, sr in r.get("suites", {}).items():
    print(" ", suite, {k: sr[k] for k in ("updates_per_s", "update_ms", "utilisation") if k in sr})
EOF
}

have_learner=0
if why=$($py -c "import services.learner.service" 2>&1); then
  have_learner=1
else
  echo "the learner service does not import here: $(echo "$why" | tail -1)"
fi
loop() {  # NAME ARGS...: the learner loop bench, where the learner service imports
  local name=$1
  shift
  if [ "$have_learner" -eq 1 ]; then
    bench "$name" 150 loop --updates "${MINTRL_BENCH_LOOP_UPDATES:-2000}" --rows 4096 "$@"
  elif selected "$name"; then
    echo "== $name: skipped (the learner service does not import: see the header)"
    failed=1
  fi
}

# first, a few seconds: the device replay's CUDA test (inserts from a thread while sampling)
if selected pytest-cuda; then
  if why=$($py -c "import pytest" 2>&1); then
    echo "== pytest-cuda: tests/test_replay.py -k cuda"
    timeout -k 10 120 $py -m pytest -q -rs -p no:cacheprovider tests/test_replay.py -k cuda \
      >"$out/pytest-cuda.txt" 2>&1 || failed=1
    # skipped means torch saw no GPU: on a GPU run that is a failure too
    if [ "$device" = cuda ] && grep -q skipped "$out/pytest-cuda.txt"; then failed=1; fi
    tail -3 "$out/pytest-cuda.txt"
  else
    echo "== pytest-cuda: skipped (pytest does not import: $(echo "$why" | tail -1))"
    failed=1
  fi
fi

# most important first: MT10 against the reference (the learner's default mode), then CUDA
# graphs, then the learner's own step around them (guard, staging, publishing)
bench mt10-compiled 200 learner --device "$device" --suite MT10 --seconds "$seconds" \
  --compile "$compiled"
bench mt10-mt50-cudagraphs 200 learner --device "$device" --suite MT10,MT50 --no-reference \
  --seconds "$seconds" --compile "$compiled" --compile-mode reduce-overhead
loop loop-mt10-cudagraphs --compile "$compiled" --compile-mode reduce-overhead
bench mt10-mt50-compiled 200 learner --device "$device" --suite MT10,MT50 --no-reference \
  --seconds "$seconds" --compile "$compiled"
bench mt10-mt50-eager 150 learner --device "$device" --suite MT10,MT50 --no-reference \
  --seconds "$seconds" --compile off
loop loop-mt10 --compile "$compiled"
for name in $runs; do
  if [[ " $names " != *" $name "* ]]; then
    echo "MINTRL_GPU_RUNS: no run named $name (runs:$names)"
    failed=1
  fi
done
exit "$failed"
