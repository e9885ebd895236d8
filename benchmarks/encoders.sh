#!/usr/bin/env bash
# EfficientNet-Lite0 (ImageNet) against ResNet-18 (random weights) at the same budget on the
# held-out ZInD rooms (benchmarks/real_rooms.py), the refinement stage warm-started from the
# initial stage on 40 % far rooms with its floor term in metres; both encoders side by side,
# one thread each, then the side-by-side table and figure. Resumable: rerun the same command.
#   N=300 EPOCHS=3 SEED=0 bash benchmarks/encoders.sh      (writes runs/encoders_warm_s$SEED/)
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
N=${N:-300}; EPOCHS=${EPOCHS:-3}; SEED=${SEED:-0}; OUT=${OUT:-runs/encoders_warm_s$SEED}
PY=${PYTHON:-.venv/bin/python}
mkdir -p "$OUT"
RR=("$PY" benchmarks/real_rooms.py --n "$N" --epochs "$EPOCHS" --width 512 --val-size 16 --seed "$SEED"
    --arms real --refine-init initial --refine-far-frac 0.4 --refine-floor-weight metric --policy-on-train)
"${RR[@]}" --out "$OUT/lite0" --backbone efficientnet-lite0 --pretrained imagenet > "$OUT/lite0.log" 2>&1 &
lite=$!
"${RR[@]}" --out "$OUT/resnet18" --backbone resnet18 > "$OUT/resnet18.log" 2>&1 &
resnet=$!
wait "$lite" "$resnet"
"$PY" benchmarks/real_rooms.py --compare "$OUT/lite0" "$OUT/resnet18" --out "$OUT"
