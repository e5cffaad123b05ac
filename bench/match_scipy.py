#!/usr/bin/env python3
"""`rivulet match` side by side with scipy's linear_sum_assignment (DESIGN.md §6-7).

    cargo build --release && pip install scipy
    python3 bench/match_scipy.py [--repeats 5] [--out bench/results_match]

1. Optimality: random, shifted, rotated and deformed clouds of 100-2,000 points; rivulet's
   cost against scipy's exact one (relative difference) and rivulet's certified gap bound.
2. Speed at 5,000 points, near-identity and unrelated clouds, interleaved runs (scipy,
   rivulet, scipy, rivulet, ...), medians and the ratio. scipy's time includes building the
   dense cost matrix (cdist), which it needs; rivulet's is its own `seconds` (the
   assignment and certificate, file reading excluded) and, for reference, the wall time
   of the whole process.
3. rivulet alone on 20,000 and 100,000 points.

Clouds: uniform in a cube at the particle spacing 0.05 m (side 0.05 n^(1/3)). Near-identity:
the same cloud moved 3 cm down, with Gaussian noise of 5 mm per coordinate, shuffled.
Unrelated: an independent uniform cloud in the same cube. Seeded.
"""
import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RIVULET = os.path.join(ROOT, "target", "release", "rivulet")


def write_ply(path, p):
    p = np.ascontiguousarray(p, dtype="<f4")
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex %d\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n" % len(p)
    )
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(p.tobytes())


def cloud(n, rng):
    return rng.random((n, 3)) * 0.05 * n ** (1 / 3)


def case(kind, n, seed):
    rng = np.random.default_rng(seed)
    a = cloud(n, rng)
    side = 0.05 * n ** (1 / 3)
    if kind == "unrelated":
        b = cloud(n, rng)
    elif kind in ("near", "shifted"):
        b = a + [0.0, -0.03, 0.0] + rng.normal(0, 0.005, a.shape)
    elif kind == "rotated":
        c, s = np.cos(0.4), np.sin(0.4)
        r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        b = (a - side / 2) @ r.T + side / 2 + rng.normal(0, 0.002, a.shape)
    elif kind == "deformed":
        x, y, z = a.T
        b = np.stack([x + 0.1 * side * np.sin(4 * y / side), 0.8 * y, z + 0.3 * x * x / side], 1)
        b += rng.normal(0, 0.002, a.shape)
    else:
        raise ValueError(kind)
    b = b[rng.permutation(n)]
    return a.astype(np.float32), b.astype(np.float32)


def scipy_solve(a, b):
    t = time.perf_counter()
    c = cdist(a.astype(np.float64), b.astype(np.float64), "sqeuclidean")
    r, k = linear_sum_assignment(c)
    cost = c[r, k].sum()
    return time.perf_counter() - t, float(cost)


def rivulet_solve(a, b, tmp):
    pa, pb = os.path.join(tmp, "a.ply"), os.path.join(tmp, "b.ply")
    out, js = os.path.join(tmp, "pairs.txt"), os.path.join(tmp, "m.json")
    write_ply(pa, a)
    write_ply(pb, b)
    t = time.perf_counter()
    subprocess.run(
        [RIVULET, "--threads", "2", "match", "--from", pa, "--to", pb, "--out", out,
         "--json", js, "--force"],
        check=True, stdout=subprocess.DEVNULL,
    )
    wall = time.perf_counter() - t
    with open(js) as f:
        rec = json.load(f)
    return rec["seconds"], wall, rec


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results_match"))
    args = ap.parse_args()
    results = {"optimality": [], "vs_scipy": {}, "large": {}}
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        lines += ["## Optimality against scipy (exact)", "",
                  "| case | n | rivulet cost | scipy cost | relative difference | certified gap / cost |",
                  "|---|---|---|---|---|---|"]
        for kind in ["random", "shifted", "rotated", "deformed"]:
            for n in [100, 500, 1000, 2000]:
                a, b = case("unrelated" if kind == "random" else kind, n, n)
                _, cs = scipy_solve(a, b)
                _, _, rec = rivulet_solve(a, b, tmp)
                rel = abs(rec["cost"] - cs) / cs
                results["optimality"].append(dict(case=kind, n=n, rivulet=rec["cost"], scipy=cs,
                                                  rel_diff=rel, gap_rel=rec["gap_bound"] / rec["cost"]))
                lines.append(f"| {kind} | {n} | {rec['cost']:.12e} | {cs:.12e} | {rel:.1e} | "
                             f"{rec['gap_bound'] / rec['cost']:.1e} |")
        lines += ["", "## 5,000 points, interleaved, medians of %d" % args.repeats, "",
                  "| clouds | scipy (cdist + linear_sum_assignment) | rivulet match (assignment + certificate) | ratio rivulet/scipy | rivulet process wall time | ratio |",
                  "|---|---|---|---|---|---|"]
        for kind in ["near", "unrelated"]:
            a, b = case(kind, 5000, 5000)
            ts, tr, tw = [], [], []
            for _ in range(args.repeats):
                ts.append(scipy_solve(a, b)[0])
                r = rivulet_solve(a, b, tmp)
                tr.append(r[0])
                tw.append(r[1])
            ratios = [r / s for r, s in zip(tr, ts)]
            ms, mr, mw = (statistics.median(x) for x in (ts, tr, tw))
            results["vs_scipy"][kind] = dict(scipy_s=ts, rivulet_s=tr, rivulet_wall_s=tw,
                                             median_ratio=statistics.median(ratios))
            lines.append(f"| {kind} | {ms:.3f} s | {mr:.3f} s | {statistics.median(ratios):.3f} | "
                         f"{mw:.3f} s | {statistics.median([w / s for w, s in zip(tw, ts)]):.3f} |")
        lines += ["", "## rivulet alone, medians of %d" % max(1, args.repeats // 2), "",
                  "| clouds | n | seconds (min–max) | gap / cost | phases | certificate rounds |",
                  "|---|---|---|---|---|---|"]
        for n in [20000, 100000]:
            for kind in ["near", "unrelated"]:
                a, b = case(kind, n, n)
                recs = [rivulet_solve(a, b, tmp)[2] for _ in range(max(1, args.repeats // 2))]
                secs = [r["seconds"] for r in recs]
                r = recs[0]
                results["large"][f"{kind}_{n}"] = dict(seconds=secs, gap_rel=r["gap_bound"] / r["cost"],
                                                       phases=r["phases"], rounds=r["rounds"])
                lines.append(f"| {kind} | {n} | {statistics.median(secs):.3f} ({min(secs):.2f}–{max(secs):.2f}) | "
                             f"{r['gap_bound'] / r['cost']:.1e} | {r['phases']} | {r['rounds']} |")
    text = "\n".join(lines) + "\n"
    print(text)
    with open(args.out + ".md", "w") as f:
        f.write("# `python3 bench/match_scipy.py --repeats %d`\n\n" % args.repeats)
        f.write("2-core development machine, shared with another job (noise 25-60 %); the ratios "
                "of interleaved runs are the figures to quote.\n\n" + text)
    with open(args.out + ".json", "w") as f:
        json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
