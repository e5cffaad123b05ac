#!/usr/bin/env bash
# Training throughput, old binary against new, interleaved (the machine is shared and
# noisy, so the figure is the ratio of medians of alternating runs).
#
#   bench/train_speed.sh OLD_BINARY NEW_BINARY DATA_DIR [ITERATIONS=30] [ROUNDS=3] [SHORT=0]
#
# Each run is `rivulet train` on the default configuration (batch 4, the default network)
# for ITERATIONS iterations (`--stop-after`), timed from start to exit (dataset loading
# and the final checkpoint included, the same for both). Prints a markdown table.
# With SHORT > 0 each round also runs both binaries for SHORT iterations, and the
# summary adds the time per iteration without the fixed costs (loading a large dataset
# takes seconds): (wall(ITERATIONS) − wall(SHORT)) / (ITERATIONS − SHORT) of each round.
set -euo pipefail
old=${1:?old binary}
new=${2:?new binary}
data=${3:?dataset folder}
iters=${4:-30}
rounds=${5:-3}
short=${6:-0}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

run() { # binary label [iterations] [file]
    local start end cpu k=${3:-$iters} out=${4:-$tmp/runs}
    start=$(date +%s.%N)
    if command -v perf >/dev/null; then
        cpu=$(perf stat -x, -e task-clock "$1" train --data "$data" --out "$tmp/m.safetensors" \
            --stop-after "$k" --force 2>&1 >/dev/null | awk -F, '/task-clock/ {printf "%.1f", $1 / 1000}')
    else
        "$1" train --data "$data" --out "$tmp/m.safetensors" --stop-after "$k" --force >/dev/null 2>&1
        cpu=-
    fi
    end=$(date +%s.%N)
    echo "$2 $(echo "$end - $start" | bc -l) $cpu" >>"$out"
}

for ((r = 1; r <= rounds; r++)); do
    run "$old" old
    run "$new" new
    if ((short > 0)); then
        run "$old" old "$short" "$tmp/short"
        run "$new" new "$short" "$tmp/short"
    fi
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
if ((short > 0)); then
    per() { # label: each round's (long − short) / (iterations − short)
        paste <(awk -v l="$1" '$1 == l { print $2 }' "$tmp/runs") \
            <(awk -v l="$1" '$1 == l { print $2 }' "$tmp/short") |
            awk -v d=$((iters - short)) '{ print ($1 - $2) / d }'
    }
    echo
    echo "| round | old s per iteration | new s per iteration | ratio |"
    echo "|---|---|---|---|"
    paste <(per old) <(per new) | awk '{ n++; printf "| %d | %.3f | %.3f | %.2f |\n", n, $1, $2, $1 / $2 }'
    old_it=$(per old | median)
    new_it=$(per new | median)
    echo
    echo "without the fixed costs (runs of $short iterations subtracted): median s per iteration" \
        "old ${old_it}, new ${new_it}; iterations/s new / old = $(echo "$old_it / $new_it" | bc -l | xargs printf '%.2f')"
fi
