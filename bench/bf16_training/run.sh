#!/usr/bin/env bash
# bf16 against f32 products in training, the same data, seed and samples
# (bench/results_train_speed.md, "Does bf16 train as well as f32?").
#   bench/bf16_training/run.sh RIVULET_BINARY DATA_DIR OUT_DIR
set -euo pipefail
bin=${1:?rivulet binary}
data=${2:?dataset folder, e.g. data/default}
out=${3:?output folder}
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$out"
for p in f32 bf16; do
    # From scratch: the default schedule, 300 of its 1,800 iterations.
    "$bin" train --data "$data" --out "$out/scratch_$p.safetensors" \
        --config "$here/scratch_$p.toml" --stop-after 300 --force 2>&1 | tee "$out/scratch_$p.log"
    # Fine-tuning the shipped default-cconv at its final learning rate.
    "$bin" train --data "$data" --out "$out/finetune_$p.safetensors" \
        --config "$here/finetune_$p.toml" --init models/cconv_next.safetensors --force \
        2>&1 | tee "$out/finetune_$p.log"
    "$bin" eval --model "$out/finetune_$p.safetensors" --data "$data" \
        --json "$out/finetune_$p.eval.json"
done
grep -h "validation" "$out"/*.log
