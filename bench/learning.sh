#!/usr/bin/env bash
# Success of Simple DP3 with 10 scripted demos per built-in task: collect → dp3-train (its defaults: 3000 steps, and
# from the dataset the augmentation, normalizer floor and DDIM steps) → dp3-eval on 20
# unseen scenes (seeds 1000–1019). Usage: bash bench/learning.sh [OUT_DIR] [task:robot ...]
# Extra dp3-train options go in DP3_TRAIN_ARGS (e.g. "--augment-shift 0" for the official recipe, "--steps 1500" for
# the protocol before 2026-12-18), extra
# dp3-collect options in DP3_COLLECT_ARGS (e.g. "--expert-noise 0.01"); DP3_EVAL_STEPS="5 3" also evaluates the
# checkpoint with those DDIM step counts. SEED=s (default
# 0) records the demos from scene seeds 100000·s on (dp3-collect's default --scenes cover picks them from the pool
# 100000·s … 100000·s + 199; with --scenes sequential they are 100000·s … +9) and trains with seed s, so seeds are independent demo sets and runs; the evaluation scenes stay
# 1000–1019, outside every pool. The rollouts go to OUT_DIR/TASK/rollouts.zarr (python bench/failures.py sorts the
# failures; dp3-view shows them).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-/tmp/dp3-learning}"; shift || true
tasks=("$@"); ((${#tasks[@]})) || tasks=(lift:gripper pour:gripper hand_lift:allegro drill:allegro)
bin=.venv/bin
seed=${SEED:-0}
for t in "${tasks[@]}"; do
  task=${t%%:*}; robot=${t##*:}; d="$out/$task"
  rm -rf "$d"; mkdir -p "$d"
  "$bin/dp3-collect" --robot "$robot" --task "$task" --source scripted --episodes 10 --num-points 512 --seed $((100000 * seed)) \
    --out "$d/data.zarr" --no-mcap ${DP3_COLLECT_ARGS:-} > "$d/log" 2>&1
  start=$(date +%s)
  # shellcheck disable=SC2086
  "$bin/dp3-train" "$d/data.zarr" --out "$d/run" --eval-episodes 0 --seed "$seed" ${DP3_TRAIN_ARGS:-} >> "$d/log" 2>&1
  wall=$(($(date +%s) - start))
  "$bin/dp3-eval" "$d/run/latest.pt" --episodes 20 --seed 1000 --workers 2 --json "$d/eval.json" \
    --record "$d/rollouts.zarr" >> "$d/log" 2>&1
  echo "| $task | $robot | seed $seed ${DP3_COLLECT_ARGS:-} ${DP3_TRAIN_ARGS:-} | $(grep " successful = " "$d/log" | tail -1 | sed 's/.*: //') | ${wall} s |"
  for k in ${DP3_EVAL_STEPS:-}; do  # the same checkpoint and scenes with K DDIM steps per plan (e.g. "5 3")
    "$bin/dp3-eval" "$d/run/latest.pt" --episodes 20 --seed 1000 --workers 2 --inference-steps "$k" \
      --json "$d/eval-k$k.json" > "$d/log-k$k" 2>&1
    echo "|   … $k DDIM steps | $(grep " successful = " "$d/log-k$k" | tail -1 | sed 's/.*: //') |"
  done
done
