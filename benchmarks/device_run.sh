#!/usr/bin/env bash
# One call on the GPU machine: build the extension, build the peer (spatial-correlation-sampler, from a carried
# sdist in .carry/) alongside, run the correlation tests on the GPU, and time every backend side by side (tests
# first: a call cut short by its limit has checked correctness before it timed anything).
# Usage (repo root, on the device): bash benchmarks/device_run.sh [f32dot] [tests] [bench] [epilogue] [overhead] [train]
# [ddp] [ncu] [ncusrc]
# or, on a machine without a GPU: PREBUILD_PYTHON=<python with the device's torch> bash benchmarks/device_run.sh
# prebuild, which builds the extension (sm_90a) and the peer into .carry/prebuilt for a call that must not spend
# its 100-180 s of device time compiling; the device uses them only where they match its tree and its torch.
# (default: tests bench train; overhead times the host side of a call, bench_overhead.py; ddp runs
# benchmarks/bench_ddp.py on 1, 2, 4 GPUs as present; ncu profiles each GPU kernel once with Nsight Compute,
# NCU_ARGS passing options to profile_correlation.py and NCU_TUNED=1 profiling the Triton shapes the tuner keeps)
# Each stage has a timeout (TEST_TIMEOUT, BENCH_TIMEOUT, TRAIN_TIMEOUT seconds) so a call ends inside its limit;
# TEST_ARGS / BENCH_ARGS / TRAIN_ARGS pass options through (TEST_ARGS=-vv names each result as it comes:
# the stage's own -q takes one -v back). Logs and CSV rows go under $OUT (benchmarks/results/ without it).
# DISTANCENET_GIT_SHA=<commit> names the commit in the CSV rows: the device machine's copy of the tree keeps an
# older .git, so git describe there names the wrong one.
default_stages="tests bench train"
source "$(dirname "$0")/device_common.sh"
prebuilt=.carry/prebuilt
# what the extension is compiled from: a prebuilt one is used only if these files are the same
sources_hash() { find setup.py csrc -type f -print0 | sort -z | xargs -0 sha256sum | sha256sum | cut -c1-16; }
# the torch it was built against: version (local part too), CUDA release and C++ ABI
torch_build() { "$1" -c 'import torch; print(torch.__version__, torch.version.cuda, torch._C._GLIBCXX_USE_CXX11_ABI)'; }
# spatial-correlation-sampler's sdist, where the call carries one
peer_sdist() { ls .carry/spatial*correlation*sampler* 2> /dev/null | head -1; }

if has prebuild; then
  py=${PREBUILD_PYTHON:?"must name a python with the device machine's torch and Python release"}
  tree=build/device-prebuild
  rm -rf "$tree" "$prebuilt.partial" && mkdir -p "$tree" "$prebuilt.partial/distancenet_ops"
  git ls-files -z -co --exclude-standard | tar --null --ignore-failed-read -cf - -T - | tar -xf - -C "$tree"
  # the device machines' environment sets TORCH_CUDA_ARCH_LIST=9.0a: the same machine code as a build there
  archs=${PREBUILD_ARCHS:-9.0a}
  log "prebuild: the extension for $archs against $(torch_build "$py")"
  (cd "$tree" && DISTANCENET_OPS_FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST=$archs "$py" setup.py -q build_ext --inplace) \
    || exit 1
  # setup.py installs without the extension where its build fails (a user keeps the other backends); a prebuild
  # without it would be taken on the device for the tree's build
  so=$(ls "$tree"/distancenet_ops/_C*.so 2>/dev/null | head -1)
  [ -n "$so" ] || { log "prebuild: the extension did not build (above); nothing written"; exit 1; }
  cp "$so" "$tree"/distancenet_ops/_build_config.json "$prebuilt.partial/distancenet_ops/" || exit 1
  sources_hash > "$prebuilt.partial/sources"
  torch_build "$py" > "$prebuilt.partial/torch"
  peer=$(peer_sdist)
  if [ -n "$peer" ]; then
    log "prebuild: the peer, $peer"
    # torch guesses the toolkit from nvcc's folder, which is wrong where nvcc is a launcher; setup.py's is right
    cuda_home=$("$py" -c 'import json, sys; print(json.load(open(sys.argv[1]))["cuda_home"])' \
      "$tree/distancenet_ops/_build_config.json")
    CUDA_HOME=$cuda_home TORCH_CUDA_ARCH_LIST=$archs "$py" -m pip install -q --no-build-isolation --no-deps --no-index \
      --target "$prebuilt.partial/peer" "$peer" || exit 1
  fi
  rm -rf "$prebuilt" && mv "$prebuilt.partial" "$prebuilt"  # a half-written prebuild is never taken for one
  rm -rf "$tree"
  du -sh "$prebuilt"; cat "$prebuilt/sources" "$prebuilt/torch"
  exit 0
fi

log "device (rows stamped ${DISTANCENET_GIT_SHA:-with git describe, which is stale on the device copy})"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv,noheader
python3 -c 'import torch, triton; print("torch", torch.__version__, "cuda", torch.version.cuda, "triton", triton.__version__)'

export PYTHONPATH="$PWD:$PWD/models${PYTHONPATH:+:$PYTHONPATH}"
prebuilt_matches=0
if [ -f "$prebuilt/sources" ] && [ "$(cat "$prebuilt/sources")" = "$(sources_hash)" ] \
    && [ "$(cat "$prebuilt/torch")" = "$(torch_build python3)" ]; then
  prebuilt_matches=1
else
  [ -d "$prebuilt" ] && log "prebuilt: made from other sources or another torch; building here"
fi
peer=$(peer_sdist)
peer_dir=/tmp/peer
if [ "$prebuilt_matches" = 1 ] && [ -d "$prebuilt/peer" ]; then
  peer_dir=$PWD/$prebuilt/peer peer=""
  log "peer: prebuilt"
elif [ -n "$peer" ]; then
  log "peer: building spatial-correlation-sampler in the background"
  python3 -m pip install -q --no-build-isolation --no-deps --no-index --target "$peer_dir" "$peer" \
    > "$OUT/peer_build.log" 2>&1 &
  peer_pid=$!
fi

export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
export MAX_JOBS=16
copied=0
if [ "$prebuilt_matches" = 1 ] && cp "$prebuilt"/distancenet_ops/* distancenet_ops/ && copied=1 \
    && python3 -c 'import importlib, sys
sys.exit(0 if importlib.import_module("distancenet_ops.correlation")._has_kernel("CUDA") else 1)'; then
  log "build: the prebuilt extension loads with its CUDA kernels; not rebuilt"
else
  # a prebuilt copy that did not load is newer than the sources: without --force, setup.py would keep it
  force=$([ "$copied" = 1 ] && echo --force)
  log "build${force:+ (the prebuilt extension did not load)}"
  python3 setup.py -q build_ext --inplace $force > "$OUT/build.log" 2>&1 || { tail -50 "$OUT/build.log"; exit 1; }
  grep -iE "warning|error" "$OUT/build.log" | head -10
fi
python3 -m distancenet_ops.info | tee "$OUT/info.txt" | tail -5
if [ -n "$peer" ]; then
  wait "$peer_pid" && log "peer built" || { log "peer build failed"; tail -5 "$OUT/peer_build.log"; }
fi
export PYTHONPATH="$PYTHONPATH:$peer_dir"

if has f32dot; then
  log "Triton float32-accurate dots, one GEMM tile a program (bench_triton_f32_dot.py)"
  timeout "${F32DOT_TIMEOUT:-120}" python3 benchmarks/bench_triton_f32_dot.py 2>&1 | tee "$OUT/f32dot.log" | tail -20
fi
if has tests; then
  log "tests (GPU cases; CI runs the CPU ones)"
  # one Triton block shape per configuration keeps the compile time of the many test configurations short
  # failures print their tracebacks as they happen and a test stuck for TEST_HANG_S dumps its stack, so a stage
  # cut off by its timeout still says what failed and what hung
  DISTANCENET_TESTS_EARLY_FAILURES=1 DISTANCENET_OPS_TRITON_AUTOTUNE=0 timeout "${TEST_TIMEOUT:-900}" python3 -m pytest -q -p no:cacheprovider \
    -o faulthandler_timeout="${TEST_HANG_S:-150}" -n "${TEST_WORKERS:-4}" ${TEST_ARGS:-} -k "${TEST_K:-cuda or gpu or triton}" ${TEST_FILES:-tests/test_correlation*.py tests/test_dataset.py} 2>&1 | tee "$OUT/tests.log" | tail -30
fi
if has bench; then
  log "bench correlation"
  timeout "${BENCH_TIMEOUT:-900}" python3 benchmarks/bench_correlation.py --device cuda ${BENCH_ARGS:-} \
    --csv "$OUT/correlation.csv" 2>&1 | tee "$OUT/bench.log" | tail -40
fi
if has epilogue; then
  log "Triton TMA forward with and without its band stores (bench_triton_epilogue.py)"
  timeout "${EPILOGUE_TIMEOUT:-200}" python3 benchmarks/bench_triton_epilogue.py 2>&1 | tee "$OUT/epilogue.log" | tail -8
fi
if has overhead; then
  log "host time a call (bench_overhead.py)"
  for dtype in float32 bfloat16; do
    timeout "${OVERHEAD_TIMEOUT:-120}" python3 benchmarks/bench_overhead.py --device cuda --dtype "$dtype" \
      ${OVERHEAD_ARGS:-} 2>&1 | tee -a "$OUT/overhead.log" | sed -n 1,60p  # (head would end the run by SIGPIPE)
  done
fi
if has train; then
  log "bench train"
  timeout "${TRAIN_TIMEOUT:-900}" python3 benchmarks/bench_train.py ${TRAIN_ARGS:-} --csv "$OUT/train.csv" 2>&1 \
    | tee "$OUT/bench_train.log"
  log "bench loader (this host's CPUs)"
  timeout "${LOADER_TIMEOUT:-120}" python3 benchmarks/bench_loader.py ${LOADER_ARGS:---workers 4 8 16 --frames 300 --synthetic-sequences 4 --batches 40} --to-device cuda --on-device cuda --no-csv 2>&1 \
    | tee "$OUT/bench_loader.log" | tail -8
fi
if has ddp; then
  # issue 9: DDP scaling; world size 1 here, then every count up to the GPUs present (NVLink multicast stays off)
  gpus=$(nvidia-smi -L | wc -l)
  for n in 1 2 4 8; do
    [ "$n" -le "$gpus" ] || break
    log "bench ddp: $n GPU(s)"
    NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 timeout "${DDP_TIMEOUT:-300}" \
      torchrun --standalone --nproc_per_node="$n" benchmarks/bench_ddp.py ${DDP_ARGS:-} --csv "$OUT/ddp.csv" 2>&1 \
      | tee -a "$OUT/bench_ddp.log" | grep -v "^W" | tail -4
  done
fi
if has ncu; then
  log "ncu (hardware counters of each correlation kernel)"
  set -f  # variants too, e.g. cuda[f32mask]: not a glob
  stalls=$(stall_metrics barrier long_scoreboard short_scoreboard mio_throttle lg_throttle math_pipe_throttle wait \
    not_selected selected dispatch_stall no_instruction branch_resolving membar drain misc tex_throttle)
  # NCU_TUNED=1: the block shapes the Triton autotuner keeps (profile_correlation.py --tuned), else the first
  if [ "${NCU_TUNED:-0}" = 1 ]; then tuned="--tuned" select="--nvtx --nvtx-include profiled/" autotune=1
  else tuned="" select="" autotune=0; fi
  for backend in ${NCU_BACKENDS:-cuda triton}; do
    log_name=$(echo "$backend" | tr '[]+' '__-')
    # The WarpStateStats section names only the top stall reason in its rule text; the breakdown is these metrics
    # (warps stalled for each reason per issued instruction). An ncu that lacks one of them refuses the whole list,
    # so the profile is repeated without it rather than lost.
    for metrics in "$stalls" ""; do
      DISTANCENET_OPS_TRITON_AUTOTUNE=$autotune timeout "${NCU_TIMEOUT:-300}" ncu --clock-control none --launch-count 12 $select --section SpeedOfLight --section LaunchStats \
        --section Occupancy --section MemoryWorkloadAnalysis --section ComputeWorkloadAnalysis \
        --section SchedulerStats --section WarpStateStats ${metrics:+--metrics "$metrics"} \
        --kernel-name regex:"correlation|_corr" python3 benchmarks/profile_correlation.py --backend "$backend" \
        $tuned ${NCU_ARGS:-} > "$OUT/ncu_$log_name.log" 2>&1
      grep -q "==ERROR==" "$OUT/ncu_$log_name.log" || break
      [ -z "$metrics" ] || log "ncu refused the stall metrics; again without them"
    done
    grep -E "correlation|_corr|Duration|Throughput|Registers|Achieved Occupancy|Theoretical Occupancy|Block Size|Grid Size|Shared Memory Config|Executed Ipc|L1/TEX Hit|L2 Hit|Dynamic Shared|Eligible Warps|No Eligible|Warp Cycles Per Issued|Stall|stalled" \
      "$OUT/ncu_$log_name.log" | head -160
  done
  set +f
fi
if has ncusrc; then
  # where the warps of one kernel wait, by SASS instruction (ncu's source counters; ncu_source_summary.py sums
  # them): NCU_SOURCE_KERNEL (a regex) for each dtype of NCU_SOURCE_DTYPES, in the block shapes the tuner keeps
  # Triton's first call tunes, so only launches inside the NVTX range profile_correlation.py opens after it count.
  # The CUDA backends have no tuner, and their backward launches from the autograd engine's own thread, outside
  # that range (v95 profiled nothing of it): they count from the first launch that matches.
  source_backend=${NCU_SOURCE_BACKEND:-triton}
  case $source_backend in triton*) range="--nvtx --nvtx-include profiled/" ;; *) range="" ;; esac
  for dtype in ${NCU_SOURCE_DTYPES:-bfloat16 float32}; do
    log "ncu source counters: ${NCU_SOURCE_KERNEL:-_correlation_forward_flat}, $dtype"
    report="$OUT/ncu_source_$dtype"
    timeout "${NCU_TIMEOUT:-300}" ncu --clock-control none $range --launch-count 1 \
      --kernel-name regex:"${NCU_SOURCE_KERNEL:-_correlation_forward_flat}" --section SourceCounters \
      --section WarpStateStats --import-source no -f -o "$report" python3 benchmarks/profile_correlation.py \
      --backend "$source_backend" --tuned --dtypes "$dtype" > "$report.log" 2>&1 || tail -5 "$report.log"
    ncu -i "$report.ncu-rep" --page source --print-source sass --csv > "$report.csv" 2>&1 \
      && python3 benchmarks/ncu_source_summary.py "$report.csv" --top 40 | tee "$report.txt"
    rm -f "$report.ncu-rep"
  done
fi
log "done"
