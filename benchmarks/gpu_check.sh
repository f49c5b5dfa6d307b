#!/usr/bin/env bash
# The CUDA paths none of us has run, in one script of at most 8 minutes on one GPU.
#
#   benchmarks/gpu_check.sh                 on a machine with CUDA: writes benchmarks/results/gpu_*.json
#   benchmarks/gpu_check.sh --dry-run       the same steps on the CPU at toy sizes, into a temporary
#                                           folder (or --out DIR): what the test suite runs
#
# Steps, each recorded as gpu_<step>.json (command, seconds, exit status, what it measured):
#   env        torch, CUDA, cuDNN, the device
#   train      avo-xai train of the paper-size AVO for one short epoch with --tf32
#   evaluate   avo-xai evaluate of the paper-size AVO at 218x720 on a rendered sequence
#   saliency   avo-xai saliency of it, 5 frames, 50 steps: seconds a frame
#   ig_bench   the engine against naive captum side by side (benchmarks/ig_bench.py); it fails on its
#              agreement targets, whose ratio to naive captum it judges only above a float32 floor
#              (at the dry run's toy size both distances are rounding, and the absolute target is
#              what that size can show)
#   deepvo_pytorch  DeepVO-pytorch's LSTM under cuDNN (saliency needs its backward)
#   ray        a 1-worker Ray run with num_gpus=1 (avo-xai saliency --workers 1)
#   trust      avo-xai trust on 3 frames
# and gpu_check.json, the summary. The script exits non-zero if any step failed.
set -uo pipefail
cd "$(dirname "$0")/.."

DRY=0
OUT=""
while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) DRY=1 ;;
        --out) OUT="$2"; shift ;;
        -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
        *) echo "gpu_check.sh: unknown argument $1; use --dry-run or --out DIR" >&2; exit 2 ;;
    esac
    shift
done

PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
if [ "$DRY" = 1 ]; then
    DEVICE=cpu CONFIG=tiny SIZE=32x96 SYNTH=64x208 FRAMES=2 STEPS=4 SEQ_FRAMES=40 DVP_SIZE=64x192
    TRUST_ARGS="--steps 4 --sanity-frames 1 --sanity-steps 2 --curve-steps 3 --n-random 1 --road-every 100 --no-memory"
    BENCH_ARGS="--repeats 1 --rules-max-steps 8 --frames 1 --threads 1"
    OUT=${OUT:-$(mktemp -d)}
else
    if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
        echo "gpu_check.sh: no CUDA device here; run it on a GPU machine, or pass --dry-run for the CPU rehearsal" >&2
        exit 2
    fi
    DEVICE=cuda CONFIG=paper SIZE=218x720 SYNTH=218x720 FRAMES=5 STEPS=50 SEQ_FRAMES=60 DVP_SIZE=184x608
    TRUST_ARGS=""
    BENCH_ARGS="--repeats 2 --rules-max-steps 256 --frames 2"
    OUT=${OUT:-benchmarks/results}
fi
mkdir -p "$OUT"
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
export AVO_XAI_CACHE="$WORK/cache" PYTHONUNBUFFERED=1
AVO=("$PY" -c "import sys; from avo_xai.cli.main import main; sys.exit(main(sys.argv[1:]))")
FAILED=0

# record NAME EXTRA_JSON_PYTHON -- COMMAND...: run COMMAND, time it, write $OUT/gpu_NAME.json
record() {
    local name=$1 extra=$2; shift 3
    local t0 t1 rc
    t0=$(date +%s.%N)
    "$@" > "$WORK/$name.log" 2>&1
    rc=$?
    t1=$(date +%s.%N)
    [ $rc = 0 ] || { FAILED=1; echo "gpu_check.sh: step $name failed (exit $rc); its output:" >&2; tail -20 "$WORK/$name.log" >&2; }
    "$PY" - "$OUT/gpu_$name.json" "$name" "$rc" "$t0" "$t1" "$DEVICE" "$WORK" "$extra" "$WORK/$name.log" "$@" <<'EOF'
import json, sys
path, name, rc, t0, t1, device, work, extra, log = sys.argv[1:10]
command = [a.replace(work, "$WORK") for a in sys.argv[10:]]
record = {"step": name, "device": device, "exit_status": int(rc), "seconds": round(float(t1) - float(t0), 2),
          "command": " ".join(command)}
if int(rc) == 0 and extra:
    record.update(eval(extra, {"json": json, "work": work}))  # the step's own figures, read from its outputs
record["output_tail"] = open(log, errors="replace").read().replace(work, "$WORK")[-1500:]
json.dump(record, open(path, "w"), indent=1)
EOF
    echo "$name: exit $rc, $(python3 -c "print(round($t1 - $t0, 1))") s"
}

# -- env ------------------------------------------------------------------------------------------------
record env "" -- "$PY" -c "
import json, torch
info = {'torch': torch.__version__, 'cuda': torch.version.cuda, 'cuda_available': torch.cuda.is_available(),
        'cudnn': torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
        'device_name': torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'cpu'}
print(json.dumps(info))"

# -- data and models made here (no download): a rendered world, the paper-size AVO, a DeepVO-pytorch file
"${AVO[@]}" synth --out "$WORK/data" --seqs 00,07 --frames "$SEQ_FRAMES" --size "$SYNTH" --workers 2 > "$WORK/synth.log" 2>&1 \
    || { echo "gpu_check.sh: rendering the test world failed:" >&2; tail -5 "$WORK/synth.log" >&2; exit 1; }
"$PY" - "$WORK" "$CONFIG" "$SIZE" "$DVP_SIZE" <<'EOF' || { echo "gpu_check.sh: building the test models failed" >&2; exit 1; }
import sys
import numpy as np, torch
from avo_xai.models import CONFIGS, VONet
from avo_xai.models.deepvo_pytorch import DeepVOPytorchNet
from avo_xai.models.vonet.checkpoint import save_checkpoint
work, config, size, dvp = sys.argv[1], sys.argv[2], tuple(map(int, sys.argv[3].split("x"))), tuple(map(int, sys.argv[4].split("x")))
torch.manual_seed(0)
model = VONet("avo", CONFIGS[config].with_input_size(size))
with torch.no_grad():  # BatchNorm statistics of image-like input, attention on: outputs depend on the frames
    for bn in (m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)):
        bn.reset_running_stats(); bn.momentum = None
    model.train(); model(torch.rand(1, 3, 6, *size) - 0.5); model.eval()
    if model.attention is not None:
        model.attention.gamma.fill_(0.5)
model.set_target_statistics(torch.tensor([0, 0, 0.8, 0, 0, 0.0]), torch.tensor([0.05, 0.02, 0.4, 0.004, 0.02, 0.004]))
save_checkpoint(f"{work}/avo-{config}.pt", model, np.array([0, 0, 0.8, 0, 0, 0.0]), np.diag([0.05, 0.02, 0.4, 0.004, 0.02, 0.004]) ** 2,
                {"data": "random weights (gpu_check.sh)"})
torch.save(DeepVOPytorchNet(dvp).state_dict(), f"{work}/deepvo-pytorch.pth")
EOF
AVO_CKPT="$WORK/avo-$CONFIG.pt"

# -- the steps ------------------------------------------------------------------------------------------
TF32=""; [ "$DEVICE" = cuda ] && TF32="--tf32"
record train "{'trained': True}" -- "${AVO[@]}" train --model avo --config "$CONFIG" --input-size "$SIZE" \
    --kitti-root "$WORK/data" --train-seqs 00 --epochs 1 --batch-size 2 --min-len 2 --max-len 3 --device "$DEVICE" \
    $TF32 --out "$WORK/trained.pt"
record evaluate "{'t_rel_percent': json.load(open(work + '/eval/metrics.json'))}" -- "${AVO[@]}" evaluate --seq 07 \
    --kitti-root "$WORK/data" --models "$AVO_CKPT" --device "$DEVICE" --out "$WORK/eval"
record saliency "{'timings': json.load(open(work + '/sal/manifest.json'))['timings']}" -- "${AVO[@]}" saliency --seq 07 \
    --frames "1:$((1 + FRAMES))" --kitti-root "$WORK/data" --models "$AVO_CKPT" --steps "$STEPS" --device "$DEVICE" \
    --no-cache --out "$WORK/sal"
record ig_bench "{'ig_bench': json.load(open(work + '/ig_bench.json'))}" -- "$PY" benchmarks/ig_bench.py --model random \
    --config "$CONFIG" --size "$SIZE" --steps "$STEPS" --device "$DEVICE" $BENCH_ARGS --json "$WORK/ig_bench.json" \
    --md "$WORK/ig_bench.md"
record deepvo_pytorch "{'timings': json.load(open(work + '/dvp/manifest.json'))['timings']}" -- "${AVO[@]}" saliency \
    --seq 07 --frames 1:3 --kitti-root "$WORK/data" --models "deepvo-pytorch:$WORK/deepvo-pytorch.pth:$DVP_SIZE" \
    --steps 8 --device "$DEVICE" --no-cache --out "$WORK/dvp"
if "$PY" -c "import ray" 2>/dev/null; then
    record ray "{'shards': len(json.load(open(work + '/ray/manifest.json'))['shards'])}" -- "${AVO[@]}" saliency \
        --seq 07 --frames 1:3 --kitti-root "$WORK/data" --models "$AVO_CKPT" --steps 8 --device "$DEVICE" --workers 1 \
        --no-cache --out "$WORK/ray"
else
    echo '{"step": "ray", "skipped": "ray is not installed (pip install avo-xai[cluster])"}' > "$OUT/gpu_ray.json"
    echo "ray: skipped (not installed)"
fi
record trust "{'checks': sorted({r.split(',')[2] for r in open(work + '/trust/trust.csv').read().splitlines()[1:]})}" -- \
    "${AVO[@]}" trust --seq 07 --frames 1:4 --kitti-root "$WORK/data" --models "$AVO_CKPT" --device "$DEVICE" \
    $TRUST_ARGS --out "$WORK/trust"

"$PY" - "$OUT" "$DRY" <<'EOF'
import glob, json, os, sys
out, dry = sys.argv[1], sys.argv[2] == "1"
steps = [json.load(open(p)) for p in sorted(glob.glob(os.path.join(out, "gpu_*.json"))) if not p.endswith("gpu_check.json")]
summary = {"dry_run": dry, "steps": {s["step"]: {k: s.get(k) for k in ("exit_status", "seconds", "skipped")} for s in steps},
           "failed": [s["step"] for s in steps if s.get("exit_status", 0) != 0]}
json.dump(summary, open(os.path.join(out, "gpu_check.json"), "w"), indent=1)
print(f"wrote {len(steps)} step records and gpu_check.json to {out}" + (" (dry run on the CPU)" if dry else ""))
EOF
exit $FAILED
