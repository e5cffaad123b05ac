#!/usr/bin/env python3
"""Solver settings by measurement: the shipped dam break (scenes/dam_break.toml, 2 simulated s)
in rivulet with CFL factor {0.5, 1.0} x viscosity {implicit, explicit}, against SPlisHSPlasH
2.19 DFSPH (bench/splishsplash/dam_break.py: the same tank, lattice, maxError 0.05 %, maxErrorV
0.1 %, Akinci boundaries) with Standard (explicit) viscosity at CFL 1 and 0.5. Runs are
interleaved (each repeat runs every configuration once, in turn) on one thread each
(`--threads 1`; OMP_NUM_THREADS=1 for the peer).

Per run: wall time per simulated second (rivulet: summary.json's wall_s, the solver steps
only; SPlisHSPlasH: the stepping loop without step 1 and our callback), steps, average and max
density error (e_i = max(rho_i/rho0 - 1, 0), over all particles and steps), the surge front
x_f = max x at 0.25 / 0.5 / 0.75 s, and the fast-particle share (bench/fast_particles.py's
measure on 50 fps frames; threshold 2 sqrt(2 g H) = 9.50 m/s here). rivulet writes 50 fps
frames as shipped, so its front at 0.25 / 0.75 s is interpolated linearly between the frames
at 0.24 and 0.26 (0.74 / 0.76); the peer's between the bracketing steps.

Usage:
  python3 bench/solver_settings.py --rivulet BIN [--repeats 2] [--json OUT.json] [--md OUT.md]
      [--only rivulet_cfl1_explicit,peer_cfl1_standard]
Prints medians per configuration and ratios against SPlisHSPlasH at CFL 1 (Standard).
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from fast_causes import with_solver  # noqa: E402
from front import read_ply  # noqa: E402

TIMES = [0.25, 0.5, 0.75]
CONFIGS = [
    ("rivulet_cfl0.5_implicit", "rivulet", {"cfl_factor": "0.5", "viscosity_method": '"implicit"'}),
    ("rivulet_cfl0.5_explicit", "rivulet", {"cfl_factor": "0.5", "viscosity_method": '"explicit"'}),
    ("rivulet_cfl1_implicit", "rivulet", {"cfl_factor": "1.0", "viscosity_method": '"implicit"'}),
    ("rivulet_cfl1_explicit", "rivulet", {"cfl_factor": "1.0", "viscosity_method": '"explicit"'}),
    ("peer_cfl1_standard", "peer", {"cfl": 1.0}),
    ("peer_cfl0.5_standard", "peer", {"cfl": 0.5}),
]
BASE = "peer_cfl1_standard"


def other_load():
    """Load average over the run minus our own one core (a rough contention indicator)."""
    return os.getloadavg()[0]


def run_rivulet(binary, scene, overrides, tmp, tag, seconds):
    d = os.path.join(tmp, tag)
    os.makedirs(d, exist_ok=True)
    toml = os.path.join(d, "scene.toml")
    with open(scene) as f:
        text = f.read()
    with open(toml, "w") as f:
        f.write(with_solver(text, overrides))
    out = os.path.join(d, "run")
    load0 = other_load()
    subprocess.run([binary, "simulate", toml, "--out", out, "--threads", "1", "--force",
                    "--seconds", "%g" % seconds], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    s = json.load(open(os.path.join(out, "summary.json")))
    fps = 50.0
    frames = sorted(f for f in os.listdir(out) if f.startswith("fluid_") and f.endswith(".ply"))
    xs, speeds = [], []
    for f in frames:
        p = read_ply(os.path.join(out, f))
        xs.append(float(p["x"].max()))
        speeds.append(np.sqrt(p["vx"] ** 2 + p["vy"] ** 2 + p["vz"] ** 2))
    first = read_ply(os.path.join(out, frames[0]))
    thr = 2.0 * float(np.sqrt(np.max(speeds[0]) ** 2 + 2 * 9.81 * (first["y"].max() - 0.0)))
    ever = (np.array(speeds) > thr).any(axis=0)
    r = {
        "steps": s["steps"],
        "wall_s": s["wall_s"],
        "simulated_s": s["simulated_s"],
        "wall_per_sim_s": s["wall_s"] / s["simulated_s"],
        "density_error_avg_pct": s["density_error_avg_pct"],
        "density_error_max_pct": s["density_error_max_pct"],
        "pressure_iterations_avg": s.get("pressure_iterations_avg"),
        "viscosity_iterations_avg": s.get("viscosity_iterations_avg"),
        "fast_threshold": thr,
        "fast_per_1000": 1000.0 * float(ever.mean()),
        "max_speed": float(np.max(speeds)),
        "loadavg_before": load0,
        "loadavg_after": other_load(),
    }
    for t in [t for t in TIMES if t <= seconds]:
        k = t * fps
        lo, hi = int(np.floor(k)), int(np.ceil(k))
        w = k - lo
        r["front_x_%g" % t] = xs[lo] + w * (xs[hi] - xs[lo])
    for t in TIMES:
        r.setdefault("front_x_%g" % t, float("nan"))
    return r


def run_peer(cfl, tmp, tag, seconds):
    js = os.path.join(tmp, tag + ".json")
    load0 = other_load()
    subprocess.run([sys.executable, os.path.join(HERE, "splishsplash", "dam_break.py"), "--threads", "1",
                    "--seconds", "%g" % seconds, "--boundary", "akinci", "--viscosity-method", "standard",
                    "--cfl-factor", str(cfl), "--max-error", "0.05", "--max-error-v", "0.1",
                    "--out", os.path.join(tmp, tag), "--json", js, "--no-series"],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    p = json.load(open(js))
    r = {
        "steps": p["steps"],
        "wall_s": p["wall_s"],
        "simulated_s": p["timed_simulated_s"],
        "wall_per_sim_s": p["wall_s"] / p["timed_simulated_s"],
        "density_error_avg_pct": p["density_error_avg_pct"],
        "density_error_max_pct": p["density_error_max_pct"],
        "density_error_max_pct_after_0.05s": p["density_error_max_pct_after_0.05s"],
        "pressure_iterations_avg": p["pressure_iterations_mean"],
        "fast_threshold": p["fast_threshold"],
        "fast_per_1000": p["fast_per_1000_frames"],
        "fast_per_1000_steps": p["fast_per_1000_steps"],
        "max_speed": p["max_speed"],
        "other_cores_busy": p["cpu_contention"]["other_cores_busy"],
        "loadavg_before": load0,
        "loadavg_after": other_load(),
    }
    for t in TIMES:
        r["front_x_%g" % t] = p.get("front_x_%g" % t, float("nan"))
    return r


KEYS = ["wall_per_sim_s", "steps", "density_error_avg_pct", "density_error_max_pct",
        "front_x_0.25", "front_x_0.5", "front_x_0.75", "fast_per_1000", "max_speed"]
RATIO_KEYS = ["wall_per_sim_s", "steps", "density_error_avg_pct"]


def header(argv, runs):
    loads = [r["loadavg_after"] for v in runs.values() for r in v]
    return ("Made by `python3 bench/solver_settings.py %s`: the shipped dam break, one thread per run, "
            "runs interleaved, medians over repeats. Load average after the runs: %.1f–%.1f on this "
            "machine (timings against the peer move with the load; compare rows of one table only).\n\n"
            % (" ".join(argv), min(loads), max(loads)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rivulet", default=os.path.join(ROOT, "target/release/rivulet"))
    ap.add_argument("--scene", default=os.path.join(ROOT, "scenes/dam_break.toml"))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds (the shipped scene: 2)")
    ap.add_argument("--only", default=None, help="comma-separated configuration names")
    ap.add_argument("--json")
    ap.add_argument("--md")
    a = ap.parse_args()
    configs = [c for c in CONFIGS if not a.only or c[0] in a.only.split(",")]
    runs = {c[0]: [] for c in configs}
    t_start = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.repeats):
            # alternate the order between repeats so neither side always runs first
            order = configs if rep % 2 == 0 else configs[::-1]
            for name, who, opt in order:
                if who == "rivulet":
                    r = run_rivulet(a.rivulet, a.scene, opt, tmp, "%s_r%d" % (name, rep), a.seconds)
                else:
                    r = run_peer(opt["cfl"], tmp, "%s_r%d" % (name, rep), a.seconds)
                runs[name].append(r)
                print("rep %d %-24s %6.2f s/sim s, %d steps, rho err avg %.4f %%, fast %.1f /1000, load %.1f"
                      % (rep, name, r["wall_per_sim_s"], r["steps"], r["density_error_avg_pct"],
                         r["fast_per_1000"], r["loadavg_after"]), file=sys.stderr, flush=True)
    med = {k: {key: statistics.median(r[key] for r in v) for key in KEYS} for k, v in runs.items() if v}
    for k, v in runs.items():
        med[k]["wall_per_sim_s_range"] = [min(r["wall_per_sim_s"] for r in v), max(r["wall_per_sim_s"] for r in v)]
    lines = ["| configuration | wall s per sim s (median; range) | steps | ρ err avg % | ρ err max % "
             "| x_f 0.25 / 0.5 / 0.75 m | fast per 1,000 (max m/s) | time vs peer CFL 1 | steps vs peer | ρ err avg vs peer |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    base = med.get(BASE)
    for name, _, _ in configs:
        m = med[name]
        ratios = ["%.2f×" % (m[k] / base[k]) if base else "-" for k in RATIO_KEYS]
        lines.append("| %s | %.2f (%.2f–%.2f) | %d | %.4f | %.2f | %.3f / %.3f / %.3f | %.1f (%.1f) | %s |" % (
            name, m["wall_per_sim_s"], m["wall_per_sim_s_range"][0], m["wall_per_sim_s_range"][1], m["steps"],
            m["density_error_avg_pct"], m["density_error_max_pct"], m["front_x_0.25"], m["front_x_0.5"],
            m["front_x_0.75"], m["fast_per_1000"], m["max_speed"], " | ".join(ratios)))
    text = header(sys.argv[1:], runs) + "\n".join(lines)
    print(text)
    if a.md:
        with open(a.md, "w") as f:
            f.write(text + "\n")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rivulet": a.rivulet, "scene": a.scene, "repeats": a.repeats, "started": t_start,
                       "medians": med, "runs": runs}, f, indent=1)


if __name__ == "__main__":
    main()
