#!/usr/bin/env bash
# The particle readers and `rivulet simulate`, old binary against new, interleaved (the
# machine is shared and noisy, so the figure is the ratio of medians of alternating runs).
#
#   bench/readers.sh OLD_BINARY NEW_BINARY [REPEATS=5]
#
# Makes the inputs once in a temporary folder: N particles (default 1,000,000, env N) with
# positions and velocities as binary PLY and ASCII PLY (written by Python, no numpy needed),
# then BGEO, BGEO.gz, legacy VTK and VTU made from the binary PLY by `NEW convert`. Each
# format is timed as `BIN --threads 1 convert FILE out.ply --force` (read + binary PLY
# write), and the solver as `BIN --threads 1 simulate SCENE --out DIR --seconds S --force`
# (env SCENE, default dam_break; env SIM_SECONDS, default 1.0, about 15 s a run on one
# thread). Before timing, both binaries convert every input once and their outputs are
# compared byte for byte (an input either binary refuses is reported and its row skipped;
# different bytes are reported and the row timed anyway).
# Prints a markdown table of medians (wall from date +%s.%N; CPU = user + sys from
# /usr/bin/time, 10 ms resolution) and new / old ratios, then (with valgrind) a table of
# instructions executed by each binary on each row, which does not depend on the load.
set -euo pipefail
old=${1:?old binary}
new=${2:?new binary}
repeats=${3:-5}
n=${N:-1000000}
scene=${SCENE:-dam_break}
seconds=${SIM_SECONDS:-1.0}
old=$(realpath "$old")
new=$(realpath "$new")
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

echo "making $n particles in $tmp ..." >&2
python3 - "$tmp" "$n" <<'PY'
import array, random, sys
tmp, n = sys.argv[1], int(sys.argv[2])
rng = random.Random(12345)
side = round(n ** (1 / 3)) + 1
h = 0.025
vals = array.array("f")
for i in range(n):
    x, y, z = i % side, (i // side) % side, i // (side * side)
    vals.extend((
        x * h + rng.uniform(-0.002, 0.002),
        y * h + rng.uniform(-0.002, 0.002),
        z * h + rng.uniform(-0.002, 0.002),
        rng.gauss(0, 0.5), rng.gauss(0, 0.5) - 1.0, rng.gauss(0, 0.5),
    ))
if sys.byteorder != "little":
    vals.byteswap()
props = "".join(f"property float {p}\n" for p in ("x", "y", "z", "vx", "vy", "vz"))
with open(f"{tmp}/in.ply", "wb") as f:
    f.write(f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n{props}end_header\n".encode())
    vals.tofile(f)
if sys.byteorder != "little":
    vals.byteswap()
with open(f"{tmp}/in_ascii.ply", "w") as f:
    f.write(f"ply\nformat ascii 1.0\nelement vertex {n}\n{props}end_header\n")
    # %.9g round-trips float32 exactly, so every format holds the same values.
    f.writelines("%.9g %.9g %.9g %.9g %.9g %.9g\n" % tuple(vals[6 * i:6 * i + 6]) for i in range(n))
PY
for ext in bgeo bgeo.gz vtk vtu; do
    "$new" --threads 1 convert "$tmp/in.ply" "$tmp/in.$ext" --force 2>/dev/null
done

# label file → the input's row name
formats=("binary PLY:in.ply" "ASCII PLY:in_ascii.ply" "BGEO:in.bgeo" "BGEO.gz:in.bgeo.gz"
    "legacy VTK:in.vtk" "VTU:in.vtu")
ok=()
notes=()
for f in "${formats[@]}"; do
    label=${f%%:*} file=$tmp/${f#*:}
    if ! "$old" --threads 1 convert "$file" "$tmp/check-old.ply" --force 2>"$tmp/err"; then
        notes+=("$label: the old binary refuses the input: $(tail -1 "$tmp/err")")
        continue
    fi
    if ! "$new" --threads 1 convert "$file" "$tmp/check-new.ply" --force 2>"$tmp/err"; then
        notes+=("$label: the new binary refuses the input: $(tail -1 "$tmp/err")")
        continue
    fi
    if ! cmp -s "$tmp/check-old.ply" "$tmp/check-new.ply"; then
        notes+=("$label: old and new write different bytes (timed anyway)")
    fi
    ok+=("$f")
done
rm -f "$tmp/check-old.ply" "$tmp/check-new.ply"

run() { # binary label row args...
    local bin=$1 label=$2 row=$3
    shift 3
    local start end user sys
    start=$(date +%s.%N)
    /usr/bin/time -f "%U %S" -o "$tmp/t" "$bin" --threads 1 "$@" >/dev/null 2>"$tmp/err" || {
        echo "$label failed on $row: $(tail -3 "$tmp/err")" >&2
        exit 1
    }
    end=$(date +%s.%N)
    read -r user sys <"$tmp/t"
    printf '%s\t%s\t%s\t%s\n' "$row" "$label" "$(echo "$end - $start" | bc -l)" \
        "$(echo "$user + $sys" | bc -l)" >>"$tmp/runs"
}

for ((r = 1; r <= repeats; r++)); do
    echo "round $r of $repeats ..." >&2
    for f in "${ok[@]}"; do
        label=${f%%:*} file=$tmp/${f#*:}
        run "$old" old "$label" convert "$file" "$tmp/out.ply" --force
        run "$new" new "$label" convert "$file" "$tmp/out.ply" --force
    done
    sim="simulate $scene, ${seconds} s"
    run "$old" old "$sim" simulate "$scene" --out "$tmp/sim" --seconds "$seconds" --force
    run "$new" new "$sim" simulate "$scene" --out "$tmp/sim" --seconds "$seconds" --force
done

python3 - "$tmp" "$n" <<'PY'
import os, statistics, sys
tmp, n = sys.argv[1], int(sys.argv[2])
runs = {}
for line in open(f"{tmp}/runs"):
    row, label, wall, cpu = line.rstrip("\n").split("\t")
    runs.setdefault(row, {"old": [], "new": []})[label].append((float(wall), float(cpu)))
sizes = {"binary PLY": "in.ply", "ASCII PLY": "in_ascii.ply", "BGEO": "in.bgeo",
         "BGEO.gz": "in.bgeo.gz", "legacy VTK": "in.vtk", "VTU": "in.vtu"}
print(f"| input ({n:,} particles) | MB | old median s | new median s | new / old | "
      "median of round ratios | old CPU s | new CPU s | CPU new / old | per-round wall ratios |")
print("|---|---|---|---|---|---|---|---|---|---|")
for row, r in runs.items():
    ow, oc = zip(*r["old"])
    nw, nc = zip(*r["new"])
    mb = f"{os.path.getsize(f'{tmp}/{sizes[row]}') / 1e6:.1f}" if row in sizes else "–"
    ratios = [b / a for a, b in zip(ow, nw)]
    per = " / ".join(f"{x:.2f}" for x in ratios)
    mo, mn = statistics.median(ow), statistics.median(nw)
    co, cn = statistics.median(oc), statistics.median(nc)
    cpu = f"{cn / co:.3f}" if co > 0 else "–"
    print(f"| {row} | {mb} | {mo:.3f} | {mn:.3f} | **{mn / mo:.3f}** | "
          f"{statistics.median(ratios):.3f} | {co:.2f} | {cn:.2f} | {cpu} | {per} |")
PY
echo
echo "$repeats rounds, old and new alternating; every run with --threads 1."

# Instructions executed (valgrind's cachegrind, no cache simulation): the same count for
# the same work whatever the machine's load, so it tells extra work from scheduling noise.
# One run per binary and row; the solver for ICOUNT_SIM_SECONDS (default 0.1) simulated
# seconds. ICOUNT=0 skips it.
if [[ ${ICOUNT:-1} != 0 ]] && command -v valgrind >/dev/null; then
    echo "instruction counts ..." >&2
    icount() { # binary args...
        local bin=$1
        shift
        valgrind --tool=cachegrind --cache-sim=no --cachegrind-out-file=/dev/null \
            "$bin" --threads 1 "$@" 2>&1 >/dev/null | awk '/I +refs:/ { gsub(",", "", $NF); print $NF }'
    }
    isec=${ICOUNT_SIM_SECONDS:-0.1}
    echo
    echo "| input | old instructions | new instructions | new / old (instructions) |"
    echo "|---|---|---|---|"
    rows=("${ok[@]}" "simulate $scene, ${isec} s:")
    for f in "${rows[@]}"; do
        label=${f%%:*}
        if [[ $f == simulate* ]]; then
            args=(simulate "$scene" --out "$tmp/sim" --seconds "$isec" --force)
        else
            args=(convert "$tmp/${f#*:}" "$tmp/out.ply" --force)
        fi
        io=$(icount "$old" "${args[@]}")
        in=$(icount "$new" "${args[@]}")
        printf '| %s | %.1f M | %.1f M | %.4f |\n' "$label" "$(echo "$io / 10^6" | bc -l)" \
            "$(echo "$in / 10^6" | bc -l)" "$(echo "$in / $io" | bc -l)"
    done
fi
for note in "${notes[@]+"${notes[@]}"}"; do
    echo "- $note"
done
