#!/usr/bin/env bash
# Train the shipped pair: AVO and DeepVO by one recipe (the same settings but --model), side by
# side, one thread each. Two fixed rounds from the weights in the repository:
#   look   : edited pairs (static, static through random views, reversed, black, dropped frames)
#            and fast windows, so that neither the memory nor the scene layout predicts the motion;
#   settle : the same edits at a quarter of the learning rate without fast windows, so that the
#            speed comes back to the real one while the leak stays closed.
# Both rounds mirror half the windows and add a world with 2.5x the traffic.
# Rerun the script after an interruption: a finished round is skipped, an interrupted one resumes.
#   usage: benchmarks/train_shipped.sh [OUT_DIR]      (default runs/shipped; logs beside)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/shipped}
AVO_XAI=${AVO_XAI:-.venv/bin/avo-xai}
WEIGHTS=benchmarks/weights  # the first shipped pair (v1), trained from scratch: docs/training.md
mkdir -p "$OUT"

COMMON=(--config small --extra-seeds 2027,2028,2029x2.5 --min-len 1 --max-len 8 --batch-size 24
        --patience 12 --flip 0.5 --ema 0.995 --loss-weighting learned --weight-warmup 0
        --static-pairs 0.2 --static-views 0.8 --reversed-pairs 0.08 --black-pairs 0.04
        --drop-frames 0.1 --gray 0.3 --photometric 0.5 --lr-decay --threads 1)
LOOK=(--epochs 12 --lr 2e-4 --skip 0.25 --seed 40)
SETTLE=(--epochs 6 --lr 5e-5 --seed 41 --eval-seqs 03,04,05,06,07,10)

# one round of one model: skipped when finished (its history is written at the end), resumed when
# its training state is there, started otherwise
round() {
    local model=$1 name=$2 init=$3; shift 3
    local out="$OUT/$model-$name.pt"
    if [[ -f "$out.history.json" ]]; then  # written once, when the round ends
        echo "$(date -Is) $model $name: done already ($out)"; return 0
    fi
    local resume=(); [[ -f "$out.state" ]] && resume=(--resume)
    echo "$(date -Is) $model $name: $AVO_XAI train --model $model --init $init ${COMMON[*]} $* --out $out ${resume[*]}"
    "$AVO_XAI" train --model "$model" --init "$init" "${COMMON[@]}" "$@" --out "$out" "${resume[@]}"
}

pipeline() {
    local model=$1
    round "$model" look "$WEIGHTS/$model-small-v1.pt" "${LOOK[@]}"
    round "$model" settle "$OUT/$model-look.pt" "${SETTLE[@]}"
}

start=$(date +%s)
pipeline avo >>"$OUT/avo.log" 2>&1 & avo_pid=$!
pipeline deepvo >>"$OUT/deepvo.log" 2>&1 & deepvo_pid=$!
status=0
wait "$avo_pid" || status=$?
wait "$deepvo_pid" || status=$?
echo "both models: $(( ($(date +%s) - start) / 60 )) min, exit $status (logs in $OUT)"
exit "$status"
