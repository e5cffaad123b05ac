#!/bin/bash
# Viscosity from video: the §4.4 scene at known viscosities, simulated 1 s, filmed, and
# `rivulet run --fit-viscosity $FIT` (solver by default; no fine-tuning, one predicted frame).
#   bash bench/pipeline/viscosity.sh RIVULET_BINARY WORK_DIR
set -e
B=${1:-target/release/rivulet}
W=${2:-/tmp/rivulet_viscosity}
HERE=$(cd "$(dirname "$0")" && pwd)
CAM="$HERE/../../cameras/cube_obstacles.toml"
mkdir -p "$W"
for nu in 0.01 0.1 1.0 5.0; do
  D="$W/nu_$nu"
  mkdir -p "$D"
  $B scenes cube_obstacles | sed "s/^viscosity = 0.01/viscosity = $nu/" > "$D/scene.toml"
  grep -q "viscosity = $nu" "$D/scene.toml"
  if [ ! -f "$D/truth/fluid_00050.ply" ]; then
    rm -rf "$D/truth" "$D/video"
    $B --threads 2 simulate "$D/scene.toml" --out "$D/truth" --seconds 1 --fps 50 2>&1 | tail -1
    $B --threads 2 render "$D/truth" --camera "$CAM" --out "$D/video" 2>&1 | tail -1
  fi
  rm -rf "$D/run"
  $B --threads 2 run --frames "$D/video" --camera "$CAM" --scene "$D/scene.toml" --predict 1 \
    --out "$D/run" --background "$D/video/background/background.png" \
    --finetune-iterations 0 --fit-viscosity ${FIT:-solver} 2>&1 | grep -v "^stage" | tail -2
  python3 -c "import json; s=json.load(open('$D/run/summary.json')); print('nu $nu: estimate', s['viscosity_estimate'], 'ratio', s['viscosity_estimate'] / $nu, 'interval', s['viscosity_interval'], 'curve', [(c[0], round(c[1],5)) for c in s['finetune']['viscosity']['curve']])"
done
