#!/usr/bin/env bash
# The prepared GPU run of issue 10 (a few minutes on one GPU): imagination at the ivideogpt
# preset (12 layers, width 768, 12 heads; 64 tokens per frame) in fp32 and under bf16
# autocast, batch 1 (ms per imagined frame = 1000 / frames/s) and batch 256, against the
# iVideoGPT peer and today's token-decoded model, plus the training-step ratios.
#
#   bash benchmarks/gpu_imagination.sh [OUT_DIR]        # needs pip install -e ".[bench]"
set -euo pipefail
out=${1:-outputs/gpu_benchmarks}
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/gpu.txt"
for cast in none bf16; do
  python benchmarks/imagination_throughput.py --size ivideogpt --device cuda --batches 1 256 \
    --repeats 3 --no-env --autocast "$cast" --json "$out/imagination_ivideogpt_$cast.json" \
    | tee "$out/imagination_ivideogpt_$cast.txt"
done
python benchmarks/loss_step_time.py --size small --device cuda --batch 16 --repeats 5 --steps 10 \
  | tee "$out/loss_step_time_small.txt"
