#!/usr/bin/env bash
# The learned segmenters on a half split of the tune clips, as bench/pathtraced/results.md
# reports it: the per-pixel network and the convolutional network are each trained on five
# tune clips and scored, alone and averaged, on the other five, before and after the mask
# clean-up, and for several openings and closings.
#   bench/pathtraced/segment_split.sh OUT_DIR
# About 20 minutes on 2 cores (the convolutional trainings).
#   EXTRA="clip ..." bench/pathtraced/segment_split.sh OUT_DIR
# adds those tune clips to the training half (the same five scored clips) and trains and
# scores only the shipped recipe: the per-pixel network, the 4,000-step U-Net and their mean,
# with the shipped clean-up (no opening, a closing of radius 1). About 25 minutes.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:?usage: segment_split.sh OUT_DIR}
RIVULET=${RIVULET:-target/release/rivulet}
cargo build --release -p rivulet-vision --example segment_iou
IOU=target/release/examples/segment_iou
C=bench/pathtraced/clips
TRAIN="clear_block clear_hemisphere tinted_hemisphere opaque_wedge clear_wedge"
TEST="clear_lob clear_throw clear_donut tinted_throw opaque_block"
train=(); for c in $TRAIN; do train+=("$C/$c"); done
test=(); for c in $TEST; do test+=("$C/$c"); done
mkdir -p "$OUT"
if [[ -n "${EXTRA:-}" ]]; then
  for c in $EXTRA; do train+=("$C/$c"); done
  "$RIVULET" train-segment --network pixel --clips "${train[@]}" --out "$OUT/pixel.safetensors" --force
  "$RIVULET" train-segment --network unet --clips "${train[@]}" --out "$OUT/unet.safetensors" --force
  for m in "$OUT/pixel.safetensors" "$OUT/unet.safetensors" "$OUT/unet.safetensors,$OUT/pixel.safetensors"; do
    echo "== $m"
    OPEN=0 CLOSE=1 "$IOU" "$m" "${test[@]}"
  done
  exit 0
fi
"$RIVULET" train-segment --network pixel --clips "${train[@]}" --out "$OUT/pixel.safetensors" --force
"$RIVULET" train-segment --network unet --clips "${train[@]}" --iterations 1500 --crop 96 \
    --out "$OUT/unet_1500.safetensors" --force
"$RIVULET" train-segment --network unet --clips "${train[@]}" --iterations 4000 --crop 128 \
    --out "$OUT/unet.safetensors" --force
# The table's columns, with the clean-up of the time (an opening of radius 1, a closing of 2).
for m in "$OUT/pixel.safetensors" "$OUT/unet_1500.safetensors" "$OUT/unet.safetensors" \
    "$OUT/unet.safetensors,$OUT/pixel.safetensors"; do
  echo "== $m"
  OPEN=1 CLOSE=2 "$IOU" "$m" "${test[@]}"
done
for oc in "1 2" "1 1" "1 3" "0 0" "0 1" "0 2"; do
  set -- $oc
  echo "== averaged, opening $1, closing $2"
  OPEN=$1 CLOSE=$2 "$IOU" "$OUT/unet.safetensors,$OUT/pixel.safetensors" "${test[@]}" | tail -1
done
