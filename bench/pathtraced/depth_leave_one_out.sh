#!/usr/bin/env bash
# Leave-one-clip-out Chamfer distance of the learned reconstruction over tune clips, as
# bench/pathtraced/results.md reports it: for each clip of TUNE, a depth model trained on
# the other tune clips plus rivulet's own renders (OWN, from `make_clips.py --renderer
# rivulet`) reconstructs the one left out, with the masks of --segment SEGMENT.
#   bench/pathtraced/depth_leave_one_out.sh OUT_DIR OWN_CLIPS_DIR [SEGMENT]
# RIVULET=path/to/binary picks the build (to compare training recipes side by side);
# EXTRA="clip ..." adds more tune clips to every training.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:?usage: depth_leave_one_out.sh OUT_DIR OWN_CLIPS_DIR [SEGMENT]}
OWN=${2:?usage: depth_leave_one_out.sh OUT_DIR OWN_CLIPS_DIR [SEGMENT]}
SEGMENT=${3:-learned}
RIVULET=${RIVULET:-target/release/rivulet}
C=bench/pathtraced/clips
ALL="clear_block clear_hemisphere clear_throw tinted_hemisphere opaque_wedge clear_donut clear_wedge clear_lob tinted_throw opaque_block"
TUNE=${TUNE:-"clear_donut clear_wedge clear_lob tinted_throw opaque_block"}
mkdir -p "$OUT"
for out in $TUNE; do
  train=("$OWN"/*)
  for c in $ALL ${EXTRA:-}; do [ "$c" != "$out" ] && train+=("$C/$c"); done
  "$RIVULET" train-recon --clips "${train[@]}" --out "$OUT/without_$out.safetensors" --force > /dev/null
  "$RIVULET" eval-recon --clips "$C/$out" --segment "$SEGMENT" --recon-model "$OUT/without_$out.safetensors" \
      --no-emd --work "$OUT/work" --json "$OUT/$out.json" --force > /dev/null
  python3 - "$out" "$OUT/$out.json" <<'PY'
import json, sys
rows = {r["row"]: r["chamfer_m2"] * 1e3 for r in json.load(open(sys.argv[2]))}
print(sys.argv[1], " ".join(f"{k} {rows[k]:.2f}" for k in ("raw", "learned", "learned+MLS+outlier")))
PY
done
