#!/usr/bin/env bash
# The GPU training recipe (training/configs/msaff-gpu.toml), in two halves.
#
#   training/gpu_recipe.sh prepare   here: copies the three training scenes (never cones) into
#                                    .gpu-data/ (git-ignored), since the device gets no ../shared
#   training/gpu_recipe.sh run       on the device machine, through the device tool:
#       run(command="bash training/gpu_recipe.sh run", carry=[".gpu-data"], timeout_s=600)
#                                    trains for at most max_minutes (7), then leaves the run's
#                                    last.pt, metrics.jsonl, config.json and log under $OUT/run
#
# Back here: python -m training select <files_at>/run/last.pt --reference ncc msaff, then
# python -m training export <files_at>/run/last.pt --out models (see docs/training.md).
# A run cut short resumes: put its last.pt back under runs/<name>/ and train with --out there.
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-}" in
prepare)
    src="${DEEPSIM_SHARED:-../shared}/data/middlebury-v2"
    mkdir -p .gpu-data/middlebury-v2
    for scene in tsukuba venus teddy; do
        cp -r "$src/$scene" .gpu-data/middlebury-v2/
    done
    du -sh .gpu-data
    ;;
run)
    : "${OUT:?run this on the device machine, where OUT is set}"
    export PYTHONUNBUFFERED=1
    nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
    python3 -c 'import torch; assert torch.cuda.is_available(), "no CUDA device"; print("torch", torch.__version__)'
    mkdir -p "$OUT/run"
    python3 -m training train --config training/configs/msaff-gpu.toml --out "$OUT/run" 2>&1 | tee "$OUT/run/log"
    ;;
*)
    echo "usage: $0 prepare|run" >&2
    exit 2
    ;;
esac
