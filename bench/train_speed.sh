#!/usr/bin/env bash
# Training throughput, old binary against new, interleaved (the machine is shared and
# noisy, so the figure is the ratio of medians of alternating runs).
#
#   bench/train_speed.sh OLD_BINARY NEW_BINARY DATA_DIR [ITERATIONS=30] [ROUNDS=3]
#
# Each run is `rivulet train` on the default configuration (batch 4, the default network)
# for ITERATIONS iterations (`--stop-after`), timed from start to exit (dataset loading
# and the final checkpoint included, the same for both). Prints a markdown table.
set -euo pipefail
old=${1:?old binary}
new=${2:?new binary}
data=${3:?dataset folder}
iters=${4:-30}
rounds=${5:-3}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

run() { # binary label
    local start end cpu
    start=$(date +%s.%N)
    if command -v perf >/dev/null; then
        cpu=$(perf stat -x, -e task-clock "$1" train --data "$data" --out "$tmp/m.safetensors" \
            --stop-after "$iters" --force 2>&1 >/dev/null | awk -F, '/task-clock/ {printf "%.1f", $1 / 1000}')
    else
        "$1" train --data "$data" --out "$tmp/m.safetensors" --stop-after "$iters" --force >/dev/null 2>&1
        cpu=-
    fi
    end=$(date +%s.%N)
    echo "$2 $(echo "$end - $start" | bc -l) $cpu" >>"$tmp/runs"
}

for ((r = 1; r <= rounds; r++)); do
    run "$old" old
    run "$new" new
done

echo "| run | binary | wall s | it/s | CPU s (task-clock) |"
echo "|---|---|---|---|---|"
awk -v it="$iters" '{ n++; printf "| %d | %s | %.1f | %.3f | %s |\n", n, $1, $2, it / $2, $3 }' "$tmp/runs"
median() { sort -g | awk '{ v[NR] = $1 } END { print (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2 }'; }
old_med=$(awk '$1 == "old" { print $2 }' "$tmp/runs" | median)
new_med=$(awk '$1 == "new" { print $2 }' "$tmp/runs" | median)
echo
echo "$iters iterations, $rounds rounds: median wall old ${old_med} s, new ${new_med} s;" \
    "iterations/s new / old = $(echo "$old_med / $new_med" | bc -l | xargs printf '%.2f')"
if awk '$3 == "-" { exit 1 }' "$tmp/runs"; then
    old_cpu=$(awk '$1 == "old" { print $3 }' "$tmp/runs" | median)
    new_cpu=$(awk '$1 == "new" { print $3 }' "$tmp/runs" | median)
    echo "median CPU old ${old_cpu} s, new ${new_cpu} s; ratio old / new = $(echo "$old_cpu / $new_cpu" | bc -l | xargs printf '%.2f')"
fi
