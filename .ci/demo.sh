#!/usr/bin/env bash
# The main job on the embedded default: the built-in `lift` task → 10 scripted demonstrations → Simple DP3 training
# on the CPU → 20 evaluation rollouts → the dataset viewer (prints its URL and serves until Ctrl-C).
# Everything goes to demo/ (cleared first). Set DP3_DEMO_STEPS to change the training length.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=.venv/bin
rm -rf demo
steps="${DP3_DEMO_STEPS:-1500}"
echo "== 1/4 record 10 scripted demonstrations of lift (gripper)"
"$bin/dp3-collect" --robot gripper --task lift --source scripted --episodes 10 --num-points 512 --out demo/lift.zarr
"$bin/dp3-dataset" validate demo/lift.zarr
echo "== 2/4 train Simple DP3 for $steps steps"
DP3_PROGRESS=1 "$bin/dp3-train" demo/lift.zarr --out demo/run --steps "$steps" --eval-episodes 10
echo "== 3/4 evaluate the trained policy on 20 new scenes"
"$bin/dp3-eval" demo/run/latest.pt --episodes 20 --seed 1000 --workers 2 --json demo/eval.json
echo "== 4/4 browse the demonstrations (Ctrl-C to stop)"
exec "$bin/dp3-view" demo/lift.zarr --port "${DP3_VIEW_PORT:-8080}"
