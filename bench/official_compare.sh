#!/usr/bin/env bash
# Ours against the official Simple DP3 code on the same demonstrations, for the same epochs, evaluated on the same
# 20 unseen scenes (seeds 1000–1019) through the same observation stream (`dp3-eval`).
# Usage: OFFICIAL=DIR SEED=s bash bench/official_compare.sh OUT_DIR [task:robot ...]
#   DIR holds the official checkout (DIR/src/3D-Diffusion-Policy) and its environment (DIR/venv, made by
#   bench/official_env.sh; a copy extracted with `git archive` is not a checkout: OFFICIAL_COMMIT=sha records which
#   commit it is). Demonstrations are recorded exactly as bench/learning.sh records them (same seeds, same
#   DP3_COLLECT_ARGS); ours trains with dp3-train's defaults (plus DP3_TRAIN_ARGS), the official code for as many
#   epochs as our run took (bench/official_dp3.py). Prints one table row per task: our success, theirs, and both
#   training walls (their wall includes their data loading; the two runs never share the cores). Each checkpoint
#   samples with its own recipe's DDIM step count; where they differ, ours is evaluated at the official count too.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:?usage: OFFICIAL=DIR bash bench/official_compare.sh OUT_DIR [task:robot ...]}"; shift
tasks=("$@"); ((${#tasks[@]})) || tasks=(lift:gripper pour:gripper hand_lift:allegro drill:allegro)
official="${OFFICIAL:?set OFFICIAL to the folder with src/3D-Diffusion-Policy and venv/}"
bin=.venv/bin
seed=${SEED:-0}
for t in "${tasks[@]}"; do
  task=${t%%:*}; robot=${t##*:}; d="$out/$task"
  rm -rf "$d"; mkdir -p "$d"
  # shellcheck disable=SC2086
  "$bin/dp3-collect" --robot "$robot" --task "$task" --source scripted --episodes 10 --num-points 512 \
    --seed $((100000 * seed)) --out "$d/data.zarr" --no-mcap ${DP3_COLLECT_ARGS:-} > "$d/log" 2>&1
  start=$(date +%s)
  # shellcheck disable=SC2086
  "$bin/dp3-train" "$d/data.zarr" --out "$d/ours" --eval-episodes 0 --seed "$seed" ${DP3_TRAIN_ARGS:-} >> "$d/log" 2>&1
  ours_wall=$(($(date +%s) - start))
  epochs=$("$bin/python" -c "import json,sys; print(json.load(open(sys.argv[1]))['train']['epochs'])" "$d/ours/config.json")
  "$official/venv/bin/python" bench/official_dp3.py train --official "$official/src/3D-Diffusion-Policy" \
    --dataset "$d/data.zarr" --out "$d/official" --epochs "$epochs" --seed "$seed" >> "$d/log" 2>&1
  "$bin/python" bench/official_dp3.py convert "$d/official" --dataset "$d/data.zarr" >> "$d/log" 2>&1
  theirs_wall=$("$bin/python" -c "import json,sys; print(round(json.load(open(sys.argv[1]))['train_wall_s']))" \
    "$d/official/official.json")
  for who in ours official; do
    ckpt="$d/$who/latest.pt"; [[ $who == official ]] && ckpt="$d/official/dp3_toolkit.pt"
    "$bin/dp3-eval" "$ckpt" --episodes 20 --seed 1000 --workers 2 --json "$d/eval_$who.json" >> "$d/log" 2>&1
  done
  # each samples with its own recipe's DDIM steps (ours: 5 on our datasets; the official checkpoint: its config's
  # 10); when they differ ours is also evaluated at the official count, so the row has a step-matched cell
  field() { "$bin/python" -c "import json,sys; print(json.load(open(sys.argv[1]))[sys.argv[2]])" "$1" "$2"; }
  rate() { echo "$(field "$1" successes)/20"; }
  ours_k=$(field "$d/eval_ours.json" inference_steps); theirs_k=$(field "$d/eval_official.json" inference_steps)
  matched=""
  if [[ $ours_k != "$theirs_k" ]]; then
    "$bin/dp3-eval" "$d/ours/latest.pt" --episodes 20 --seed 1000 --workers 2 --inference-steps "$theirs_k" \
      --json "$d/eval_ours_${theirs_k}steps.json" >> "$d/log" 2>&1
    matched=", $(rate "$d/eval_ours_${theirs_k}steps.json") at $theirs_k"
  fi
  echo "| $task | $robot | seed $seed | $epochs epochs | ours $(rate "$d/eval_ours.json") at $ours_k steps$matched (${ours_wall} s) | official $(rate "$d/eval_official.json") at $theirs_k steps (${theirs_wall} s) |"
done
