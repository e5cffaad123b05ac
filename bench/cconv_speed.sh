#!/usr/bin/env bash
# `rivulet bench cconv`, old binary against new, interleaved; prints the medians over the
# rounds and the new / old ratio of each measurement (below 1: the new binary is faster).
#
#   bench/cconv_speed.sh OLD_BINARY NEW_BINARY [ROUNDS=3]
set -euo pipefail
old=${1:?old binary}
new=${2:?new binary}
rounds=${3:-3}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for ((r = 1; r <= rounds; r++)); do
    "$old" bench cconv --repeats 5 --json "$tmp/old-$r.json" >/dev/null
    "$new" bench cconv --repeats 5 --json "$tmp/new-$r.json" >/dev/null
done
python3 - "$tmp" "$rounds" <<'PY'
import json, statistics, sys
tmp, rounds = sys.argv[1], int(sys.argv[2])
runs = {b: [json.load(open(f"{tmp}/{b}-{r}.json")) for r in range(1, rounds + 1)] for b in ("old", "new")}
rows = [
    ("layer_96_64_forward_ms", "96→64 layer forward, 10k points"),
    ("layer_96_64_forward_backward_ms", "96→64 layer forward + backward"),
    ("layer_4_32_forward_ms", "4→32 layer forward"),
    ("pair_search_ms", "neighbour search and filter taps, 10k"),
    ("network_forward_ms", "network forward, 10k fluid + ~10k box"),
]
print("| measurement | old ms | new ms | new / old | per-round ratios |")
print("|---|---|---|---|---|")
for key, name in rows:
    o = [x[key] for x in runs["old"]]
    n = [x[key] for x in runs["new"]]
    per = " / ".join(f"{b / a:.2f}" for a, b in zip(o, n))
    mo, mn = statistics.median(o), statistics.median(n)
    print(f"| {name} | {mo:.1f} | {mn:.1f} | **{mn / mo:.2f}** | {per} |")
PY
