#!/usr/bin/env bash
# The paper's transfer experiment, pybullet-houses -> sapien-scenes, as one command:
#   bash scripts/experiment.sh            (EXP_OUT=outputs/experiment by default)
# For EmbCLIP and EmbCLIP-Codebook (the shipped 2M agents pretrained:baseline-2m and
# pretrained:codebook-2m, or EXP_BASELINE / EXP_CODEBOOK: any run reference `sweep --from`
# takes): two adaptation sweeps each, the adaptation module alone (--freeze policy,codebook)
# and the entire model but the backbone (--freeze none), over the paper's four learning rates
# chosen on val, three seeds, the same budget for both agents; the best lr and zero-shot
# scored on the test manifest. The lr is chosen on seed 0's trials
# (EXP_LR_SEEDS); seeds 1 and 2 then run at the chosen lr only: 6 trials a sweep, not 12.
# EXP_ADAPT=rl (the default) adapts by RL alone, as the paper does; EXP_ADAPT=kickstart adds
# the explorer teacher's cross-entropy (what `make demo` uses; tables name it). Then the table (md, LaTeX, JSON: 95%
# bootstrap intervals and the paired difference codebook minus baseline), the plots, and the
# adaptation curves: val SR and SPL against adaptation steps of each best-lr trial, from
# checkpoints every fifth of the budget (probes/val_curve.py -> adapt-val-curve.png/.json).
# Re-running resumes: finished trials are kept, a killed one is run again.
# Across machines (an experiment longer than one machine's life): with EXP_PACKS=DIR, every sweep
# pack in DIR is unpacked into the registry first, and each sweep, once finished and its curve
# scored, is packed into DIR/SWEEP (`transfer pack --sweep`: rows only where the source is a
# shipped agent). Carry DIR to the next machine and run the same command there: finished sweeps
# are re-read, not run again.
set -euo pipefail
T=${TRANSFER:-.venv/bin/transfer}
PY=${PYTHON:-.venv/bin/python}
OUT=${EXP_OUT:-outputs/experiment}
DB="$OUT/runs.db"
BASELINE=${EXP_BASELINE:-pretrained:baseline-2m}
CODEBOOK=${EXP_CODEBOOK:-pretrained:codebook-2m}
LRS=${EXP_LRS:-1e-4,2e-4,3e-4,4e-4}
SEEDS=${EXP_SEEDS:-0,1,2}
LR_SEEDS=${EXP_LR_SEEDS:-0}
source "$(dirname "$0")/adapt-modes.sh"
adapt_set "${EXP_ADAPT:-rl}" EXP_ADAPT
STEPS=${EXP_ADAPT_STEPS:-100000}
# The lr is chosen on 100 val episodes: on 50, the screen's best checkpoint (9 of 50) could not be
# told from zero-shot (5 of 50, p = 0.29; docs/experiment.md). The curves' points are averaged
# over three seeds, so 50 each.
VAL=${EXP_VAL_EPISODES:-100}
CURVE=${EXP_CURVE_EPISODES:-50}
TEST=${EXP_TEST_EPISODES:-200}
# Two trials at once: 1.35x the trials' rate of one at a time here (benchmarks/sweep_jobs.py,
# docs/benchmarks.md); sweep.trial_threads gives each a share of the cores.
JOBS=${EXP_JOBS:-2}
PACKS=${EXP_PACKS:-}
mkdir -p "$OUT"
if [ -n "$PACKS" ]; then
  mkdir -p "$PACKS"
  for pack in "$PACKS"/*/; do
    [ -e "$pack/pack.json" ] && "$T" unpack "$pack" --db "$DB"
  done
fi

sweeps=()
curves=()
# The adaptation module's two sweeps first: they are the paper's claim, and the experiment spans
# sessions, so the comparison that matters most is the first one complete.
for freeze in policy,codebook none; do
  for source in "$BASELINE" "$CODEBOOK"; do
    log="$OUT/sweep-$(echo "$source" | tr ':/' '__')-$(echo "$freeze" | tr ',' '_').log"
    echo "== sweep: adapt $source to sapien-scenes, --freeze $freeze, lrs $LRS (chosen on seeds $LR_SEEDS), seeds $SEEDS, $STEPS steps a trial, ${EXP_ADAPT:-rl}"
    "$T" sweep --from "$source" --domain sapien-scenes --freeze "$freeze" --lrs "$LRS" --seeds "$SEEDS" --lr-seeds "$LR_SEEDS" \
      --set ppo.total_steps="$STEPS" --set run.checkpoint_every=$((STEPS / 5)) ${ADAPT_SET[@]+"${ADAPT_SET[@]}"} --val-episodes "$VAL" --test-episodes "$TEST" --jobs "$JOBS" --db "$DB" | tee "$log"
    sweep=$(grep -o 's-[0-9a-f]\{8\}' "$log" | tail -1)
    sweeps+=(--sweep "$sweep")
    best=$(grep -o 'best lr [^ ]*' "$log" | tail -1 | cut -d' ' -f3)
    mine=()
    for run in $(grep "^  lr $best seed " "$log" | grep -o 'r-[0-9a-f]\{8\}'); do mine+=("$DB#$run"); done
    curves+=("${mine[@]}")
    # Scored now, into the registry, so that the sweep's pack carries its curve (the plot below re-reads it).
    "$PY" probes/val_curve.py --runs "$(IFS=,; echo "${mine[*]}")" --episodes "$CURVE" --out "$OUT/curves/$sweep" > /dev/null
    if [ -n "$PACKS" ]; then
      # Always packed again (a pack made by hand before the sweep finished is replaced), written
      # aside and moved in, so that DIR never holds half a pack.
      rm -rf "$PACKS/.new-$sweep"
      "$T" pack --sweep "$sweep" --out "$PACKS/.new-$sweep" --db "$DB"
      rm -rf "$PACKS/$sweep"
      mv "$PACKS/.new-$sweep" "$PACKS/$sweep"
    fi
  done
done

echo "== the comparison table (sapien-scenes test episodes)"
"$T" export "${sweeps[@]}" --format md --db "$DB" | tee "$OUT/table.md"
"$T" export "${sweeps[@]}" --format latex --out "$OUT/table.tex" --db "$DB"
"$T" export "${sweeps[@]}" --format json --out "$OUT/table.json" --db "$DB"
"$T" plot "${sweeps[@]}" --out "$OUT/plots" --db "$DB"
echo "== adaptation curves: val SR and SPL of the best-lr trials at each checkpoint"
"$PY" probes/val_curve.py --runs "$(IFS=,; echo "${curves[*]}")" --episodes "$CURVE" --out "$OUT/adapt-val-curve"
echo "experiment outputs in $OUT/: table.md, table.tex, table.json, plots/*.png, adapt-val-curve.png, runs.db (transfer runs --db $DB)"
