#!/usr/bin/env bash
# `make demo`: the paper's experiment on the embedded default, end to end, on this machine.
#   EmbCLIP and EmbCLIP-Codebook: the shipped agents pretrained:baseline and pretrained:codebook
#   (DEMO_BASELINE / DEMO_CODEBOOK name other shipped agents) where both ship (`transfer shipped`), else
#   pretrained here in pybullet-houses (demo preset);
#   FROM_SCRATCH=1 always pretrains -> sweep --freeze policy,codebook adaptation over a small lr
#   grid in sapien-scenes -> export the table (md, tex, csv, json) -> plots.
# The adaptation is kickstarted by default (DEMO_ADAPT=kickstart: PPO plus a cross-entropy to the
# explorer teacher's action, which labels SAPIEN's states and never acts; tables name it
# {kickstart=1, teacher=explorer}). DEMO_ADAPT=rl is the paper's RL alone: at this budget the
# codebook agent does not navigate under it
# (docs/notebook/2026-12-18-15-kickstarted-adaptation.md).
# Everything lands in outputs/demo/ (registry: outputs/demo/runs.db). A finished pretrain of the
# same model is reused and a finished sweep is only re-read, so a second run takes seconds.
set -euo pipefail
T=${TRANSFER:-.venv/bin/transfer}
OUT=${DEMO_OUT:-outputs/demo}
DB="$OUT/runs.db"
LRS=${DEMO_LRS:-1e-4,4e-4}
# The two shipped agents adapted, one per model, trained on one recipe: by default the 450k pair.
declare -A AGENT=([baseline]=${DEMO_BASELINE:-baseline} [codebook]=${DEMO_CODEBOOK:-codebook})
ADAPT_STEPS=${DEMO_ADAPT_STEPS:-24000}
source "$(dirname "$0")/adapt-modes.sh"
adapt_set "${DEMO_ADAPT:-kickstart}" DEMO_ADAPT
# 50 test episodes, not 20: at a test SR of 0.1, 20 episodes show no success one time in eight.
VAL_EPISODES=${DEMO_VAL_EPISODES:-10}
TEST_EPISODES=${DEMO_TEST_EPISODES:-50}
mkdir -p "$OUT"

finished_pretrain() {  # id of the newest finished pretrain run of bottleneck $1, or nothing
  "$T" runs --json --kind pretrain --db "$DB" | .venv/bin/python -c '
import json, sys
rows = [r for r in json.load(sys.stdin) if r["status"] == "finished" and r["config"]["model"]["bottleneck"] == sys.argv[1]]
print(rows[-1]["id"] if rows else "")' "$1"
}

ships() {  # whether the shipped agent pretrained:$1 is listed in $agents as passing its checks
  # A here-string, not a pipe: under pipefail, grep -q quitting early could fail the writer with SIGPIPE.
  grep -q "^pretrained:$1: .*: ok$" <<<"$agents"
}

shipped=0
if [ "${FROM_SCRATCH:-0}" != 1 ]; then
  agents=$("$T" shipped)
  if ships "${AGENT[baseline]}" && ships "${AGENT[codebook]}"; then
    shipped=1
  else
    echo "== pretrained:${AGENT[baseline]} and pretrained:${AGENT[codebook]} do not both ship yet: pretraining here (as FROM_SCRATCH=1)"
  fi
fi

sweeps=()
for model in baseline codebook; do
  bottleneck=$([ "$model" = baseline ] && echo none || echo codebook)
  if [ "$shipped" = 1 ]; then
    run=pretrained:${AGENT[$model]}
    echo "== $model: the shipped agent $run"
  else
    run=$(finished_pretrain "$bottleneck")
    if [ -z "$run" ]; then
      echo "== pretrain $model (pybullet-houses, demo preset)"
      "$T" pretrain --model "$model" --preset demo --db "$DB"
      run=$(finished_pretrain "$bottleneck")
    else
      echo "== pretrain $model: reusing finished run $run"
    fi
  fi
  echo "== sweep: adapt $run to sapien-scenes, --freeze policy,codebook, lrs $LRS, ${DEMO_ADAPT:-kickstart}"
  "$T" sweep --from "$run" --domain sapien-scenes --freeze policy,codebook --lrs "$LRS" --seeds 0 --preset demo \
    --set ppo.total_steps="$ADAPT_STEPS" ${ADAPT_SET[@]+"${ADAPT_SET[@]}"} --val-episodes "$VAL_EPISODES" --test-episodes "$TEST_EPISODES" --db "$DB" | tee "$OUT/sweep-$model.log"
  sweeps+=(--sweep "$(grep -o 's-[0-9a-f]\{8\}' "$OUT/sweep-$model.log" | tail -1)")
done

echo "== the comparison table (sapien-scenes test episodes)"
"$T" export "${sweeps[@]}" --format md --db "$DB" | tee "$OUT/table.md"
"$T" export "${sweeps[@]}" --format latex --out "$OUT/table.tex" --db "$DB"
"$T" export "${sweeps[@]}" --format csv --out "$OUT/table.csv" --db "$DB"
"$T" export "${sweeps[@]}" --format json --out "$OUT/table.json" --db "$DB"
"$T" report "${sweeps[@]}" --out "$OUT/report" --db "$DB"  # one page, with a video of each adapted agent
"$T" plot "${sweeps[@]}" --out "$OUT/plots" --db "$DB"
echo "demo outputs in $OUT/: table.md, table.tex, table.csv, table.json, plots/*.png, report/index.html (with report/videos/), tensorboard/ (tensorboard --logdir $OUT), runs.db (transfer runs --db $DB)"
