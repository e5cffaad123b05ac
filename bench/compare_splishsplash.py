#!/usr/bin/env python3
"""Side-by-side dam break: rivulet's DFSPH against SPlisHSPlasH 2.19 (pysplishsplash), same
scene (16,399 particles, tank 4 × 3 × 1.5 m, r = 0.025, maxError 0.05 %, maxErrorV 0.1 %,
CFL factor 0.5 with dt ≤ 5 ms, Akinci boundaries, explicit viscosity 0.01), 2 simulated s,
on 1 and 2 threads, runs interleaved so that both see the same machine load.

Usage: python3 bench/compare_splishsplash.py [--repeats N] [--json OUT.json]
Needs `pip install pysplishsplash` (see bench/splishsplash/README.md) and a release build
(`cargo build --release`). Prints a markdown table of medians and the ratios rivulet / peer
(below 1 means rivulet is faster)."""
import argparse, json, os, statistics, subprocess, sys, tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from front import read_ply  # noqa: E402

import numpy as np  # noqa: E402

TIMES = [0.25, 0.5, 0.75]


def run_rivulet(threads, seconds, tmp):
    out = os.path.join(tmp, f"rivulet_t{threads}")
    cmd = [os.path.join(ROOT, "target/release/rivulet"), "--threads", str(threads), "simulate",
           os.path.join(HERE, "dam_break_explicit.toml"), "--out", out, "--seconds", str(seconds),
           "--fps", "20", "--force"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    s = json.load(open(os.path.join(out, "summary.json")))
    r = {k: s[k] for k in ["fluid_particles", "boundary_particles", "steps", "wall_s", "ms_per_step",
                           "us_per_particle_step", "wall_per_sim_s_per_particle_us",
                           "density_error_avg_pct", "density_error_max_pct", "escaped_particles"]}
    for t in TIMES:
        x = read_ply(os.path.join(out, f"fluid_{round(t * 20):05d}.ply"))["x"]
        r[f"front_x_{t:g}"] = float(x.max())
        r[f"front_p99_x_{t:g}"] = float(np.percentile(x, 99))
    return r


def run_peer(threads, seconds, tmp):
    js = os.path.join(tmp, f"peer_t{threads}.json")
    cmd = [sys.executable, os.path.join(HERE, "splishsplash", "dam_break.py"), "--threads", str(threads),
           "--seconds", str(seconds), "--boundary", "akinci", "--viscosity-method", "standard",
           "--out", os.path.join(tmp, f"peer_t{threads}"), "--json", js, "--no-series"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return json.load(open(js))


KEYS = ["steps", "ms_per_step", "us_per_particle_step", "wall_per_sim_s_per_particle_us",
        "density_error_avg_pct", "density_error_max_pct"] + \
       [f"front_x_{t:g}" for t in TIMES] + [f"front_p99_x_{t:g}" for t in TIMES]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--json")
    a = ap.parse_args()
    runs = {("rivulet", 1): [], ("rivulet", 2): [], ("peer", 1): [], ("peer", 2): []}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.repeats):
            for threads in (1, 2):
                for who, fn in (("peer", run_peer), ("rivulet", run_rivulet)):
                    r = fn(threads, a.seconds, tmp)
                    runs[(who, threads)].append(r)
                    print(f"rep {rep} {who} t{threads}: {r['ms_per_step']:.2f} ms/step, "
                          f"{r['wall_per_sim_s_per_particle_us']:.0f} µs/(sim s·particle)", file=sys.stderr)
    med = {k: {key: statistics.median(r[key] for r in v) for key in KEYS} for k, v in runs.items()}
    print("| run | " + " | ".join(KEYS) + " |")
    print("|---|" + "---|" * len(KEYS))
    for (who, t), m in sorted(med.items()):
        print(f"| {who} t{t} | " + " | ".join(f"{m[k]:.4g}" for k in KEYS) + " |")
    for t in (1, 2):
        r, p = med[("rivulet", t)], med[("peer", t)]
        print(f"| ratio rivulet/peer t{t} | " + " | ".join(f"{r[k] / p[k]:.3f}" if p[k] else "-" for k in KEYS) + " |")
    sp_r = med[("rivulet", 1)]["wall_per_sim_s_per_particle_us"] / med[("rivulet", 2)]["wall_per_sim_s_per_particle_us"]
    sp_p = med[("peer", 1)]["wall_per_sim_s_per_particle_us"] / med[("peer", 2)]["wall_per_sim_s_per_particle_us"]
    print(f"\ntwo-thread speed-up: rivulet {sp_r:.2f}×, SPlisHSPlasH {sp_p:.2f}×")
    if a.json:
        json.dump({"medians": {f"{w}_t{t}": m for (w, t), m in med.items()},
                   "runs": {f"{w}_t{t}": v for (w, t), v in runs.items()}}, open(a.json, "w"), indent=1)


if __name__ == "__main__":
    main()
