#!/bin/bash
# 250-frame rollouts of every shipped scene, without --project-boundary, for each model
# given: frames reached, penetrations, density error and ms per step (the summary line of
# `rivulet predict`). Writes a markdown table to stdout; the frames go to a scratch folder.
#
#   [THREADS=N] bench/stability.sh BINARY FRAMES MODEL... > table.md
set -u
bin=$1; frames=$2; shift 2
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
echo "| scene | model | result |"
echo "|---|---|---|"
for scene in dam_break cube_obstacles falling_block falling_hemisphere falling_donut falling_wedge; do
  for model in "$@"; do
    out="$scratch/$scene"
    line=$("$bin" predict --threads "${THREADS:-2}" --model "$model" --scene "$scene" --frames "$frames" \
      --out "$out" --force 2>&1 | grep -E "frames of|diverged|error" | tr '\n' ' ')
    echo "| $scene | $model | $line |"
    rm -rf "$out"
  done
done
