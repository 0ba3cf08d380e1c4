#!/usr/bin/env bash
# Corrections against fresh demonstrations, in simulation, with the task's expert standing in for the operator.
# Usage: SEED=s ROUNDS=r [RESUME=1] bash bench/corrections.sh [OUT_DIR] [task:robot ...]
#
# Per task: 10 scripted demos (the scenes bench/learning.sh records for this seed) → dp3-train → dp3-eval on the 20
# unseen scenes 1000–1019 (the baseline). Then ROUNDS (default 1) rounds: dp3-deploy the latest policy on new
# scenes with `--takeover expert` (the expert steps in when the TCP leaves its plan, stalls, or the task is unsolved
# late) until 10 rollouts needed it (`--until-corrected 10`, at most ROLLOUTS=60 rollouts: the operator watches the
# policy and corrects where it fails; rollouts it solved alone cost no human frame) and record them → dp3-train on
# the demos and every round's rollouts with --train-on human (HG-DAgger: only the operator's actions are learned)
# → dp3-eval on the same 20 scenes. The stand-in gives up on a scene its correction would not finish (checked in
# a copy of the simulation; --intervene-always in DP3_DEPLOY_ARGS turns that off), and a correction that failed
# all the same is deleted from the round before training; its frames still count as the operator's. The
# control: as many human frames as the rounds' takeovers hold, as fresh scripted demos (whole episodes from new
# scenes, until their frames reach that count) → dp3-train on the 10 demos plus those → dp3-eval. One table row per
# run: success, human frames beyond the 10 demos, and success gained per 100 human frames. FRESH_OFFSETS (default
# "300") picks the control's scenes: one control per offset o, its fresh demos from scenes 100000·s + o on, in
# fresh/ for 300 and fresh<o>/ otherwise (e.g. FRESH_OFFSETS="300 400": two scene sets, so the control's result is
# not one scene block's).
# Extra dp3-train options: DP3_TRAIN_ARGS (e.g. "--steps 1500"); extra dp3-deploy options: DP3_DEPLOY_ARGS (the
# stand-in's rule, e.g. "--intervene-distance 0" for an operator who steps in only when the policy stalls). RESUME=1 keeps the stages OUT_DIR already holds
# (a trained run with its evaluation, a recorded round) instead of starting the task again.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-/tmp/dp3-corrections}"; shift || true
tasks=("$@"); ((${#tasks[@]})) || tasks=(lift:gripper drill:allegro)
bin=.venv/bin
seed=${SEED:-0}
rounds=${ROUNDS:-1}
rollouts=${ROLLOUTS:-60}
have() { [[ -n "${RESUME:-}" && -e "$1" ]]; }  # a finished stage kept with RESUME=1
evaluate() {  # run_dir → "k/20"
  have "$1/eval.json" || "$bin/dp3-eval" "$1/latest.pt" --episodes 20 --seed 1000 --workers 2 --json "$1/eval.json" >> "$1.log" 2>&1
  python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(f\"{r['successes']}/{r['episodes']}\")" "$1/eval.json"
}
takeovers() {  # dataset key → a field of its takeover summary (dataset.interventions.summary), lists space-separated
  "$bin/python" -c "
import sys
from dp3_toolkit.dataset.store import open_dataset
from dp3_toolkit.dataset.interventions import summary
v = summary(open_dataset(sys.argv[1]))[sys.argv[2]]
print(' '.join(map(str, v)) if isinstance(v, list) else v)" "$1" "$2"
}
frames() {  # dataset → frames by a human (all of a demo dataset, the takeovers of corrections)
  "$bin/python" -c "
import sys
from dp3_toolkit.dataset.store import open_dataset
from dp3_toolkit.dataset.interventions import human_frames
print(int(human_frames(open_dataset(sys.argv[1])).sum()))" "$1"
}
for t in "${tasks[@]}"; do
  task=${t%%:*}; robot=${t##*:}; d="$out/$task-seed$seed"
  [[ -n "${RESUME:-}" ]] || rm -rf "$d"
  mkdir -p "$d"
  have "$d/demos.zarr" || "$bin/dp3-collect" --robot "$robot" --task "$task" --source scripted --episodes 10 \
    --num-points 512 --seed $((100000 * seed)) --out "$d/demos.zarr" --no-mcap > "$d/collect.log" 2>&1
  # shellcheck disable=SC2086
  have "$d/run0/latest.pt" || "$bin/dp3-train" "$d/demos.zarr" --out "$d/run0" --eval-episodes 0 --seed "$seed" \
    ${DP3_TRAIN_ARGS:-} > "$d/run0.log" 2>&1
  base=$(evaluate "$d/run0")
  echo "| $task | seed $seed | 10 demos | $base | 0 | – |"
  sets=("$d/demos.zarr")
  human=0
  corrected=0
  for r in $(seq 1 "$rounds"); do
    # shellcheck disable=SC2086
    have "$d/corrections$r.zarr" || "$bin/dp3-deploy" "$d/run$((r - 1))/latest.pt" --robot sim \
      --episodes "$rollouts" --until-corrected 10 --seed $((100000 * seed + 50000 + 1000 * r)) --takeover expert \
      --record "$d/corrections$r.zarr" --no-browser ${DP3_DEPLOY_ARGS:-} < /dev/null > "$d/deploy$r.log" 2>&1
    grep -a "^takeovers:" "$d/deploy$r.log" | sed "s/^/  round $r: /"
    # the operator's frames this round, counted before any failed correction is left out (they cost human time)
    [[ -e "$d/corrections$r.spent" ]] || frames "$d/corrections$r.zarr" > "$d/corrections$r.spent"
    # a correction that did not solve the task is left out of the round, as an operator discards one
    failed=$(takeovers "$d/corrections$r.zarr" failed_corrections)
    if [[ -n "$failed" ]]; then
      # shellcheck disable=SC2086
      "$bin/dp3-dataset" delete "$d/corrections$r.zarr" $failed --yes --no-backup > "$d/delete$r.log" 2>&1
      echo "  round $r: failed correction(s) left out: episode(s) $failed"
    fi
    sets+=("$d/corrections$r.zarr")
    human=$((human + $(cat "$d/corrections$r.spent")))
    corrected=$((corrected + $(takeovers "$d/corrections$r.zarr" episodes_with_takeovers)))
    # shellcheck disable=SC2086
    have "$d/run$r/latest.pt" || "$bin/dp3-train" "${sets[@]}" --train-on human --out "$d/run$r" --eval-episodes 0 \
      --seed "$seed" ${DP3_TRAIN_ARGS:-} > "$d/run$r.log" 2>&1
    ok=$(evaluate "$d/run$r")
    echo "| $task | seed $seed | 10 demos + $r round(s): $corrected corrected rollouts | $ok | $human | $(python3 -c "
a, b = '$base'.split('/'), '$ok'.split('/'); print(f'{100 * (int(b[0]) - int(a[0])) / int(a[1]) / max($human, 1) * 100:+.1f} pp')") |"
  done
  # the control: the same number of human frames as fresh demonstrations (whole episodes, new scenes)
  for offset in ${FRESH_OFFSETS:-300}; do
    f=fresh; [[ "$offset" == 300 ]] || f="fresh$offset"
    n=1
    while ! have "$d/$f/latest.pt"; do
      rm -rf "$d/$f.zarr"
      "$bin/dp3-collect" --robot "$robot" --task "$task" --source scripted --episodes "$n" --num-points 512 \
        --seed $((100000 * seed + offset)) --scenes sequential --out "$d/$f.zarr" --no-mcap > "$d/$f-collect.log" 2>&1
      got=$(frames "$d/$f.zarr")
      if ((got >= human)); then break; fi
      n=$((n + 1))
    done
    got=$(frames "$d/$f.zarr"); n=$("$bin/python" -c "
import sys
from dp3_toolkit.dataset.store import open_dataset
print(open_dataset(sys.argv[1]).n_episodes)" "$d/$f.zarr")
    # shellcheck disable=SC2086
    have "$d/$f/latest.pt" || "$bin/dp3-train" "$d/demos.zarr" "$d/$f.zarr" --out "$d/$f" --eval-episodes 0 \
      --seed "$seed" ${DP3_TRAIN_ARGS:-} > "$d/$f.log" 2>&1
    ok=$(evaluate "$d/$f")
    echo "| $task | seed $seed | 10 demos + $n fresh demos (scenes from $((100000 * seed + offset))) | $ok | $got | $(python3 -c "
a, b = '$base'.split('/'), '$ok'.split('/'); print(f'{100 * (int(b[0]) - int(a[0])) / int(a[1]) / max($got, 1) * 100:+.1f} pp')") |"
  done
  # the cell in bench/RESULTS.md's units (rollouts per 100 human frames on the means; the rows above give
  # percentage points of this one training) and the round against each control (bench/corrections_summary.py)
  echo
  "$bin/python" bench/corrections_summary.py "$d"
done
