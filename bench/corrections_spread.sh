#!/usr/bin/env bash
# One training's spread on a corrections cell: retrain each of its runs on the same data with other training seeds.
# Usage: TRAIN_SEEDS="12 22" bash bench/corrections_spread.sh CELL_DIR [RUN ...]
#
# CELL_DIR is one task-seed folder that bench/corrections.sh wrote (demos.zarr, corrections*.zarr, fresh.zarr and
# the runs run0, run1, ..., fresh, fresh<offset> trained on them). For every RUN (default: all of them) and every training seed,
# dp3-train runs again on exactly the datasets, --train-on choice and step count that RUN's config.json records,
# with only --seed changed, into CELL_DIR/RUN-tseedS, and dp3-eval scores it on the same 20 unseen scenes
# (1000–1019). The demo and correction data stay as they are, so the rows show how far one training's success moves
# on fixed data: a gap between corrections and fresh demos narrower than that is not a result. Finished runs with
# their eval.json are kept (the script resumes). It ends with bench/corrections_summary.py's table of the whole cell.
set -euo pipefail
cd "$(dirname "$0")/.."
d=${1:?usage: TRAIN_SEEDS=\"12 22\" bash bench/corrections_spread.sh CELL_DIR [RUN ...]}; shift
bin=.venv/bin
runs=("$@")
if ((${#runs[@]} == 0)); then
  for c in "$d"/run[0-9]*/config.json "$d"/fresh*/config.json; do
    r=$(basename "$(dirname "$c")")
    [[ -e "$c" && "$r" != *-tseed* ]] && runs+=("$r")  # not this script's own retrainings
  done
fi
score() { "$bin/python" -c "import json,sys; r=json.load(open(sys.argv[1])); print(f\"{r['successes']}/{r['episodes']}\")" "$1"; }
for run in "${runs[@]}"; do
  cfg="$d/$run/config.json"
  [[ -e "$cfg" && -e "$d/$run/eval.json" ]] || { echo "$d/$run: no config.json and eval.json (run bench/corrections.sh first)" >&2; exit 2; }
  read -r -a args < <("$bin/python" -c "
import json, sys
c = json.load(open(sys.argv[1]))
sets = c['dataset'].get('datasets') or [c['dataset']['dataset']]
print(' '.join(sets + ['--train-on', c['train']['train_on'], '--steps', str(c['train']['target_steps'])]))" "$cfg")
  seed0=$("$bin/python" -c "import json,sys; print(json.load(open(sys.argv[1]))['train']['seed'])" "$cfg")
  row="$(score "$d/$run/eval.json") (seed $seed0)"
  for s in ${TRAIN_SEEDS:-12 22}; do
    o="$d/$run-tseed$s"
    if [[ ! -e "$o/eval.json" ]]; then
      rm -rf "$o"
      "$bin/dp3-train" "${args[@]}" --out "$o" --eval-episodes 0 --seed "$s" > "$o.log" 2>&1
      "$bin/dp3-eval" "$o/latest.pt" --episodes 20 --seed 1000 --workers 2 --json "$o/eval.json" >> "$o.log" 2>&1
    fi
    row="$row, $(score "$o/eval.json") (seed $s)"
  done
  echo "| $(basename "$d") | $run | ${args[*]} | $row |"
done
# the whole cell as it now stands: means, per-100-frame gains and paired differences (bench/corrections_summary.py)
echo
"$bin/python" bench/corrections_summary.py "$d"
