#!/bin/bash
# Prediction against ground truth, with and without fine-tuning, with and without the
# constraint solve and the boundary projection, and with the CConv model and the solve after
# it (no end-to-end training), on the §4.4 scene and on two scenes in no training set.
#   bash bench/pipeline/compare.sh RIVULET_BINARY WORK_DIR
# Each scene: the reference solver simulates 1 s, `render` films it, the solver goes on to
# 4 s (the truth), then `rivulet run` predicts 150 frames (3 s) in six variants.
set -e
B=${1:-target/release/rivulet}
W=${2:-/tmp/rivulet_compare}
HERE=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$W"
for scene in cube_obstacles "$HERE/sphere_hemisphere.toml" "$HERE/column_torus.toml"; do
  name=$(basename "$scene" .toml)
  D="$W/$name"
  if [ ! -f "$D/truth/fluid_00200.ply" ]; then
    rm -rf "$D"; mkdir -p "$D"
    $B --threads 2 simulate "$scene" --out "$D/truth" --seconds 1 --fps 50
    $B --threads 2 render "$D/truth" --camera "$HERE/../../cameras/cube_obstacles.toml" --out "$D/video"
    $B --threads 2 simulate "$scene" --out "$D/truth" --seconds 4 --fps 50 --resume
  fi
  for v in "ft20:--finetune-iterations 20" "ft0:--finetune-iterations 0" \
      "ft20_noproj:--finetune-iterations 20 --no-project-boundary" \
      "ft20_cconv:--finetune-iterations 20 --no-constrain --no-project-boundary" \
      "ft20_cconv_solve:--finetune-iterations 20 --model default-cconv" \
      "ft20_relax:--finetune-iterations 20 --relax"; do
    tag=${v%%:*}; flags=${v#*:}
    rm -rf "$D/run_$tag"
    $B --threads 2 run --frames "$D/video" --camera "$HERE/../../cameras/cube_obstacles.toml" \
      --scene "$scene" --predict 150 --out "$D/run_$tag" --truth "$D/truth" \
      --background "$D/video/background/background.png" $flags 2>&1 | grep -v "^stage" | tail -3
  done
done
python3 "$HERE/table.py" "$W"
