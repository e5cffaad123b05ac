#!/usr/bin/env bash
# Leave-one-clip-out mask IoU of the learned segmenter over the tune clips, as
# bench/pathtraced/results.md reports it: for each tune clip, a model trained on the other
# tune clips (plus any EXTRA clip folders, e.g. rivulet's own renders) scores the one left out.
#   bench/pathtraced/leave_one_out.sh OUT_DIR [EXTRA_CLIP_DIR ...]
# TUNE="clear_block ..." overrides the list (the five first tune clips: the 0.638 figure).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:?usage: leave_one_out.sh OUT_DIR [EXTRA_CLIP_DIR ...]}
shift
RIVULET=${RIVULET:-target/release/rivulet}
C=bench/pathtraced/clips
TUNE=${TUNE:-"clear_block clear_hemisphere clear_throw tinted_hemisphere opaque_wedge clear_donut clear_wedge clear_lob tinted_throw opaque_block"}
mkdir -p "$OUT"
for out in $TUNE; do
  train=()
  for c in $TUNE; do [ "$c" != "$out" ] && train+=("$C/$c"); done
  "$RIVULET" train-segment --clips "${train[@]}" "$@" --out "$OUT/without_$out.safetensors" --force > /dev/null
  "$RIVULET" eval-recon --clips "$C/$out" --segment learned --segment-model "$OUT/without_$out.safetensors" \
      --no-emd --no-learned --work "$OUT/work" --json "$OUT/$out.json" --force > /dev/null
  python3 -c "import json,sys; print(sys.argv[1], round(json.load(open(sys.argv[2]))[0]['mask_iou'], 3))" "$out" "$OUT/$out.json"
done
