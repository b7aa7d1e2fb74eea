#!/usr/bin/env bash
# One call on the GPU machine: build the extension, run the test suite on the GPU, build the peer
# (spatial-correlation-sampler, from a carried sdist) and time every backend side by side.
# Usage (from the repo root, on the device): bash benchmarks/device_run.sh [tests|bench|train|all]...
# Writes logs and CSV rows under $OUT (or benchmarks/results/ when OUT is unset).
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-benchmarks/results}
mkdir -p "$OUT"
stages=${*:-all}
has() { [[ " $stages " == *" $1 "* || " $stages " == *" all "* ]]; }
log() { echo "== $(date +%H:%M:%S) $*"; }

log "device"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv
python3 -c 'import torch, triton; print("torch", torch.__version__, "cuda", torch.version.cuda, "triton", triton.__version__)'

log "build"
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
export MAX_JOBS=16
python3 setup.py -q build_ext --inplace > "$OUT/build.log" 2>&1 || { tail -50 "$OUT/build.log"; exit 1; }
grep -E "warning|error" "$OUT/build.log" | grep -v "^$" | head -20
export PYTHONPATH="$PWD:$PWD/models${PYTHONPATH:+:$PYTHONPATH}"
python3 -m distancenet_ops.info | tee "$OUT/info.txt"

if ls .carry/spatial*correlation*sampler* > /dev/null 2>&1; then
  log "peer: spatial-correlation-sampler"
  (python3 -m pip install -q --no-build-isolation --no-deps --no-index --target /tmp/peer .carry/spatial*correlation*sampler* \
     > "$OUT/peer_build.log" 2>&1 && echo "peer built") || tail -5 "$OUT/peer_build.log"
  export PYTHONPATH="$PYTHONPATH:/tmp/peer"
fi

if has tests; then
  log "tests"
  python3 -m pytest -q -x --timeout=900 tests/test_correlation*.py -p no:cacheprovider 2>&1 | tee "$OUT/tests.log" | tail -25
fi
if has bench; then
  log "bench correlation"
  python3 benchmarks/bench_correlation.py --device cuda --csv "$OUT/correlation.csv" 2>&1 | tee "$OUT/bench.log"
fi
if has train; then
  log "bench train"
  python3 benchmarks/bench_train.py --csv "$OUT/train.csv" 2>&1 | tee "$OUT/bench_train.log"
  log "bench loader (this host's CPUs)"
  python3 benchmarks/bench_loader.py --workers 0 4 8 16 --frames 200 --batches 30 2>&1 | tee "$OUT/bench_loader.log"
fi
log "done"
