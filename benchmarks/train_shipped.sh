#!/usr/bin/env bash
# Train the shipped pair: AVO and DeepVO by one recipe (the same settings but --model), side by
# side, one thread each, in five fixed rounds from the weights in the repository, each round the
# one that worked in the fine-tunes of docs/training.md, the same for both models:
#   pre    : a first, lighter round of edited pairs (static, reversed, black, dropped frames) at a
#            higher learning rate (round ft1): the AVO of the fine-tunes regained its accuracy only
#            after such a round before the full edits, which the second recipe lacked;
#   edits  : edited pairs (static, reversed, black, dropped frames, gray, photometric), so that
#            the memory cannot predict the motion (round ft3);
#   dense  : the same with a world of 2.5x the traffic, so that moving objects are common enough
#            to learn to discount (ft6);
#   fast   : windows at twice the speed and static pairs all seen through random views, which
#            closed DeepVO's leak on real frames (ft11a);
#   settle : the same at half the learning rate without fast windows, so that the speed comes
#            back to the real one while the leak stays closed (ft12a, ft13b).
# Every round mirrors half the windows (--flip 0.5: no left-right shortcut).
# Rerun the script after an interruption: a finished round is skipped, an interrupted one resumes.
# A round finished on another machine and committed under $ROUNDS (checkpoint
# and history, as the round wrote them) is taken from there, so that the recipe can span sessions.
# (The first recipe, two rounds with every edit at once, is the script at commit 445d888; the
# second, the last four rounds without pre, at commit b63b05a, its rounds in $WEIGHTS/rounds/.)
#   usage: benchmarks/train_shipped.sh [OUT_DIR]      (default runs/shipped-v3; logs beside)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/shipped-v3}
AVO_XAI=${AVO_XAI:-.venv/bin/avo-xai}
PYTHON=${PYTHON:-.venv/bin/python}
WEIGHTS=benchmarks/weights  # the first shipped pair (v1), trained from scratch: docs/training.md
ROUNDS=${ROUNDS:-$WEIGHTS/rounds/v3}  # finished rounds kept in the repository
mkdir -p "$OUT"

COMMON=(--config small --min-len 1 --max-len 8 --batch-size 24 --patience 12 --flip 0.5
        --ema 0.995 --loss-weighting learned --weight-warmup 0 --reversed-pairs 0.08
        --black-pairs 0.04 --drop-frames 0.1 --lr-decay --threads 1)
LOOKS=(--gray 0.3 --photometric 0.5)  # other cameras' looks, from the edits round on (as ft2-ft3)
PRE=(--epochs 12 --lr 3e-4 --seed 39 --extra-seeds 2027,2028 --static-pairs 0.08)
EDITS=(--epochs 12 --lr 2e-4 --seed 40 --extra-seeds 2027,2028 --static-pairs 0.15 "${LOOKS[@]}")
DENSE=(--epochs 8 --lr 1.5e-4 --seed 41 --extra-seeds 2027,2028,2029x2.5 --static-pairs 0.15
       "${LOOKS[@]}")
FAST=(--epochs 7 --lr 1e-4 --seed 42 --extra-seeds 2027,2028,2029x2.5 --static-pairs 0.3
      --static-views 1 --skip 0.25 "${LOOKS[@]}")
SETTLE=(--epochs 7 --lr 5e-5 --seed 43 --extra-seeds 2027,2028,2029x2.5 --static-pairs 0.3
        --static-views 1 --eval-seqs 03,04,05,06,07,10 "${LOOKS[@]}")

# one round of one model: skipped when finished (its history is written at the end), resumed when
# its training state is there, started otherwise
round() {
    local model=$1 name=$2 init=$3; shift 3
    local out="$OUT/$model-$name.pt" kept="$ROUNDS/$model-$name.pt"
    if [[ ! -f "$out.history.json" && -f "$kept.history.json" ]]; then
        cp "$kept" "$out" && cp "$kept.history.json" "$out.history.json"
        echo "$(date -Is) $model $name: taken from $kept"
    fi
    if [[ -f "$out.history.json" ]]; then  # written once, when the round ends
        echo "$(date -Is) $model $name: done already ($out)"; return 0
    fi
    local resume=(); [[ -f "$out.state" ]] && resume=(--resume)
    echo "$(date -Is) $model $name: $AVO_XAI train --model $model --init $init ${COMMON[*]} $* --out $out ${resume[*]}"
    "$AVO_XAI" train --model "$model" --init "$init" "${COMMON[@]}" "$@" --out "$out" "${resume[@]}"
}

pipeline() {
    local model=$1
    round "$model" pre "$WEIGHTS/$model-small-v1.pt" "${PRE[@]}"
    round "$model" edits "$OUT/$model-pre.pt" "${EDITS[@]}"
    round "$model" dense "$OUT/$model-edits.pt" "${DENSE[@]}"
    round "$model" fast "$OUT/$model-dense.pt" "${FAST[@]}"
    round "$model" settle "$OUT/$model-fast.pt" "${SETTLE[@]}"
}

# render the four training worlds first, two at a time: the trainers would otherwise wait on one
# another's render of the same world
render() {  # numpy in one thread a process: two processes share the two cores
    OMP_NUM_THREADS=1 \
    "$PYTHON" -c "import sys; from avo_xai.data.builtin import ensure_builtin
for w in sys.argv[1:]:
    seed, _, k = w.partition('x'); ensure_builtin(['00','01','02','08','09'], progress=False,
        **({'seed': int(seed), 'traffic': float(k or 1)} if seed != 'builtin' else {}))" "$@"
}

start=$(date +%s)
render builtin 2027 >>"$OUT/render.log" 2>&1 & r1=$!
render 2028 2029x2.5 >>"$OUT/render.log" 2>&1 & r2=$!
wait "$r1"; wait "$r2"
echo "$(date -Is) worlds rendered: $(( ($(date +%s) - start) / 60 )) min"
pipeline avo >>"$OUT/avo.log" 2>&1 & avo_pid=$!
pipeline deepvo >>"$OUT/deepvo.log" 2>&1 & deepvo_pid=$!
status=0
wait "$avo_pid" || status=$?
wait "$deepvo_pid" || status=$?
echo "both models: $(( ($(date +%s) - start) / 60 )) min, exit $status (logs in $OUT)"
exit "$status"
