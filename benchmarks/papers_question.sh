#!/usr/bin/env bash
# The paper's question on the shipped pair, every result the README's table quotes, written into
# benchmarks/results/ (issue 35, item 4). Built-in 07 frames 100:150 unless said otherwise:
#   trust/07                 input dependence, memory (jointly and by intervention), lags 8,
#                            moving-object share, sanity, faithfulness (`avo-xai trust`)
#   counterfactual/07        removing and freezing the moving objects, state of the original drive
#   counterfactual/07-all    the whole drive re-rendered without them, each model's own context
#   consistency/07-<method>  the moving-object share with the method that agrees best with the
#                            interventions (METHOD, default input_x_gradient)
#   agreement_<LABEL>/       each object removed alone, ig / saliency / input x gradient scored
#                            (benchmarks/agreement_bench.py, which also times it)
# usage: benchmarks/papers_question.sh [LABEL] [METHOD]      (LABEL default: shipped)
# Reruns replace these folders (avo-xai replaces only its own results of the same kind).
set -euo pipefail
cd "$(dirname "$0")/.."
LABEL=${1:-shipped}
METHOD=${2:-input_x_gradient}
AVO_XAI=${AVO_XAI:-.venv/bin/avo-xai}
PYTHON=${PYTHON:-.venv/bin/python}
R=benchmarks/results
FRAMES=(--seq 07 --frames 100:150 --models avo,deepvo)

step() { echo "$(date -Is) $*"; "$@"; }

step "$AVO_XAI" trust "${FRAMES[@]}" --methods ig,saliency,input_x_gradient --road-every 10 --curve-steps 10 \
    --n-random 2 --lags 8 --agreement-objects 0 --out "$R/trust/07"
step "$AVO_XAI" counterfactual "${FRAMES[@]}" --edit remove-moving --edit freeze-moving --out "$R/counterfactual/07"
step "$AVO_XAI" counterfactual --seq 07 --frames all --models avo,deepvo --edit remove-moving --context edited \
    --out "$R/counterfactual/07-all"
step "$AVO_XAI" consistency "${FRAMES[@]}" --method "$METHOD" --out "$R/consistency/07-$METHOD"
step "$PYTHON" benchmarks/agreement_bench.py --label "$LABEL"
echo "$(date -Is) done: $R/{trust/07,counterfactual/07,counterfactual/07-all,consistency/07-$METHOD,agreement_$LABEL}"
