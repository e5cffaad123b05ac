#!/bin/bash
# What follows the longer CConv run of models/cconv_long.toml, in order, before its models
# may replace the shipped ones (docs/learned-solvers.md, "The longer run"):
#
#   1. finish the run (it resumes bit for bit from the committed checkpoint), and compare it
#      with the shipped models;
#   2. fine-tune it end to end with default-energy's recipe (models/energy_long.toml: 200
#      iterations, f32 products, the solver it was trained with), then set the copy's
#      stopping rule and skin to today's defaults as the shipped energy model's were; and
#      its --method cconv twin (same file, start and samples), the fair baseline;
#   3. Table 3 on the validation scenes and on the held-out scenes of bench/unseen/;
#   4. 250-frame rollouts of every built-in scene.
#
#   [BIN=target/release/rivulet] [DATA=data/default] [UNSEEN=unseen] [OUT=out/after_long] \
#       bash bench/after_long_run.sh
#
# UNSEEN is made once by
#   rivulet dataset --out unseen --scenes bench/unseen/blob_ramp.toml \
#       bench/unseen/round_tank.toml bench/unseen/double_dam.toml
# Each training step resumes its own checkpoint when rerun, so the script can be killed and
# started again. About an hour of the 2-core machine after the run itself (estimated from
# the times of the same steps for cconv_next; not run end to end yet).
set -euo pipefail
BIN=${BIN:-target/release/rivulet}
DATA=${DATA:-data/default}
UNSEEN=${UNSEEN:-unseen}
OUT=${OUT:-out/after_long}
mkdir -p "$OUT"

train() { # OUT_FILE INIT ARGS...: trains from INIT, or resumes the checkpoint it left
  local out=$1 init=$2; shift 2
  if [ -e "$out.ckpt.safetensors" ]; then
    "$BIN" train --out "$out" --resume "$@"
  else
    "$BIN" train --out "$out" --init "$init" "$@"
  fi
}

# 1.
"$BIN" train --data "$DATA" --out models/cconv_long.safetensors \
  --config models/cconv_long.toml --resume

# The finished run beside the shipped models first, on both sets of scenes: a few minutes,
# and enough to tell whether it may replace default-cconv.
for set in val:"$DATA" unseen:"$UNSEEN"; do
  "$BIN" compare --models default-cconv models/cconv_long.safetensors default-energy \
    --data "${set#*:}" --json "$OUT/cconv_${set%%:*}.json" | tee "$OUT/cconv_${set%%:*}.md"
done

# 2.
if [ ! -e "$OUT/energy.safetensors" ]; then
  train "$OUT/energy_trained.safetensors" models/cconv_long.safetensors --data "$DATA" \
    --config models/energy_long.toml --method energy
  python3 bench/solver_variant.py "$OUT/energy_trained.safetensors" "$OUT/energy.safetensors" \
    c_threshold_per_particle=1e-6 skin=0.00625
fi
train "$OUT/twin.safetensors" models/cconv_long.safetensors --data "$DATA" \
  --config models/energy_long.toml --method cconv

# 3.
models=(default-cconv models/cconv_long.safetensors "$OUT/twin.safetensors" default-energy
  "$OUT/energy.safetensors")
"$BIN" compare --models "${models[@]}" --data "$DATA" --json "$OUT/val.json" --svg "$OUT/val_svg" \
  | tee "$OUT/val.md"
"$BIN" compare --models "${models[@]}" --data "$UNSEEN" --json "$OUT/unseen.json" \
  --svg "$OUT/unseen_svg" | tee "$OUT/unseen.md"

# 4.
THREADS=2 bash bench/stability.sh "$BIN" 250 models/cconv_long.safetensors \
  "$OUT/energy.safetensors" | tee "$OUT/stability.md"
