#!/usr/bin/env bash
# One prepared script for a machine with a CUDA GPU: every GPU number BENCHMARKS.md asks for, in one go.
#
#     bash benchmarks/gpu.sh            # from the repository root; writes the tables to stdout and to $OUT (or ./gpu_out)
#
# Prints: the training step at batch 12 with and without AMP for both configurations (model step on random frames, and
# the real Trainer with data loading: s/step, images/s, peak GPU memory), depth inference in ms (batch 1 and 12), the
# shard loader alone (triplets/s at 640x192, batch 12), and a short learning run on the synthetic world. Needs torch
# with CUDA and this package installed (pip install -e ".[dev]"); no network. STEPS / LEARN_STEPS shorten or lengthen.
set -u
PY=${PYTHON:-python3}
OUT=${OUT:-gpu_out}
STEPS=${STEPS:-20}
LEARN_STEPS=${LEARN_STEPS:-300}
mkdir -p "$OUT"
log="$OUT/gpu_benchmarks.txt"
: > "$log"
run() {  # a titled section; a failing section is reported and the script goes on
    echo "### $*" | tee -a "$log"
    local t0=$SECONDS
    "$@" 2>&1 | tee -a "$log"
    echo "(exit ${PIPESTATUS[0]}, $((SECONDS - t0)) s)" | tee -a "$log"
}
"$PY" -c "import camless_wild" 2>/dev/null || "$PY" -m pip install --no-deps -q -e . || exit 1
run nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
run "$PY" -c "import torch; print(torch.__version__, torch.version.cuda, torch.cuda.get_device_name(0), 'bf16', torch.cuda.is_bf16_supported())"
run "$PY" benchmarks/model_step.py --device cuda --batch 12 --repeats 10
run "$PY" benchmarks/model_step.py --device cuda --batch 12 --repeats 10 --amp
run "$PY" benchmarks/train_step.py --device cuda --batch 12 --steps "$STEPS" --workers 4
run "$PY" benchmarks/train_step.py --device cuda --batch 12 --steps "$STEPS" --workers 4 --amp
run "$PY" benchmarks/inference.py --device cuda --batch 1
run "$PY" benchmarks/inference.py --device cuda --batch 12
run "$PY" benchmarks/loader.py --batch 12 --workers 2,4,8
run "$PY" benchmarks/learning.py --device cuda --amp --steps "$LEARN_STEPS" --size 320x96 --frames 150 --batch 12 --val-every 100 \
    --out "$OUT/learning"
echo "tables in $log"
