#!/usr/bin/env bash
# Time per step and peak memory of the DFSPH solver from ~4k to ~64k fluid particles: the
# built-in dam break with the particle radius scaled (N ∝ r⁻³), 0.3 simulated seconds each.
# Usage: bash bench/scale.sh [THREADS]   (prints a markdown table; run on a quiet machine)
set -euo pipefail
cd "$(dirname "$0")/.."
threads="${1:-1}"
cargo build --release -q
bin=target/release/rivulet
tmp=$(mktemp -d)
echo "| radius (m) | fluid particles | boundary particles | steps | ms/step | µs per particle-step | peak RSS (MiB) |"
echo "|---|---|---|---|---|---|---|"
for r in 0.04 0.0315 0.025 0.0198 0.0157; do
  sed "s/^particle_radius = 0.025/particle_radius = $r/" scenes/dam_break.toml > "$tmp/scene.toml"
  /usr/bin/time -f "%M" -o "$tmp/rss" "$bin" --threads "$threads" simulate "$tmp/scene.toml" \
    --out "$tmp/out_$r" --seconds 0.3 --fps 10 >/dev/null 2>&1
  python3 - "$tmp/out_$r/summary.json" "$tmp/rss" "$r" <<'PY'
import json, sys
s = json.load(open(sys.argv[1])); rss = int(open(sys.argv[2]).read().split()[-1]) / 1024
print(f"| {sys.argv[3]} | {s['fluid_particles']} | {s['boundary_particles']} | {s['steps']} | "
      f"{s['ms_per_step']:.2f} | {s['us_per_particle_step']:.3f} | {rss:.0f} |")
PY
done
rm -rf "$tmp"
