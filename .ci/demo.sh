#!/usr/bin/env bash
# The main job on the embedded default: the built-in `lift` task → 10 scripted demonstrations → Simple DP3 training
# on the CPU → 20 evaluation rollouts → the dataset viewer (prints its URL and serves until Ctrl-C).
# Everything goes to demo/ (cleared first). Set DP3_DEMO_STEPS to change the training length. For tests:
# DP3_DEMO_DIR (output folder), DP3_BIN (where the dp3-* commands are), DP3_DEMO_EPISODES (demonstrations),
# DP3_DEMO_EVAL (evaluation rollouts), DP3_DEMO_TRAIN_EVAL (rollouts per in-training evaluation).
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${DP3_BIN:-.venv/bin}"
out="${DP3_DEMO_DIR:-demo}"
rm -rf "$out"
steps="${DP3_DEMO_STEPS:-1500}"
episodes="${DP3_DEMO_EPISODES:-10}"
evals="${DP3_DEMO_EVAL:-20}"
train_evals="${DP3_DEMO_TRAIN_EVAL:-10}"
echo "== 1/4 record $episodes scripted demonstrations of lift (gripper)"
"$bin/dp3-collect" --robot gripper --task lift --source scripted --episodes "$episodes" --num-points 512 \
  --out "$out/lift.zarr"
"$bin/dp3-dataset" validate "$out/lift.zarr"
echo "== 2/4 train Simple DP3 for $steps steps"
DP3_PROGRESS=1 "$bin/dp3-train" "$out/lift.zarr" --out "$out/run" --steps "$steps" --eval-episodes "$train_evals"
echo "== 3/4 evaluate the trained policy on $evals new scenes"
"$bin/dp3-eval" "$out/run/latest.pt" --episodes "$evals" --seed 1000 --workers 2 --json "$out/eval.json"
echo "== 4/4 browse the demonstrations (Ctrl-C to stop)"
exec "$bin/dp3-view" "$out/lift.zarr" --port "${DP3_VIEW_PORT:-8080}"
